"""The jaxlib CPU LAPACK deadlock guard (hgd_jax.sim.cpu_deadlock) and its reproducer's harness
(benchmarks.lapack_deadlock). Whether a jaxlib deadlocks is the reproducer's job, not a test's:
these check the version rule and that the harness tells a finished child from a stuck one."""
import json
import warnings

import pytest

from benchmarks import lapack_deadlock
from hgd_jax.sim import cpu_deadlock


@pytest.mark.parametrize("text, want", [
    ("0.10.2", (0, 10, 2)), ("0.11.0.dev20261001", (0, 11, 0)), ("0.12.0rc1", (0, 12, 0)), ("0.4.35", (0, 4, 35)),
])
def test_version_parse(text, want):
    assert cpu_deadlock.version_tuple(text) == want


@pytest.mark.parametrize("backend, version, want", [
    ("cpu", (0, 10, 2), True),    # the jaxlib the hangs were seen on
    ("cpu", (0, 11, 0), False),   # FIXED_IN
    ("gpu", (0, 10, 2), False),   # Cholesky runs in cuSOLVER, not on the CPU pool
])
def test_may_deadlock(backend, version, want):
    assert cpu_deadlock.may_deadlock(backend, version) is want


def test_safe_chunk_caps_only_where_affected(monkeypatch):
    monkeypatch.setattr(cpu_deadlock, "may_deadlock", lambda backend=None, version=None: True)
    assert [cpu_deadlock.safe_chunk(c) for c in (64, 128, 256)] == [64, 128, 128]
    with pytest.warns(RuntimeWarning, match="chunk_size=128"):
        cpu_deadlock.warn_if_unsafe(256)
    monkeypatch.setattr(cpu_deadlock, "may_deadlock", lambda backend=None, version=None: False)
    assert cpu_deadlock.safe_chunk(256) == 256
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # unaffected: no warning
        cpu_deadlock.warn_if_unsafe(4096)


def test_harness_reports_a_finished_child_and_a_stuck_one(tmp_path):
    out = tmp_path / "ld.json"
    # a tiny batch finishes; a child given less time than it needs to import JAX counts as stuck
    assert lapack_deadlock.main(["--batches", "4", "--repeats", "2", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["results"] == {"4": "ok"} and got["n"] == 14 and got["calls"] == 2
    assert lapack_deadlock.main(["--batches", "4", "--repeats", "2", "--timeout", "0.01"]) == 1


def test_harness_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        lapack_deadlock.main(["--batches", "0"])
    with pytest.raises(ValueError, match="--cpus"):
        lapack_deadlock.parse_cpus(",")
