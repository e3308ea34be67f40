"""benchmark_tog --small end to end on the CPU (tiny sizes) and the demo / visualize scripts."""
import json

from experiments import benchmark_tog, tog_methods
from hgd_jax.demos import scoring


def test_benchmark_small_runs_and_writes_every_method(tmp_path):
    out, rep = tmp_path / "tog.json", tmp_path / "tog.md"
    benchmark_tog.main(["--small", "--categories", "knife", "--tasks", "use", "--num-points", "256",
                        "--demos", str(tmp_path / "demos"), "--out", str(out), "--report", str(rep),
                        "--plots", str(tmp_path), "--quiet"])
    res = json.loads(out.read_text())
    assert set(res["methods"]) == set(benchmark_tog.SMALL_METHODS)
    for m, r in res["methods"].items():
        assert r["n"] == 1 and 0.0 <= r["success"] <= min(r["sim"], r["compliant"]) <= 100.0
        assert r["time_mean"] > 0 and set(r["per_category"]) == {"knife"}
        assert sum(r["outcomes"].values()) == 1
        assert 0.0 <= r["success_authors"] <= r["sim"] and sum(r["failures"].values()) == 1
        assert (r["failures"]["success"] == 1) == (r["success"] == 100.0)
        case = r["cases"][0]
        assert len(case["pose"]) == 12 and len(case["pad_parts"]) == 2 and isinstance(case["region_ok"], bool)
    md = rep.read_text()
    assert "| method |" in md and "| samples |" in md and "| category |" in md and "| why not a success" in md
    assert (tmp_path / "tog_success_vs_time.png").stat().st_size > 1000
    assert (tmp_path / "tog_per_category.png").stat().st_size > 1000


def test_failure_breakdown_gives_each_demo_one_reason():
    held = [1, 1, 1, 0, 0, 1, 0]
    pads = [1, 0, 1, 1, 0, 1, 1]
    appr = [1, 1, 0, 1, 1, 1, 1]
    demo_on_part = [1, 1, 1, 1, 1, 1, 0]
    f = scoring.failure_breakdown(held, pads, appr, demo_on_part)
    assert f == {"success": 2, "demo_region_off_part": 1, "held_pads_off_part": 1, "held_approach_off": 1,
                 "not_held_compliant": 1, "not_held_not_compliant": 1}
    assert sum(f.values()) == len(held)


def test_a_run_cut_short_keeps_the_methods_it_finished(tmp_path, monkeypatch):
    out = tmp_path / "tog.json"
    real, calls = tog_methods.run_method, []

    def run_method(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # cut during the second method
        return real(*a, **kw)
    monkeypatch.setattr(tog_methods, "run_method", run_method)
    first, second = benchmark_tog.SMALL_METHODS[:2]
    try:
        benchmark_tog.main(["--small", "--categories", "knife", "--tasks", "use", "--num-points", "256",
                            "--methods", f"{first},{second}", "--demos", str(tmp_path / "demos"),
                            "--out", str(out), "--quiet"])
    except KeyboardInterrupt:
        pass
    res = json.loads(out.read_text())
    assert list(res["methods"]) == [first] and res["meta"]["methods_planned"] == [first, second]
    assert res["methods"][first]["n"] == 1
