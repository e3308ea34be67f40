"""Command lines say what they do: benchmarks.latency's help names only files of the
repository and its JSON goes under runs/ by default; experiments.train builds make_dataset's
default dataset (one folder, one config, either order) and says which labeller it uses."""
import argparse
import pathlib
import re
import subprocess
import sys

import pytest

from benchmarks import latency
from experiments import make_dataset, train

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_latency_help_names_only_files_in_the_repository():
    r = subprocess.run([sys.executable, "-m", "benchmarks.latency", "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    paths = set(re.findall(r"[\w.-]+(?:/[\w.-]+)+\.(?:json|md|py|csv|npz)", r.stdout))
    assert paths, r.stdout
    missing = [p for p in paths if not (REPO / p).is_file()]
    assert missing == [], missing
    assert "runs/latency/latency-<device>.json" in r.stdout


@pytest.mark.parametrize("device", ["cpu (x86_64, 2 cores)", "NVIDIA H100 80GB HBM3"])
def test_latency_writes_under_runs_by_default(device):
    out = pathlib.PurePath(latency.default_out(device))
    assert out.parts[0] == "runs" and out.suffix == ".json" and "results" not in out.parts


def test_train_builds_make_datasets_default_dataset(monkeypatch, tmp_path, capsys):
    data = str(tmp_path / "grasps_cpu")
    seen = []

    class Built(Exception):
        pass

    def fake_main(argv):
        seen.append(make_dataset.parse_args(argv))
        raise Built

    monkeypatch.setattr(make_dataset, "main", fake_main)
    with pytest.raises(Built):
        train.load_records(train.parse_args(["--data", data]))
    want = make_dataset.parse_args(["--out", data])
    assert vars(seen[0]) == vars(want)  # the same settings as `make_dataset --out DATA`: one config
    assert make_dataset.parse_args([]).out == train.parse_args([]).data  # the README's order shares the folder
    err = capsys.readouterr().err
    assert "plain MuJoCo labels on the CPU" in err and "MJX" not in err


def test_schedule_specs_set_config_fields_and_knobs():
    from experiments.cli import parse_schedule
    from hgd_jax.diffusion import langevin as sampler_lib
    from hgd_jax.diffusion import probability_flow
    cfg, knobs = latency.schedule_config("flow:guidance_substeps=3,num_steps=5,noise_scale=0.25")
    default = probability_flow.default_config()
    assert (cfg.guidance_substeps, cfg.num_steps, cfg.drift_gain) == (3, 5, default.drift_gain)
    assert float(knobs.noise_scale) == 0.25
    named, named_knobs = latency.schedule_config("flow-unrolled")
    assert named.substep_unroll == default.guidance_substeps
    assert float(named_knobs.noise_scale) == float(sampler_lib.default_knobs().noise_scale) != 0.25
    for bad, msg in (("flow:no_such_field=1", "unknown keys"), ("flow:guidance_substeps", "key=value"),
                     ("paper:num_levels=3", "fixed"), ("heun:num_steps=3", "kind")):
        with pytest.raises(ValueError, match=msg):
            parse_schedule(bad)
    with pytest.raises(ValueError, match="unknown schedule"):
        latency.schedule_config("fast")


def test_sim_throughput_objects_of_a_padded_layout():
    from benchmarks import sim_throughput
    objs = sim_throughput.throughput_objects(sim_throughput.objects_arg("padded:2,0,1,3"), 5)
    assert len(objs) == 5 and len({o.name for o in objs}) == 2
    for o in objs:
        counts = tuple(sum(p.kind == k for p in o.primitives) for k in ("box", "sphere", "capsule", "convex"))
        assert counts == (2, 0, 1, 3)
    assert [o.primitives[0].kind for o in sim_throughput.throughput_objects("boxes", 3)] == ["box"] * 3
    for bad in ("padded:1,2", "padded:0,0,0,0", "padded:a,b,c,d", "layout:1,1,1,1", "spheres"):
        with pytest.raises(argparse.ArgumentTypeError, match="padded:B,S,C,H"):
            sim_throughput.objects_arg(bad)


def test_latency_card_keeps_one_call_per_command(tmp_path):
    card = str(tmp_path / "latency-card.json")
    cmd = latency.run_command(["--grasps", "1", "--out", "x.json", "--into=card.json", "--schedule", "paper,flow"])
    assert cmd == "python -m benchmarks.latency --grasps 1 --schedule paper,flow"
    run = {"device": "cpu (x86_64, 2 cores)", "model": "paper", "points": 1024, "jax": "0.10.2", "schedules": {},
           "repeats": 5, "command": cmd, "rows": [{"median_s": 1.0}]}
    latency.merge_into(card, run, "2026-12-01")
    latency.merge_into(card, {**run, "command": cmd + " --repeats 5"}, "2026-12-02")
    doc = latency.merge_into(card, {**run, "rows": [{"median_s": 0.5}]}, "2026-12-03")  # the same command again
    assert [(c["command"], c["date"], c["rows"][0]["median_s"]) for c in doc["calls"]] == [
        (cmd + " --repeats 5", "2026-12-02", 1.0), (cmd, "2026-12-03", 0.5)]
    with pytest.raises(ValueError, match="this run is"):
        latency.merge_into(card, {**run, "device": "NVIDIA H100 80GB HBM3"}, "2026-12-04")
