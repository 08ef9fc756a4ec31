# hypejax: every target creates the virtual environment and installs what it needs first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-test
BSTAMP := $(VENV)/.installed-bench
# Two host devices let sharded hot paths use both CPU cores (see README).
# Tests run with the default single device (pytest-xdist uses both cores).
TWO_DEVICES := XLA_FLAGS=--xla_force_host_platform_device_count=2

.PHONY: venv demo test test-slow bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

$(BSTAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,bench]'
	touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(TWO_DEVICES) $(PY) -m experiments.breakout --quick --overwrite

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --durations=20 tests

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow tests

bench: $(BSTAMP)
	$(TWO_DEVICES) $(PY) -m benchmarks.envs

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
