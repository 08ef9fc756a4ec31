import os

# Tests run on the CPU with the default single host device unless the caller
# asks for more (the Makefile exports two for sharded paths).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
