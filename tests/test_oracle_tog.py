"""The feasibility oracle of a demo set: counts are consistent and easy demonstrations are feasible."""
import pytest

from experiments import oracle_tog
from hgd_jax.demos.cases import load_cases
from hgd_jax.hand.builtin import builtin_hand


@pytest.fixture(scope="module")
def knife_cases(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    cases, _ = load_cases(str(d), "test", 1, 0, ("knife",), ("use", "handover"), builtin_hand(), 256, 0,
                          progress=False)
    return cases


def test_oracle_rows_are_consistent_and_a_knife_is_graspable(knife_cases):
    rows = oracle_tog.oracle(knife_cases, 300, 4, "reference", 0, progress=False)
    assert [r["task"] for r in rows] == [c.record.spec.task for c in knife_cases]
    for r in rows:
        assert 0 <= r["held"] <= r["simulated"] <= min(r["compliant"], 4) and r["compliant"] <= r["candidates"]
        assert r["feasible"] == (r["held"] > 0)
    # a knife handle / blade fits the open hand: some compliant candidate holds
    assert any(r["feasible"] for r in rows)
    s = oracle_tog.summarize(rows)
    assert s["all"]["n"] == len(rows)
    assert s["all"]["feasible"] + s["all"]["no_compliant_candidate"] + s["all"]["compliant_none_held"] == \
        pytest.approx(100.0)


def test_summary_of_known_rows():
    rows = [{"category": "mug", "task": "use", "part": "handle", "compliant": 3, "feasible": True},
            {"category": "mug", "task": "hold", "part": "body", "compliant": 0, "feasible": False},
            {"category": "bowl", "task": "hold", "part": "body", "compliant": 5, "feasible": False},
            {"category": "bowl", "task": "use", "part": "body", "compliant": 1, "feasible": True}]
    s = oracle_tog.summarize(rows)
    assert s["all"] == {"n": 4, "feasible": 50.0, "no_compliant_candidate": 25.0, "compliant_none_held": 25.0}
    assert s["category"]["mug"]["feasible"] == 50.0 and s["task"]["hold"]["feasible"] == 0.0
    assert s["part"]["body"]["n"] == 3
