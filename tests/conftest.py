import os
import shutil
import tempfile

# Tests run on the CPU with the default single host device unless the caller
# asks for more (the Makefile exports two for sharded paths).
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

from hypejax import runs  # noqa: E402

_CACHE_ENV = "HYPEJAX_TEST_XLA_CACHE"


def pytest_configure(config):
    """One XLA compilation cache for the session, shared by pytest-xdist's workers.

    The suite's time is XLA compiling, and many tests compile a program another
    test (or a worker beside it) compiled already: a second seed's loop, a
    retried option set, the same tiny config in another file. jax's own cache
    is per process and keyed on the Python function, so those compile again;
    the persistent cache is keyed on the program. It starts empty every
    session (a fresh directory, removed at the end), so no run reuses what
    another run built, and a cached program is the one XLA compiled, bit for
    bit."""
    if not hasattr(config, "workerinput"):  # the controller, or a run without xdist
        config._hypejax_xla_cache = tempfile.mkdtemp(prefix="hypejax-test-xla-")
        os.environ[_CACHE_ENV] = config._hypejax_xla_cache  # the workers inherit it
    cache = os.environ.get(_CACHE_ENV)
    if not cache:
        return
    jax.config.update("jax_compilation_cache_dir", cache)
    # The experiments' command lines keep their programs there too, not in ~/.cache.
    os.environ[runs.XLA_CACHE_ENV] = cache
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    cache = getattr(config, "_hypejax_xla_cache", None)
    if cache:
        shutil.rmtree(cache, ignore_errors=True)
