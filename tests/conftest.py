import os

# Tests run on the CPU (a GPU machine runs them there too), in float32.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
