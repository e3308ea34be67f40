"""--guidance-scale / --beta of benchmark_tog reach the knobs; the sweep's grid and best pick (no runs)."""
import numpy as np
import pytest

from experiments import benchmark_tog, tune_guidance
from hgd_jax import api


def test_benchmark_knob_options_reach_the_knobs():
    dflt = benchmark_tog.knobs_from_args(benchmark_tog.parser().parse_args([]))
    ref = api.default_knobs()
    for a, b in zip(dflt.sampler + dflt.guidance, ref.sampler + ref.guidance):
        assert float(a) == float(b)
    kn = benchmark_tog.knobs_from_args(benchmark_tog.parser().parse_args(["--guidance-scale", "5", "--beta", "3"]))
    assert float(kn.sampler.guidance_scale) == 5.0 and float(kn.guidance.beta) == 3.0
    assert float(kn.sampler.step_size) == float(ref.sampler.step_size)
    assert float(kn.guidance.tau_region) == float(ref.guidance.tau_region)
    assert all(np.asarray(x).dtype == np.float32 for x in kn.sampler + kn.guidance)  # traced, no recompile
    kn = benchmark_tog.knobs_from_args(benchmark_tog.parser().parse_args(
        ["--knob", "approach_only=1", "--knob", "tau_direct=0.5"]))
    assert float(kn.guidance.approach_only) == 1.0 and np.isclose(float(kn.guidance.tau_direct), 0.5)
    for bad in ("approach_only", "no_such_knob=1", "beta=abc"):
        with pytest.raises(SystemExit):
            benchmark_tog.knobs_from_args(benchmark_tog.parser().parse_args(["--knob", bad]))


def test_tune_grid_and_best():
    args = tune_guidance.parser().parse_args(["--alphas", "5,10", "--betas", "3"])
    g = tune_guidance.grid(args)
    assert [s["guidance_scale"] for s in g] == [5.0, 10.0] and all(s["beta"] == 3.0 for s in g)
    assert all(s["gamma"] == 0.0 for s in g)  # the paper's guidance unless --gammas asks
    g2 = tune_guidance.grid(tune_guidance.parser().parse_args(["--alphas", "5", "--betas", "3", "--gammas", "0,2"]))
    assert [s["gamma"] for s in g2] == [0.0, 2.0]
    assert all(s["pad_weight"] == 0.0 for s in g2)
    g3 = tune_guidance.grid(tune_guidance.parser().parse_args(["--alphas", "5", "--betas", "3", "--pad-weights", "0,0.1"]))
    assert [s["pad_weight"] for s in g3] == [0.0, 0.1]
    assert tune_guidance.setting_key(g3[0]) != tune_guidance.setting_key(g3[1])
    g4 = tune_guidance.grid(tune_guidance.parser().parse_args(["--alphas", "5", "--betas", "3",
                                                               "--refine-guidances", "1,0"]))
    assert [s["refine_guidance"] for s in g4] == [1.0, 0.0]
    assert tune_guidance.setting_key(g4[0]) != tune_guidance.setting_key(g4[1])
    g5 = tune_guidance.grid(tune_guidance.parser().parse_args(["--alphas", "5", "--betas", "3",
                                                               "--tau-directs", "0.35,0.785", "--approach-only", "0,1"]))
    assert [(s["tau_direct"], s["approach_only"]) for s in g5] == [(0.35, 0.0), (0.35, 1.0), (0.785, 0.0), (0.785, 1.0)]
    assert len({tune_guidance.setting_key(s) for s in g5}) == 4
    d = api.default_knobs()
    want = {"guidance_scale": d.sampler.guidance_scale, "beta": d.guidance.beta,
            "step_size": d.sampler.step_size, "noise_scale": d.sampler.noise_scale, "gamma": d.guidance.gamma,
            "pad_weight": d.guidance.pad_weight, "refine_guidance": d.sampler.refine_guidance,
            "tau_direct": d.guidance.tau_direct, "approach_only": d.guidance.approach_only,
            "pad_region_weight": d.guidance.pad_region_weight, "pad_region_radius": d.guidance.pad_region_radius,
            "pad_gap_weight": d.guidance.pad_gap_weight}
    assert set(want) == set(tune_guidance.DEFAULT)
    assert all(np.isclose(tune_guidance.DEFAULT[k], float(v)) for k, v in want.items())
    rows = [{"name": "a", "success": 40.0, "collision": 20.0, "knobs": dict(tune_guidance.DEFAULT)},
            {"name": "b", "success": 40.0, "collision": 10.0, "knobs": {**tune_guidance.DEFAULT, "beta": 3.0}},
            {"name": "c", "success": 30.0, "collision": 0.0, "knobs": dict(tune_guidance.DEFAULT)}]
    assert tune_guidance.pick_best(rows) == "b"
    rows.append({"name": "d", "success": 40.0, "collision": 10.0, "knobs": {**tune_guidance.DEFAULT, "gamma": 5.0}})
    assert tune_guidance.pick_best(rows) == "b"  # tie: the one nearer the defaults
    rows.append({"name": "e", "success": 40.0, "collision": 10.0,
                 "knobs": {**tune_guidance.DEFAULT, "refine_guidance": 0.0}})
    assert tune_guidance.pick_best(rows) == "b"  # a zero knob is far from its default, not a crash
