"""recheck_tog: the stored grasps of a benchmark_tog result, re-simulated on the rebuilt cases."""
import json

import numpy as np
import pytest

from experiments import benchmark_tog, recheck_tog
from hgd_jax.demos import scoring
from hgd_jax import se3
from hgd_jax.sim import NO_CONTACT, SUCCESS


@pytest.fixture(scope="module")
def small_result(tmp_path_factory):
    d = tmp_path_factory.mktemp("tog")
    out = d / "tog.json"
    benchmark_tog.main(["--small", "--categories", "knife,mug", "--tasks", "use", "--num-points", "256",
                        "--methods", "demograsp,rta_sv", "--demos", str(d / "demos"), "--out", str(out), "--quiet"])
    return out, d / "demos"


def test_pose_from_rows_rebuilds_a_rigid_pose_from_rounded_rows():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        pose = np.asarray(se3.make_pose(se3.quat_to_matrix(q / np.linalg.norm(q)), rng.normal(size=3) * 0.1), np.float64)
        rows = [round(float(x), 6) for x in pose[:3].ravel()]
        back = recheck_tog.pose_from_rows(rows)
        np.testing.assert_allclose(back, pose, atol=2e-6)
        np.testing.assert_allclose(back[:3, :3] @ back[:3, :3].T, np.eye(3), atol=1e-12)


def test_rechecking_with_the_same_simulator_reproduces_the_result(small_result, tmp_path):
    src, demos = small_result
    res = json.loads(src.read_text())
    out = recheck_tog.main([str(src), "--sim", "reference", "--demos", str(demos), "--out", str(tmp_path / "re.json"),
                            "--report", str(tmp_path / "re.md")])
    for m, r in res["methods"].items():
        assert out["methods"][m]["agreement"] == 1.0
        assert out["methods"][m]["success"] == r["success"] and out["methods"][m]["compliant"] == r["compliant"]
        assert [c["outcome"] for c in out["methods"][m]["cases"]] == [c["outcome"] for c in r["cases"]]
    assert out["meta"]["rechecked_from"]["sim"] == res["meta"]["sim"]
    assert "same outcome code" in (tmp_path / "re.md").read_text()


def test_the_stored_poses_are_what_gets_simulated(small_result, tmp_path):
    src, demos = small_result
    res = json.loads(src.read_text())
    for c in res["methods"]["demograsp"]["cases"]:  # every grasp 1 m away from its object: in empty air
        c["pose"][3] += 1.0
    bad = tmp_path / "moved.json"
    bad.write_text(json.dumps(res))
    out = recheck_tog.main([str(bad), "--sim", "reference", "--methods", "demograsp", "--demos", str(demos),
                            "--out", str(tmp_path / "re.json")])
    r = out["methods"]["demograsp"]
    assert [c["outcome"] for c in r["cases"]] == [NO_CONTACT] * r["n"]
    assert r["success"] == 0.0 and list(out["methods"]) == ["demograsp"]


def test_a_different_demo_set_is_refused(small_result, tmp_path):
    src, demos = small_result
    res = json.loads(src.read_text())
    res["meta"]["demo_set"]["digest"] = "0" * 64
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps(res))
    with pytest.raises(SystemExit, match="digest"):
        recheck_tog.main([str(bad), "--demos", str(demos), "--out", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit, match="not in the result"):
        recheck_tog.main([str(src), "--sim", "reference", "--methods", "hgd_1", "--demos", str(demos),
                          "--out", str(tmp_path / "x.json")])


def test_sim_set_reaches_the_check_and_is_recorded(small_result, tmp_path, capsys):
    src, demos = small_result
    res = json.loads(src.read_text())
    assert res["meta"]["sim_config"]["min_mass"] == pytest.approx(0.02)  # the run records its check
    assert any(c["outcome"] == SUCCESS for r in res["methods"].values() for c in r["cases"])  # something to lose
    # no grasp may move or turn at all while shaken: no success, if the override is used
    out = recheck_tog.main([str(src), "--sim", "reference", "--demos", str(demos), "--out", str(tmp_path / "re.json"),
                            "--sim-set", "slip_distance=0", "slip_angle=0", "min_mass=0"])
    for m, r in out["methods"].items():
        assert SUCCESS not in [c["outcome"] for c in r["cases"]] and r["success"] == 0.0
        was = [c["outcome"] for c in res["methods"][m]["cases"]]
        now = [c["outcome"] for c in r["cases"]]
        assert [n for w, n in zip(was, now) if w != SUCCESS] == [w for w in was if w != SUCCESS]  # the rest unchanged
    cfg = out["meta"]["sim_config"]
    assert cfg["min_mass"] == 0.0 and cfg["slip_distance"] == 0.0 and cfg["slip_angle"] == 0.0
    capsys.readouterr()
    with pytest.raises(SystemExit):
        recheck_tog.main([str(src), "--demos", str(demos), "--out", str(tmp_path / "x.json"), "--sim-set", "min_mass=x"])
    assert "SimConfig.min_mass: cannot read 'x'" in capsys.readouterr().err  # argparse prints the reason


@pytest.mark.parametrize("sim, overrides, affected, want", [
    ("mjx", {}, True, 128),                     # the CPU-safe chunk (docs/sim.md, Known limitations)
    ("mjx", {}, False, None),                   # a jaxlib / backend without the deadlock: SimConfig's default
    ("mjx", {"chunk_size": 64}, True, 64),      # an explicit chunk wins
    ("reference", {}, True, None),              # plain MuJoCo has no chunks: SimConfig's default stays
])
def test_check_config_picks_a_cpu_safe_mjx_chunk(monkeypatch, sim, overrides, affected, want):
    from hgd_jax.sim import SimConfig, cpu_deadlock
    monkeypatch.setattr(cpu_deadlock, "may_deadlock", lambda backend=None, version=None: affected)
    cfg = scoring.check_config({"min_mass": 0.0, **overrides}, sim)
    assert cfg.chunk_size == (want or SimConfig().chunk_size) and cfg.min_mass == 0.0
