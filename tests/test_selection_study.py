"""Selection rules of experiments.selection_study on hand-made loss / penetration / outcomes."""
import numpy as np

from experiments import selection_study as ss
from hgd_jax.sim import COLLISION, SLIPPED, SUCCESS


def test_rules_pick_what_they_say():
    # 3 chains x 2 cases; case 0: chain 2 has the lowest loss but collides, chain 1 is clear
    loss = np.array([[0.5, 0.1], [0.3, 0.2], [0.1, 0.3]])
    pen = np.array([[0.0, 0.01], [0.0005, 0.02], [0.004, 0.03]])
    r = ss.choose(loss, pen, clear=1e-3)
    assert r["first"].tolist() == [0, 0]
    assert r["lowest loss"].tolist() == [2, 0]
    assert r["lowest loss, clear"].tolist() == [1, 0]  # case 1: none clear -> the lowest loss


def test_score_and_oracle():
    outcome = np.array([[SUCCESS, COLLISION], [SLIPPED, SUCCESS], [COLLISION, SUCCESS]])
    comp = np.array([[False, True], [True, True], [True, False]])
    s = ss.score({"first": np.array([0, 0]), "second": np.array([1, 1])}, outcome, comp)
    assert s["first"]["success"] == 0.0 and s["first"]["sim"] == 50.0 and s["first"]["collision"] == 50.0
    assert s["second"]["success"] == 50.0 and s["second"]["compliant"] == 100.0
    assert s["any (oracle)"]["success"] == 50.0 and s["any (oracle)"]["sim"] == 100.0
