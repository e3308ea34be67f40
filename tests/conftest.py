import os

# Tests run on the CPU, in float32, with a fixed small thread pool.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
