import os

# Tests run on the CPU (a GPU machine runs them there too), in float32.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Property-based tests: a small budget in CI; HYPOTHESIS_PROFILE=long for a long fuzz run.
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("ci", max_examples=20, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
