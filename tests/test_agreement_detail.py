"""benchmarks.agreement_detail: per-grasp MJX vs plain MuJoCo on one procedural object."""
import json

import numpy as np

from benchmarks import agreement_detail
from hgd_jax import sim


def test_per_grasp_report_is_consistent(tmp_path, capsys):
    # a thin, light object at its own mass (min_mass=0) in chunks of 1: the scene layout (two boxes)
    # and SimConfig of tests/test_sim_contacts.py's toothbrush check, whose compiled protocol this
    # reuses; deep pad contacts, where the two simulators can part on a grasp and held grasps turn a
    # few degrees while closing (--turn 5 counts them)
    path = tmp_path / "d.json"
    out = agreement_detail.main(["--category", "toothbrush", "--grasps", "4", "--turn", "5",
                                 "--set", "chunk_size=1", "min_mass=0", "--json", str(path)])
    assert json.loads(path.read_text()) == json.loads(json.dumps(out))  # the file is the returned report
    assert out["config"] == {"chunk_size": 1, "min_mass": 0.0}  # recorded; both simulators ran with them
    for s in ("mjx", "mujoco"):
        r = out[s]
        assert {len(v) for v in r.values()} == {4}
        assert np.all(np.isfinite(np.array([r[k] for k in r if k != "outcome"], float)))
        ok = np.array(r["outcome"]) == sim.SUCCESS
        assert out["summary"][s]["successes"] == ok.sum()
        assert out["summary"][s]["turned_while_closing"] == np.sum(ok & (np.array(r["closing_deg"]) > 5))
    diff = int(np.sum(np.array(out["mjx"]["outcome"]) != np.array(out["mujoco"]["outcome"])))
    assert capsys.readouterr().out.count(" MJX ") == diff  # one printed row per disagreement
