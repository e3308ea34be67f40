"""experiments.eval_fewstep: key sets pooled, rows reused on a re-run of the same settings,
other settings refused (a tiny run: one object, two grasps, two short schedules)."""
import json

import pytest

from experiments import eval_fewstep
from hgd_jax.train import pretrained

A = "langevin:num_levels=2,steps_per_level=1,refine_steps=0"
B = "flow:solver=euler,num_steps=2,refine_steps=0"


def _argv(out, *schedules, grasps=2, seeds=("0", "1")):
    return ["--params", pretrained.pretrained_path("dit-small"), "--split", "val", "--categories", "can",
            "--grasps", str(grasps), "--points", "128", "--objects-per-call", "1", "--seeds", *seeds,
            "--schedules", *schedules, "--out", str(out)]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fewstep") / "r.json"
    assert eval_fewstep.main(_argv(out, A)) == 0
    return out, json.loads(out.read_text())


def test_key_sets_are_kept_apart_and_pooled(first_run):
    out, res = first_run
    row = res["schedules"][A]
    assert list(row["seeds"]) == ["0", "1"]
    per_seed = [row["seeds"][s]["success_pct"] for s in ("0", "1")]
    assert row["success_pct"] == pytest.approx(sum(per_seed) / 2)
    assert row["minus_first_pct"] == 0.0  # the first row is its own reference
    assert sum(row["outcome_pct"].values()) == pytest.approx(100.0)
    report = out.with_suffix(".md").read_text()
    assert "seed 0 / 1" in report and f"`{A}`" in report


def test_rerun_reuses_finished_rows_and_adds_new_ones(first_run, tmp_path, monkeypatch):
    out, res = first_run
    copy = tmp_path / "r.json"
    copy.write_text(out.read_text())
    calls = []
    real = eval_fewstep.sample_all
    monkeypatch.setattr(eval_fewstep, "sample_all", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert eval_fewstep.main(_argv(copy, A, B)) == 0
    again = json.loads(copy.read_text())
    assert len(calls) == 2  # only B, once per key set
    assert list(again["schedules"]) == [A, B]
    assert again["schedules"][A]["seeds"] == res["schedules"][A]["seeds"]
    diff = again["schedules"][B]["minus_first_pct"]
    expect = (again["schedules"][B]["success_pct"] - again["schedules"][A]["success_pct"])
    assert diff == pytest.approx(expect)  # equal object counts per seed: mean of pairs = difference of means
    # a shorter list drops the rows it does not name, and computes nothing
    calls.clear()
    assert eval_fewstep.main(_argv(copy, B, seeds=("1",))) == 0
    last = json.loads(copy.read_text())
    assert calls == [] and list(last["schedules"]) == [B] and list(last["schedules"][B]["seeds"]) == ["1"]
    assert last["schedules"][B]["seeds"]["1"] == again["schedules"][B]["seeds"]["1"]


def test_other_settings_are_refused_unless_overwrite(first_run, tmp_path):
    out, _ = first_run
    copy = tmp_path / "r.json"
    copy.write_text(out.read_text())
    with pytest.raises(SystemExit, match="other settings"):
        eval_fewstep.main(_argv(copy, A, grasps=3, seeds=("0",)))
    assert eval_fewstep.main(_argv(copy, A, grasps=3, seeds=("0",)) + ["--overwrite"]) == 0
    assert json.loads(copy.read_text())["settings"]["grasps_per_object"] == 3


@pytest.mark.parametrize("extra, message", [(["--task-schedules", A], "needs --demos"),
                                             (["--no-unguided"], "needs --demos"),
                                             (["--seeds", "0", "0"], "each seed once")])
def test_bad_flags(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        eval_fewstep.parse_args(_argv(tmp_path / "r.json", A) + extra)
    assert message in capsys.readouterr().err
