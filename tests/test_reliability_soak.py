"""benchmarks.soak at its CPU size: the stages count grasps, trials and non-finite values, write
their JSON after every call, and a soak stopped after one call and run again ends with the record
of an uninterrupted one (the calls' inputs depend only on the seed and their index)."""
import json

import pytest

from benchmarks import soak

TINY = ["--model", "tiny", "--schedule", "small", "--sim", "mujoco", "--grasps", "16", "--trials", "10",
        "--objects", "3", "--objects-per-call", "2", "--grasps-per-object", "4", "--candidates-per-object", "3",
        "--points", "64"]
VOLATILE = ("seconds", "device_bytes", "device_peak_bytes", "host_rss_bytes")


def _rows(path, stage):
    rec = json.loads(path.read_text())
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in rec["stages"][stage]["per_call"]], rec


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak") / "whole.json"
    assert soak.main(TINY + ["--out", str(out)]) == 0
    return out


def test_the_stages_count_everything(whole):
    rec = json.loads(whole.read_text())
    s, m = rec["summary"]["sample"], rec["summary"]["sim"]
    assert s["calls_done"] == s["calls"] == 2 and s["grasps"] == 16 and s["hands"] == 4
    assert s["nonfinite"] == 0 and s["flag_disagrees"] == 0
    assert m["calls_done"] == m["calls"] and m["trials"] >= 10 and sum(m["outcomes"].values()) == m["trials"]
    assert m["nonfinite_other"] == 0 and m["bad_outcome_codes"] == 0
    for row in rec["stages"]["sample"]["per_call"] + rec["stages"]["sim"]["per_call"]:
        assert row["host_rss_bytes"] > 0 and "device_bytes" in row  # memory after every call


def test_a_stopped_soak_resumes_to_the_uninterrupted_record(whole, tmp_path):
    out = tmp_path / "part.json"
    assert soak.main(TINY + ["--stage", "sample", "--max-calls", "1", "--out", str(out)]) == 0
    first, _ = _rows(out, "sample")
    assert [r["call"] for r in first] == [0]
    assert soak.main(TINY + ["--out", str(out)]) == 0
    for stage in ("sample", "sim"):
        got, rec = _rows(out, stage)
        want, ref = _rows(whole, stage)
        assert got == want, stage
    assert {k: v for k, v in rec["summary"]["sample"].items() if k not in ("device_bytes", "host_rss")} == \
        {k: v for k, v in ref["summary"]["sample"].items() if k not in ("device_bytes", "host_rss")}


def test_other_settings_are_refused(whole):
    with pytest.raises(SystemExit, match="other settings"):
        soak.main([a if a != "16" else "24" for a in TINY] + ["--out", str(whole)])


def test_a_stage_of_other_settings_is_refused_and_the_finished_stage_kept(whole, tmp_path):
    out = tmp_path / "changed.json"
    out.write_text(whole.read_text())
    with pytest.raises(SystemExit, match="sim stage with other settings"):
        soak.main(TINY + ["--sim-objects", "test", "--out", str(out)])
    rec = json.loads(out.read_text())
    del rec["stages"]["sim"]  # a record whose sample stage is done takes a sim stage of other settings
    out.write_text(json.dumps(rec))
    assert soak.main(TINY + ["--sim-objects", "test", "--stage", "sim", "--out", str(out)]) == 0
    got, rec = _rows(out, "sample")
    assert got == _rows(whole, "sample")[0]
    sim_stage = rec["stages"]["sim"]
    assert sim_stage["settings"]["sim_objects"] == "test" and sim_stage["calls_done"] == sim_stage["calls"]
    whole_sim = json.loads(whole.read_text())["stages"]["sim"]
    assert whole_sim["settings"]["sim_objects"] == "boxes"
    assert sum(rec["summary"]["sim"]["outcomes"].values()) == rec["summary"]["sim"]["trials"] >= 10
    test_names = {n for r in sim_stage["per_call"] for n in r["objects"]}
    box_names = {n for r in whole_sim["per_call"] for n in r["objects"]}
    assert all(n.startswith("box") for n in box_names) and not any(n.startswith("box") for n in test_names)


def test_memory_after_first_pass_starts_at_the_first_call_of_seen_objects():
    # the GPU soak's shape: device bytes grow while new object groups get checkers, then stay flat
    rows = [{"objects": [f"box{g}"], "device_bytes": 100 * (g + 1), "host_rss_bytes": 1000, "outcomes": {},
             "trials": 1, "nonfinite_unstable": 0, "nonfinite_other": 0, "bad_outcome_codes": 0,
             "mujoco_warnings": 0} for g in range(4)]
    rows += [dict(rows[i % 4], device_bytes=400) for i in range(12)]
    assert soak.first_repeat_call(rows) == 4
    assert soak.first_repeat_call(rows[:4]) is None
    summary = soak.summarize({"stages": {"sim": {"per_call": rows, "calls_done": 16, "calls": 16}}})["sim"]
    assert summary["device_bytes"]["growth"] > 0  # the whole run mixes the first pass in
    steady = summary["after_first_pass"]
    assert steady["from_call"] == 4 and steady["device_bytes"]["growth"] == 0
    rows[-1]["device_bytes"] = rows[-2]["device_bytes"] = rows[-3]["device_bytes"] = 800  # a leak shows
    assert soak.summarize({"stages": {"sim": {"per_call": rows, "calls_done": 16, "calls": 16}}}
                          )["sim"]["after_first_pass"]["device_bytes"]["growth"] == 1.0
