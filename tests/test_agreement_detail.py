"""benchmarks.agreement_detail: per-grasp MJX vs plain MuJoCo on one procedural object."""
import json

import numpy as np

from benchmarks import agreement_detail
from hgd_jax import sim


def test_per_grasp_report_is_consistent(tmp_path, capsys):
    path = tmp_path / "d.json"
    out = agreement_detail.main(["--category", "can", "--grasps", "4", "--turn", "30", "--json", str(path)])
    assert json.loads(path.read_text()) == json.loads(json.dumps(out))  # the file is the returned report
    for s in ("mjx", "mujoco"):
        r = out[s]
        assert {len(v) for v in r.values()} == {4}
        assert np.all(np.isfinite(np.array([r[k] for k in r if k != "outcome"], float)))
        ok = np.array(r["outcome"]) == sim.SUCCESS
        assert out["summary"][s]["successes"] == ok.sum()
        assert out["summary"][s]["turned_while_closing"] == np.sum(ok & (np.array(r["closing_deg"]) > 30))
    diff = int(np.sum(np.array(out["mjx"]["outcome"]) != np.array(out["mujoco"]["outcome"])))
    assert capsys.readouterr().out.count(" MJX ") == diff  # one printed row per disagreement
