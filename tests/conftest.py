import os

# Tests run on the CPU (a GPU machine runs them there too), in float32.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# One persistent XLA compilation cache per test run, shared by the pytest-xdist workers and
# the subprocesses the tests start (they inherit the environment): a program that several
# tests or processes compile identically is compiled once.  Set JAX_COMPILATION_CACHE_DIR
# to keep it between runs.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache = tempfile.mkdtemp(prefix="hgd-jax-test-xla-cache-")
    atexit.register(shutil.rmtree, _cache, True)  # by the process that made it (the controller)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

# Property-based tests: a small budget in CI; HYPOTHESIS_PROFILE=long for a long fuzz run.
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("ci", max_examples=20, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
