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

# One process per slow test: the whole slow suite in one process reproducibly
# segfaults inside XLA's compiler after ~18 tests (each test passes alone), and
# a test in its own process cannot inherit another test's compiled state.
test-slow: $(STAMP)
	@set -f; ids=$$($(PY) -m pytest -q -m slow --collect-only tests) || exit 1; \
	ids=$$(echo "$$ids" | grep '::'); [ -n "$$ids" ] || { echo "no slow tests collected"; exit 1; }; \
	n=0; failed=""; \
	for t in $$ids; do \
	  n=$$((n + 1)); echo "== [$$n] $$t"; \
	  $(PY) -m pytest -q -m slow "$$t" || failed="$$failed $$t"; \
	done; \
	if [ -n "$$failed" ]; then echo "failed:$$failed" | tr ' ' '\n'; exit 1; fi; \
	echo "all $$n slow tests passed"

bench: $(BSTAMP)
	$(TWO_DEVICES) $(PY) -m benchmarks.envs

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
