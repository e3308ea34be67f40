"""benchmark_tog --small end to end on the CPU (tiny sizes) and the demo / visualize scripts."""
import json

import pytest

from experiments import benchmark_tog, tog_methods
from hgd_jax.demos import scoring


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """One demo set (knife, use) for every run of this file: written by the first, read after."""
    return str(tmp_path_factory.mktemp("tog") / "demos")


def test_benchmark_small_runs_and_writes_every_method(tmp_path, demos):
    out, rep = tmp_path / "tog.json", tmp_path / "tog.md"
    benchmark_tog.main(["--small", "--categories", "knife", "--tasks", "use", "--num-points", "256",
                        "--demos", demos, "--out", str(out), "--report", str(rep),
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


def test_a_run_cut_short_keeps_the_methods_it_finished(tmp_path, monkeypatch, demos):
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
                            "--methods", f"{first},{second}", "--demos", demos,
                            "--out", str(out), "--quiet"])
    except KeyboardInterrupt:
        pass
    res = json.loads(out.read_text())
    assert list(res["methods"]) == [first] and res["meta"]["methods_planned"] == [first, second]
    assert res["methods"][first]["n"] == 1


def test_a_methods_grasps_do_not_depend_on_the_method_order(tmp_path, monkeypatch, demos):
    built, real = {}, benchmark_tog.build_methods

    def build_once(methods, *a, **kw):  # both runs share the jitted methods (one compile each)
        if tuple(sorted(methods)) not in built:
            built[tuple(sorted(methods))] = real(sorted(methods), *a, **kw)
        return built[tuple(sorted(methods))]
    monkeypatch.setattr(benchmark_tog, "build_methods", build_once)
    runs = []
    for order in ("rta_sv,hgdd_2", "hgdd_2,rta_sv"):
        out = tmp_path / f"tog-{len(runs)}.json"
        benchmark_tog.main(["--small", "--categories", "knife", "--tasks", "use", "--num-points", "256",
                            "--methods", order, "--demos", demos, "--out", str(out), "--quiet"])
        runs.append(json.loads(out.read_text())["methods"])
    a, b = runs
    assert list(a) == ["rta_sv", "hgdd_2"] and list(b) == ["hgdd_2", "rta_sv"]
    for m in a:
        assert [c["pose"] for c in a[m]["cases"]] == [c["pose"] for c in b[m]["cases"]]
        assert a[m]["success"] == b[m]["success"] and a[m]["outcomes"] == b[m]["outcomes"]
    case = a["hgdd_2"]["cases"][0]
    assert 0.0 <= case["probability"] <= 1.0 and case["candidate"] in (0, 1) and case["pad_distance"] >= 0.0
    import jax
    k = jax.random.PRNGKey(0)
    ka, kb = tog_methods.method_key(k, "hgd_1"), tog_methods.method_key(k, "hgd_100")
    assert not (jax.random.key_data(ka) == jax.random.key_data(kb)).all()
    assert (jax.random.key_data(ka) == jax.random.key_data(tog_methods.method_key(k, "hgd_1"))).all()
