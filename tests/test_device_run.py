"""benchmarks.device_run (the lent-GPU runner) and benchmarks.attention, on the CPU.

The runner tests inject a registry of tiny stages (their commands are ``python -c`` one-liners)
and a fixed DeviceInfo, so they exercise the loop, the budget, the records and the pack, not
the benchmarks.  One test runs the real ``attention`` stage end to end through ``main``.
"""
import importlib.metadata
import json
import math
import os
import sys
import tarfile

import jax
import numpy as np
import pytest

from benchmarks import attention, device_run
from benchmarks.device_run import Stage, StageError

DEV = device_run.DeviceInfo(card="test card", jax=jax.__version__, devices=["cpu:0"], platform="cpu", mujoco=None)


def _py(code: str) -> list:
    return [sys.executable, "-c", code]


def write_json(name: str, value) -> Stage:
    """A stage whose one command writes ``{"value": value}`` to ``name`` in the output folder."""
    def fn(ctx):
        ctx.run(_py(f"import json; json.dump({{'value': {value!r}}}, open({ctx.path(name)!r}, 'w'))"), name + ".log")
    return Stage(fn, 30, f"writes {name}")


def inspect_previous(seen: dict) -> Stage:
    """A stage that records what the output folder holds when it starts."""
    def fn(ctx):
        seen["files"] = sorted(p.name for p in ctx.out_dir.iterdir())
        seen["summary"] = json.loads((ctx.out_dir / device_run.SUMMARY).read_text())
        with tarfile.open(ctx.out_dir / device_run.PACK) as tar:
            seen["packed"] = tar.getnames()
    return Stage(fn, 30, "looks at the folder")


def run(tmp_path, registry, names, budget_s=120.0, options=None):
    return device_run.run_stages(names, registry, budget_s, tmp_path, DEV, {}, options)


def by_stage(summary):
    return {r["stage"]: r for r in summary["stages"]}


def test_a_stage_json_and_pack_exist_before_the_next_stage_starts(tmp_path):
    seen = {}
    reg = {"first": write_json("first.json", 1), "second": inspect_previous(seen)}
    summary = run(tmp_path, reg, ["first", "second"])
    assert "first.json" in seen["files"]
    assert [r["stage"] for r in seen["summary"]["stages"]] == ["first", "second"]
    first = seen["summary"]["stages"][0]
    assert first["status"] == "ok" and first["files"] == ["first.json", "first.json.log"]
    assert seen["summary"]["stages"][1]["status"] == "running"
    assert "first.json" in seen["packed"] and device_run.SUMMARY in seen["packed"]
    assert [r["status"] for r in summary["stages"]] == ["ok", "ok"]
    for r in summary["stages"]:
        assert r["card"] == "test card" and r["jax"] == jax.__version__ and r["date"]


def test_stages_joined_by_plus_run_at_once_and_deliver_together(tmp_path):
    def waits_for(mine: str, other: str) -> Stage:
        """Writes its flag, then waits (at most 400 polls of 50 ms) for the other stage's flag."""
        code = (f"import time, pathlib; d = pathlib.Path({str(tmp_path / 'work')!r}); (d / {mine!r}).write_text('x')\n"
                f"for _ in range(400):\n    if (d / {other!r}).exists(): break\n    time.sleep(0.05)\n"
                f"(d / ({mine!r} + '.saw')).write_text(str((d / {other!r}).exists()))")

        def fn(ctx):
            ctx.run(_py(code), mine + ".log")
        return Stage(fn, 30, mine)

    work, out = tmp_path / "work", tmp_path / "out"
    (out / "stale.txt").parent.mkdir(parents=True)
    (out / "stale.txt").write_text("x")
    reg = {"a": waits_for("a.flag", "b.flag"), "b": waits_for("b.flag", "a.flag"), "c": write_json("c.json", 1)}
    assert device_run.stage_groups(["a+b", "c"]) == [["a", "b"], ["c"]]
    summary = device_run.run_stages(["a+b", "c"], reg, 120.0, work, DEV, {}, None, deliver_dir=out)
    recs = by_stage(summary)
    assert [r["stage"] for r in summary["stages"]] == ["a", "b", "c"]
    assert (work / "a.flag.saw").read_text() == "True" and (work / "b.flag.saw").read_text() == "True"  # overlapped
    assert recs["a"]["status"] == recs["b"]["status"] == recs["c"]["status"] == "ok"
    assert recs["a"]["group"] == recs["b"]["group"] == "a+b" and "group" not in recs["c"]
    assert "a.flag" in recs["a"]["files"] and "b.flag" in recs["a"]["files"] and recs["c"]["files"] == [
        "c.json", "c.json.log"]
    assert sorted(p.name for p in out.iterdir()) == [device_run.PACK, device_run.SUMMARY]  # one delivery
    with pytest.raises(ValueError, match="twice"):
        device_run.run_stages(["a+b", "a"], reg, 120.0, work, DEV, {}, None)
    with pytest.raises(ValueError, match="unknown"):
        device_run.run_stages(["a+nope"], reg, 120.0, work, DEV, {}, None)


def test_a_stage_over_the_budget_is_skipped_and_the_next_one_still_runs(tmp_path):
    reg = {"big": Stage(write_json("big.json", 0).fn, 1000, "too long"), "small": write_json("small.json", 2)}
    summary = run(tmp_path, reg, ["big", "small"], budget_s=100)
    rec = by_stage(summary)
    assert rec["big"]["status"] == "skipped" and "1000" in rec["big"]["reason"]
    assert not (tmp_path / "big.json").exists()
    assert rec["small"]["status"] == "ok"
    assert json.loads((tmp_path / "small.json").read_text()) == {"value": 2}
    # a --set timeout that fits brings it back
    summary = run(tmp_path, reg, ["big"], budget_s=100, options={"big": {"timeout": "20"}})
    assert by_stage(summary)["big"]["status"] == "ok" and by_stage(summary)["big"]["timeout_s"] == 20
    # one that nearly fits (at least SHORTEN_MIN_FRACTION of its timeout left) runs in what is left
    summary = run(tmp_path, reg, ["big"], budget_s=100, options={"big": {"timeout": "110"}})
    rec = by_stage(summary)["big"]
    assert rec["status"] == "ok" and rec["shortened_from_s"] == 110 and 0.8 * 110 <= rec["timeout_s"] <= 100


def test_failed_raising_and_timed_out_stages_are_recorded_and_later_stages_run(tmp_path):
    def exits_3(ctx):
        ctx.run(_py("import sys; sys.exit(3)"), "exit3.log")

    def raises(ctx):
        raise StageError("no dataset folder")

    def sleeps(ctx):
        ctx.run(_py(f"import os, time; open({ctx.path('pid.txt')!r}, 'w').write(str(os.getpid())); time.sleep(60)"),
                "sleep.log")

    def finding(ctx):  # exit status 1 declared acceptable (lapack_deadlock's "deadlocked")
        ctx.run(_py("import sys; sys.exit(1)"), "finding.log", ok_codes=(0, 1))

    reg = {"exits": Stage(exits_3, 30, ""), "raises": Stage(raises, 30, ""), "sleeps": Stage(sleeps, 2, ""),
           "finding": Stage(finding, 30, ""), "last": write_json("last.json", 3)}
    summary = run(tmp_path, reg, list(reg))
    rec = by_stage(summary)
    assert rec["exits"]["status"] == "failed" and rec["exits"]["returncode"] == 3
    assert rec["raises"]["status"] == "failed" and "no dataset folder" in rec["raises"]["error"]
    assert rec["sleeps"]["status"] == "timeout" and rec["sleeps"]["commands"][0]["timed_out"]
    with pytest.raises(ProcessLookupError):  # killed at its deadline, not left running
        os.kill(int((tmp_path / "pid.txt").read_text()), 0)
    assert rec["finding"]["status"] == "ok" and rec["finding"]["returncode"] == 1
    assert rec["last"]["status"] == "ok"
    assert json.loads((tmp_path / device_run.SUMMARY).read_text()) == json.loads(json.dumps(summary))


def test_pack_holds_the_results_but_not_parameters_or_archives(tmp_path):
    def many(ctx):
        for name in ("a.json", "sub/b.json", "params.npz", "cache.tgz"):
            with open(ctx.path(name), "w") as f:
                f.write("x")
    summary = run(tmp_path, {"many": Stage(many, 30, "")}, ["many"])
    assert by_stage(summary)["many"]["files"] == ["a.json", "cache.tgz", "params.npz", "sub/b.json"]
    with tarfile.open(tmp_path / device_run.PACK) as tar:
        names = set(tar.getnames())
    assert {"a.json", "sub/b.json", device_run.SUMMARY} <= names
    assert not {"params.npz", "cache.tgz", device_run.PACK} & names


def test_bad_stage_lists_and_options_raise_clear_errors(tmp_path):
    reg = {"one": write_json("one.json", 1)}
    with pytest.raises(ValueError, match="unknown stages"):
        run(tmp_path, reg, ["one", "two"])
    with pytest.raises(ValueError, match="named twice"):
        run(tmp_path, reg, ["one", "one"])
    with pytest.raises(ValueError, match="unknown stage"):
        device_run.parse_sets(["nope.grasps=1"], device_run.STAGES)
    with pytest.raises(ValueError, match="has no option"):
        device_run.parse_sets(["sim.nope=1"], device_run.STAGES)
    with pytest.raises(ValueError, match="STAGE.KEY=VALUE"):
        device_run.parse_sets(["sim"], device_run.STAGES)
    with pytest.raises(ValueError, match="positive"):
        device_run.parse_sets(["sim.timeout=-3"], device_run.STAGES)
    assert device_run.parse_sets(["sim.batch_sizes=1,2", "sim.timeout=9", "agreement.sets=min_mass=0+x=1"],
                                 device_run.STAGES) == {"sim": {"batch_sizes": "1,2", "timeout": "9"},
                                                        "agreement": {"sets": "min_mass=0+x=1"}}
    with pytest.raises(SystemExit):
        device_run.main(["nope", "--out", str(tmp_path)])


def test_list_names_every_registered_stage(capsys):
    assert device_run.main(["--list"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|")[1].strip() for line in out.splitlines()[2:]]
    assert rows == list(device_run.STAGES)
    for name, st in device_run.STAGES.items():
        assert st.description and st.timeout_s > 0 and name in out
    # every stage the shell family ran, and the new one
    assert {"latency", "latency_pallas", "latency_objects", "latency_cmdbuf", "profile_step", "sim", "agreement",
            "recheck_tog", "eval_sampler", "benchmark_tog", "train", "multi_gpu", "lapack_deadlock", "jax_cache",
            "attention"} <= set(device_run.STAGES)


def test_dry_run_builds_every_stage_command_with_flags_its_module_has(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    out = tmp_path / "out"
    rc = device_run.main([*device_run.STAGES, "--dry-run", "--budget-s", "100000", "--out", str(out),
                          "--set", f"train.data={data}"])
    assert rc == 0
    summary = json.loads((out / device_run.SUMMARY).read_text())
    assert [r["stage"] for r in summary["stages"]] == list(device_run.STAGES)
    assert {r["status"] for r in summary["stages"]} == {"ok"}
    n = 0
    for r in summary["stages"]:
        for c in r["commands"]:
            module = c["argv"][c["argv"].index("-m") + 1]
            src = (device_run.REPO / (module.replace(".", "/") + ".py")).read_text()
            src += (device_run.REPO / "experiments" / "cli.py").read_text()  # the shared options
            for flag in [a for a in c["argv"] if a.startswith("--")]:
                assert f'"{flag}"' in src, (module, flag)
                n += 1
    assert n > 50
    assert not list(out.glob("*.log"))  # nothing ran


def test_stage_helpers():
    assert device_run.agreement_sets("default,min_mass=0.02+contact_midpoint=false") == [
        ("", []), ("-min_mass-0.02-contact_midpoint-false", ["min_mass=0.02", "contact_midpoint=false"])]
    with pytest.raises(StageError):
        device_run.agreement_sets("min_mass")
    plain = {"rows": [{"backbone": "dit", "kernel": "xla", "objects": 1, "grasps": g, "median_s": s}
                      for g, s in ((1, 0.02), (100, 0.05))]}
    cmd = {"rows": [{"backbone": "dit", "kernel": "xla", "objects": 1, "grasps": 1, "median_s": 0.03}]}
    (r,) = device_run.cmdbuf_ratios(plain, cmd)
    assert r["grasps"] == 1 and math.isclose(r["cmdbuf_over_plain"], 1.5) and r["schedule"] == "paper"
    # rows of several schedules are paired by schedule, not mixed
    two = lambda rows: {"rows": [{"backbone": "dit", "kernel": "xla", "objects": 1, "grasps": 1, "schedule": n, "median_s": m}
                                 for n, m in rows]}
    ratios = device_run.cmdbuf_ratios(two([("paper", 0.02), ("flow", 0.004)]), two([("paper", 0.01), ("flow", 0.003)]))
    assert {r["schedule"]: round(r["cmdbuf_over_plain"], 6) for r in ratios} == {"paper": 0.5, "flow": 0.75}


def test_checkpoint_args(tmp_path):
    assert device_run.checkpoint_args("shipped", tmp_path) == []
    with pytest.raises(StageError, match="missing"):
        device_run.checkpoint_args(str(tmp_path), tmp_path)
    for bb in ("dit", "mlp"):
        (tmp_path / f"{bb}_params.npz").write_bytes(b"")
        (tmp_path / "train" / bb).mkdir(parents=True)
        (tmp_path / "train" / bb / "params.npz").write_bytes(b"")
    assert device_run.checkpoint_args(str(tmp_path), tmp_path) == [
        "--params", str(tmp_path / "dit_params.npz"), "--params-mlp", str(tmp_path / "mlp_params.npz")]
    assert device_run.checkpoint_args("train", tmp_path)[1] == str(tmp_path / "train" / "dit" / "params.npz")


def test_train_resume_copies_the_state_and_passes_resume(tmp_path):
    data, resume, out = tmp_path / "data", tmp_path / "resume", tmp_path / "out"
    data.mkdir()
    (resume / "mlp").mkdir(parents=True)
    (resume / "mlp" / "state.npz").write_bytes(b"state")
    (resume / "mlp" / "log.csv").write_text("step,loss\n")
    opts = {**device_run.STAGES["train"].options, "backbones": "mlp", "data": str(data), "resume": str(resume)}
    ctx = device_run.StageContext("train", out, 0.0, opts, {})
    ((argv, log),) = device_run.train_jobs(ctx, 100)
    assert "--resume" in argv and argv[argv.index("--out") + 1] == str(out / "train" / "mlp")
    assert (out / "train" / "mlp" / "state.npz").read_bytes() == b"state" and log == "train_mlp.log"
    with pytest.raises(StageError, match="state.npz"):
        device_run.train_jobs(device_run.StageContext("train", out, 0.0, {**opts, "backbones": "dit"}, {}), 100)
    with pytest.raises(StageError, match="dataset"):
        device_run.train_jobs(device_run.StageContext("train", out, 0.0, {**opts, "data": str(tmp_path / "x")}, {}), 100)


def test_soak_stage_continues_a_carried_file_and_shares_its_time(tmp_path):
    resume, out = tmp_path / "soak-returned.json", tmp_path / "out"
    resume.write_text('{"calls": 3}')
    calls = []

    class Recording(device_run.StageContext):
        def run(self, argv, log, **kw):
            calls.append((argv, log, kw["timeout"]))

    import time
    opts = {**device_run.STAGES["soak"].options, "resume": str(resume), "args": "--model dit-small"}
    device_run.stage_soak(Recording("soak", out, time.monotonic() + 200, opts, {}))
    assert (out / "soak-gpu.json").read_text() == '{"calls": 3}'  # the carried run is continued
    (a, la, ta), (b, lb, tb) = calls
    assert [x[x.index("--stage") + 1] for x in (a, b)] == ["sample", "sim"] and (la, lb) == ("soak-sample.log", "soak-sim.log")
    assert a[a.index("--out") + 1] == b[b.index("--out") + 1] == str(out / "soak-gpu.json") and a[-2:] == ["--model", "dit-small"]
    budget_a = float(a[a.index("--budget-s") + 1])
    assert 70 < budget_a < 100 and math.isclose(ta, budget_a + device_run.SOAK_MARGIN_S, abs_tol=1)  # half the time, less the margins
    resume.write_text('{"calls": 9}')  # an output already there is not replaced by the carried file
    device_run.stage_soak(Recording("soak", out, time.monotonic() + 200, opts, {}))
    assert (out / "soak-gpu.json").read_text() == '{"calls": 3}'
    with pytest.raises(StageError, match="sample and/or sim"):
        device_run.stage_soak(Recording("soak", out, time.monotonic() + 200, {**opts, "stages": "sample,label"}, {}))
    with pytest.raises(StageError, match="too little"):
        device_run.stage_soak(Recording("soak", out, time.monotonic() + 30, opts, {}))


def test_label_stage_runs_disjoint_processes_with_their_own_ids_and_cpu_env(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    jobs = []

    class Recording(device_run.StageContext):
        def run_parallel(self, js, **kw):
            jobs.append((js, kw["env"]))

    import time
    carried = tmp_path / "partial"
    carried.mkdir()
    (carried / "obj-1234.npy").write_bytes(b"x")
    opts = {**device_run.STAGES["label"].options, "labeller": "mujoco", "processes": "3", "process_count": "5",
            "process_offset": "2", "skip": "", "partial": str(carried)}
    device_run.stage_label(Recording("label", out, time.monotonic() + 300, opts, {}))
    assert (out / "labels" / "partial" / "obj-1234.npy").read_bytes() == b"x"  # carried in before the labellers start
    (js, env), = jobs
    argvs = [a for a, _ in js]
    assert [a[a.index("--process-id") + 1] for a in argvs] == ["2", "3", "4"]
    assert {a[a.index("--num-processes") + 1] for a in argvs} == {"5"}
    assert len({a[a.index("--stats-out") + 1] for a in argvs}) == 3 and len({log for _, log in js}) == 3
    assert {a[a.index("--out") + 1] for a in argvs} == {str(out / "labels/")}  # one folder, a manifest part each
    assert env["JAX_PLATFORMS"] == "cpu" and env["OMP_NUM_THREADS"] == "1"
    jobs.clear()
    device_run.stage_label(Recording("label", out, time.monotonic() + 300, {**opts, "labeller": "mjx"}, {}))
    assert "JAX_PLATFORMS" not in jobs[0][1]  # the MJX labeller keeps the GPU
    with pytest.raises(StageError, match="do not fit"):
        device_run.stage_label(Recording("label", out, time.monotonic() + 300, {**opts, "process_offset": "3"}, {}))


def test_download_command_pins_the_versions_tested_here():
    cmd = device_run.download_wheels_command("w")
    assert cmd[cmd.index("-d") + 1] == "w" and "--no-deps" in cmd and "3.12" in cmd
    pins = dict(w.split("==") for w in device_run.WHEELS)
    for dist in ("mujoco", "mujoco-mjx", "trimesh"):
        assert pins[dist] == importlib.metadata.version(dist)
        assert f"{dist}=={pins[dist]}" in cmd


def test_a_wheel_folder_missing_what_a_stage_imports_is_named(tmp_path, capsys):
    def folder(name, dists):
        d = tmp_path / name
        d.mkdir()
        for dist in dists:  # wheel files are named with underscores, e.g. mujoco_mjx-3.17.0-py3-none-any.whl
            (d / f"{dist.replace('-', '_')}-1.0-py3-none-any.whl").write_bytes(b"")
        return d
    every = [w.split("==")[0] for w in device_run.WHEELS]
    tqdm_only = folder("tqdm_only", ["tqdm"])
    plain = folder("plain", [d for d in every if d != "mujoco-mjx"])
    reg = device_run.STAGES
    lack = device_run.missing_wheels(["latency", "train"], {}, reg, tqdm_only)
    assert lack == {}  # latency imports nothing carried; train on a dataset folder only tqdm
    lack = device_run.missing_wheels(["train"], {"train": {"labels": "data/labels_gpu"}}, reg, tqdm_only)
    assert lack == {"train": ["manifold3d", "trimesh"]}  # label shards build the world's objects
    label = {"label": {"labeller": "mujoco"}}
    assert device_run.missing_wheels(["label+train"], label, reg, plain) == {}  # plain MuJoCo: no MJX
    assert device_run.missing_wheels(["label"], {"label": {"labeller": "mjx"}}, reg, plain) == {"label": ["mujoco-mjx"]}
    assert device_run.missing_wheels(["sim"], {}, reg, plain) == {"sim": ["mujoco-mjx"]}
    assert set(device_run.missing_wheels(["sim"], {}, reg, tmp_path / "absent")["sim"]) == set(every)
    assert device_run.main(["label", "--wheels", str(plain), "--dry-run", "--out", str(tmp_path / "out")]) == 0
    err = "".join(capsys.readouterr())  # the stage's default labeller is MJX
    assert "warning: label imports mujoco-mjx, which plain/ holds no wheel of" in err


def _numpy_attention(p, x, heads):
    """softmax(Q K^T / sqrt(hd)) V with the project's parameter layout, in float64 numpy."""
    p = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in p.items()}
    x = np.asarray(x, np.float64)
    b, g, d = x.shape
    qkv = (x @ p["qkv"]["w"] + p["qkv"]["b"]).reshape(b, g, 3, heads, d // heads)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(d // heads)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return np.einsum("bhqk,bkhd->bqhd", w, v).reshape(b, g, d) @ p["out"]["w"] + p["out"]["b"]


def test_attention_variants_compute_the_dit_attention(tmp_path):
    shapes = attention.dit_shapes("paper")
    key = jax.random.PRNGKey(1)
    from hgd_jax.nn import layers
    p = layers.attention_init(key, shapes.width)
    x = jax.random.normal(key, (3, shapes.tokens, shapes.width))
    want = _numpy_attention(p, x, shapes.heads)
    for name in ("project", "einsum", "jax_default", "jax_xla"):
        got = np.asarray(attention.make_variant(name, shapes.heads)(p, x))
        np.testing.assert_allclose(got, want, atol=1e-4, err_msg=name)
    with pytest.raises(ValueError):
        attention.make_variant("flash", shapes.heads)


def test_attention_benchmark_runs_on_cpu_and_agrees(tmp_path):
    out = tmp_path / "att.json"
    rep = attention.main(["--grasps", "1,3", "--reps", "2", "--inner", "2", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rep))
    assert rep["shapes"] == {"width": 128, "heads": 8, "tokens": 30, "head_dim": 16}
    rows = {(r["grasps"], r["variant"]): r for r in rep["rows"]}
    assert set(rows) == {(g, v) for g in (1, 3) for v in attention.VARIANTS}
    for (g, v), r in rows.items():
        if v == "jax_cudnn":
            assert r["skipped"] == "GPU only"
            continue
        assert r["max_abs_diff_vs_project"] < 1e-4 and r["max_abs_output"] > 1e-2
        assert r["median_ms"] > 0 and r["time_over_project"] > 0
    assert all(rows[(g, "project")]["time_over_project"] == 1.0 for g in (1, 3))


def test_main_runs_the_attention_stage_end_to_end(tmp_path, capsys):
    rc = device_run.main(["attention", "--budget-s", "300", "--out", str(tmp_path),
                          "--set", "attention.grasps=2", "--set", "attention.reps=2",
                          "--set", "attention.variants=project,jax_xla"])
    assert rc == 0
    summary = json.loads((tmp_path / device_run.SUMMARY).read_text())
    (rec,) = summary["stages"]
    assert rec["status"] == "ok" and "attention.json" in rec["files"] and rec["jax"] == jax.__version__
    assert summary["argv"][0] == "attention"
    assert json.loads((tmp_path / "device.json").read_text())["platform"] == "cpu"
    rep = json.loads((tmp_path / "attention.json").read_text())
    assert [(r["grasps"], r["variant"]) for r in rep["rows"]] == [(2, "project"), (2, "jax_xla")]
    with tarfile.open(tmp_path / device_run.PACK) as tar:
        assert {"attention.json", "attention.log", "device.json", device_run.SUMMARY} <= set(tar.getnames())


def test_latency_reference_ratios_only_for_the_configuration_they_were_measured_in():
    from benchmarks import latency
    args = dict(on_cpu=True, backbone="dit", n_obj=1, median_s=0.5, num_steps=190)
    full = latency.reference_ratios("paper", "paper", 1024, n_grasp=1, **args)
    assert math.isclose(full["authors_pytorch_same_cpu_over_ours"], 4.03 / 0.5)
    assert math.isclose(full["authors_pytorch_same_cpu_per_step_over_ours"], (4.03 / 240) / (0.5 / 190))
    assert math.isclose(full["paper_1_grasp_over_ours"], 0.191 / 0.5)
    assert "paper_100_grasps_over_ours" in latency.reference_ratios("paper", "paper", 1024, n_grasp=100, **args)
    for model, schedule, points in (("small", "paper", 1024), ("paper", "small", 1024), ("paper", "paper", 512)):
        assert latency.reference_ratios(model, schedule, points, n_grasp=1, **args) == {}
    assert latency.reference_ratios("paper", "paper", 1024, n_grasp=1, **{**args, "n_obj": 4}) == {}
    gpu = latency.reference_ratios("paper", "paper", 1024, n_grasp=1, **{**args, "on_cpu": False})
    assert set(gpu) == {"paper_1_grasp_over_ours"}
    assert latency.reference_ratios("paper", "paper", 1024, n_grasp=1000, **args) == {}


def test_pack_parts_split_under_the_size_limit_and_restore_the_folder(tmp_path):
    folder = tmp_path / "work" / "labels"
    (folder / "shards").mkdir(parents=True)
    rng = np.random.default_rng(0)
    blobs = {f"shards/s-{i}.npz": rng.bytes(400_000) for i in range(5)}
    blobs["manifest.json"] = b'{"shards": 5}'
    for rel, data in blobs.items():
        (folder / rel).write_bytes(data)
    out = tmp_path / "work"
    (out / "labels-07.tgz").write_bytes(b"stale")
    parts = device_run.pack_parts(folder, out, "labels", max_mb=1.0)
    assert [p.name for p in parts] == ["labels-00.tgz", "labels-01.tgz", "labels-02.tgz"]
    assert not (out / "labels-07.tgz").exists()
    with tarfile.open(parts[0]) as tar:
        assert tar.getnames()[0] == "labels/manifest.json"
    restored = tmp_path / "back"
    for p in parts:
        with tarfile.open(p) as tar:
            tar.extractall(restored, filter="data")
    assert {rel: (restored / "labels" / rel).read_bytes() for rel in blobs} == blobs
    (folder / "big.npz").write_bytes(rng.bytes(1_200_000))
    with pytest.raises(StageError, match="big.npz"):
        device_run.pack_parts(folder, out, "labels", max_mb=1.0)


def test_main_installs_the_wheel_folder_it_is_given(tmp_path, monkeypatch):
    seen = []

    def fake_setup(out_dir, wheel_dir=None):
        seen.append(wheel_dir)
        return {}, DEV, {}
    monkeypatch.setattr(device_run, "setup", fake_setup)
    monkeypatch.delenv("OUT", raising=False)
    reg = {"one": write_json("one.json", 1)}
    assert device_run.main(["one", "--out", str(tmp_path / "a"), "--wheels", "wheels_label"], registry=reg) == 0
    assert device_run.main(["one", "--out", str(tmp_path / "b")], registry=reg) == 0
    assert seen == [device_run.REPO / "wheels_label", device_run.REPO / device_run.WHEEL_DIR]


def test_deliver_splits_a_file_over_the_return_limit_and_join_restores_it(tmp_path):
    import numpy as np

    work, dst = tmp_path / "work", tmp_path / "out"
    (work / "train" / "dit").mkdir(parents=True)
    state = {"w": np.arange(40000, dtype=np.float64), "b": np.ones(7, np.float32)}
    np.savez(work / "train" / "dit" / "state.npz", **state)
    np.savez(work / "train" / "dit" / "params.npz", w=np.zeros(3))
    size = (work / "train" / "dit" / "state.npz").stat().st_size
    names = device_run.deliver(work, dst, part_bytes=100_000)
    parts = [f"train/dit/state.npz.part{k:02d}" for k in range(-(-size // 100_000))]
    assert len(parts) == 4 and names == sorted(["train/dit/params.npz", *parts])
    assert not (dst / "train" / "dit" / "state.npz").exists()
    assert max((dst / p).stat().st_size for p in parts) == 100_000
    assert device_run.main(["--join", str(dst)]) == 0
    with np.load(dst / "train" / "dit" / "state.npz") as z:
        assert np.array_equal(z["w"], state["w"]) and np.array_equal(z["b"], state["b"])
    assert (dst / "train" / "dit" / "state.npz").read_bytes() == (work / "train" / "dit" / "state.npz").read_bytes()
    # a lost part is refused, not joined into a truncated state
    (dst / "train" / "dit" / "state.npz").unlink()
    (dst / parts[-1]).unlink()
    with pytest.raises(ValueError, match="parts"):
        device_run.join_parts(dst)
    assert not (dst / "train" / "dit" / "state.npz").exists()
    # a later delivery of a smaller file removes the stale parts
    np.savez(work / "train" / "dit" / "state.npz", b=np.ones(2))
    assert device_run.deliver(work, dst, part_bytes=100_000) == ["train/dit/params.npz", "train/dit/state.npz"]
    assert not list((dst / "train" / "dit").glob("*.part*"))


def test_deliver_copies_only_the_summary_and_the_archives(tmp_path):
    work, dst = tmp_path / "work", tmp_path / "out"
    work.mkdir()
    dst.mkdir()
    for name in (device_run.SUMMARY, device_run.PACK, "labels-00.tgz", "jax_cache.tgz", "a.json", "a.log",
                 "train/dit/state.npz", "train/dit/log.csv", "labels/shards/s.npz"):
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        (work / name).write_text(name)
    (dst / "old.json").write_text("x")
    names = device_run.deliver(work, dst)
    assert names == sorted([device_run.SUMMARY, device_run.PACK, "labels-00.tgz", "jax_cache.tgz",
                            "train/dit/state.npz"])
    assert sorted(f.relative_to(dst).as_posix() for f in dst.rglob("*") if f.is_file()) == names
    assert (dst / "labels-00.tgz").read_text() == "labels-00.tgz"
    assert device_run.deliver(work, work) == [] and device_run.deliver(work, None) == []
