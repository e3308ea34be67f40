"""Training the score network on labelled world shards (``experiments.train --labels``): the
records and clouds of a tiny geometric-labelled world, skipped-object counting, the cloud cache,
the clear errors, exact resume, the validation columns, processes sharing the shards, and the
``train`` stage of ``benchmarks.device_run``.  A two-process run on labels against the
one-process reference takes about a minute on 2 cores and is not here: training over several
processes is tested on the dataset path (``tests/test_train_multiprocess.py``), and the label
path's per-process shares below.

The training runs go through the command line in one subprocess at XLA's lowest optimisation
level (the tiny model's step compiles in half the time); the tests read what it wrote."""
import csv
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from hgd_jax import files
from hgd_jax.data import label_records as lr
from hgd_jax.data import label_shards as ls
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, JAX_PLATFORMS="cpu",
           XLA_FLAGS="--xla_force_host_platform_device_count=1 --xla_backend_optimization_level=0")
# A tiny world: procedural apples, 24 geometric-labelled candidates each; train: 2 shards of 2
# objects, val: 1 shard of 2 objects
WORLD = ["--world", "--world-source", "procedural", "--labeller", "geometric", "--shard-objects", "2",
         "--candidates-per-object", "24"]


def _label(out, split, shards, *extra):
    from experiments import make_dataset

    assert make_dataset.main([*WORLD, "--split", split, "--max-shards", str(shards), "--out", str(out), *extra]) == 0


@pytest.fixture(scope="module")
def labels(tmp_path_factory):
    root = tmp_path_factory.mktemp("labels") / "labels"
    _label(root, "train", 2)
    _label(root, "val", 1)
    return root


def _counts(root, split):
    """{object id: successful grasps} read straight from the shards."""
    out = {}
    for sh in ls.iter_label_shards(root, split):
        for i, oid in enumerate(sh.object_ids):
            out[oid] = int(np.sum(sh.success & (sh.grasp_object == i)))
    return out


# --------------------------------------------------------------------------- data


def test_records_hold_each_objects_successes_and_skips_are_counted(labels, tmp_path):
    data = lr.read_label_split(labels, "train")
    assert [s.object_id for s in data.specs] == [f"apple_{i:07d}" for i in range(4)]
    assert data.world == "procedural" and len(data.outcome) == 4 * 24
    counts = _counts(labels, "train")
    clouds = [np.zeros((8, 3), np.float32)] * 4
    for n in sorted(set(counts.values()) | {1}):
        if n < 1:
            continue
        recs, skipped = lr.success_records(data, clouds, min_successes=n)
        assert skipped == [o for o, c in counts.items() if c < n]
        assert [r.name for r in recs] == [o for o, c in counts.items() if c >= n]
    recs, _ = lr.success_records(data, clouds)
    shards = list(ls.iter_label_shards(labels, "train"))
    for r in recs:  # a record's grasps are exactly its object's successful poses, in shard order
        sh = next(s for s in shards if r.name in s.object_ids)
        sel = sh.success & (sh.grasp_object == sh.object_ids.index(r.name))
        np.testing.assert_array_equal(r.grasps, sh.poses()[sel].astype(np.float32))
    assert min(counts.values()) < max(counts.values())  # the world has objects a threshold splits


def test_clouds_are_the_world_objects_surface_and_the_cache_returns_them_bitwise(labels, tmp_path):
    from hgd_jax.objects.geometry import ObjectSDF

    cache = str(tmp_path / "clouds.npz")
    first = lr.load_success_records(labels, "train", num_points=64, cache_path=cache, progress=False)
    assert first.clouds_built == 4 and os.path.isfile(cache)
    again = lr.load_success_records(labels, "train", num_points=64, cache_path=cache, progress=False)
    assert again.clouds_built == 0  # a second (resumed) run rebuilds nothing
    for a, b in zip(first.records, again.records):
        np.testing.assert_array_equal(a.cloud, b.cloud)
        np.testing.assert_array_equal(a.cloud, a.cloud.astype(np.float16).astype(np.float32))
    obj = ls.resolve_world("procedural").make(first.records[0].spec)
    d = np.asarray(ObjectSDF(obj)(first.records[0].cloud.astype(np.float64)))
    assert np.abs(d).max() < 2e-4  # on the surface, to float16's rounding
    assert first.capacity == 24 and first.grasps == 96
    (tmp_path / "damaged.npz").write_bytes(b"not a zip")  # a damaged cache is rebuilt, not fatal
    got = lr.load_success_records(labels, "train", num_points=64, cache_path=str(tmp_path / "damaged.npz"),
                                  progress=False)
    assert got.clouds_built == 4


def test_processes_share_the_objects_by_shard(labels):
    kw = dict(num_points=64, cache_path=None, progress=False, process_count=2)
    shares = [trainer.load_process_label_records(labels, "train", process_index=p, **kw) for p in (0, 1)]
    assert [[r.name for r in s.records] for s in shares] == \
        [[o for o in ("apple_0000000", "apple_0000001") if _counts(labels, "train")[o]],
         [o for o in ("apple_0000002", "apple_0000003") if _counts(labels, "train")[o]]]
    with pytest.raises(ValueError, match="2 shards for 3 processes"):
        trainer.load_process_label_records(labels, "train", process_index=2, **{**kw, "process_count": 3})


def test_clear_errors_for_a_folder_without_manifest_an_empty_split_and_mixed_settings(labels, tmp_path):
    from experiments import train

    empty = tmp_path / "empty"
    empty.mkdir()
    base = ["--config", "tiny", "--cloud-cache", str(tmp_path / "clouds.npz"), "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit, match="no manifest.json, not a label folder"):
        train.main(base + ["--labels", str(empty)])
    parts = tmp_path / "parts"  # the process parts of a run that was not merged
    shutil.copytree(labels, parts)
    os.remove(parts / "manifest.json")
    with pytest.raises(SystemExit, match="--merge"):
        train.main(base + ["--labels", str(parts)])
    with pytest.raises(SystemExit, match=r"no shards of split 'test'.*train \(2 shards\), val \(1 shards\)"):
        train.main(base + ["--labels", str(labels), "--split", "test"])
    with pytest.raises(SystemExit, match="--val-labels: .*no shards of split 'val_families'"):
        train.main(base + ["--labels", str(labels), "--val-labels", str(labels), "--val-split", "val_families"])
    # a shard of other settings (another candidate seed) copied in, its manifest entry patched to match
    other = tmp_path / "other"
    _label(other, "train", 1, "--seed", "9")
    mixed = tmp_path / "mixed"
    shutil.copytree(labels, mixed)
    shutil.copyfile(other / "shards" / "train-00000.npz", mixed / "shards" / "train-00000.npz")
    m = json.loads((mixed / "manifest.json").read_text())
    for e in m["shards"]:
        if (e["split"], e["index"]) == ("train", 0):
            e["sha256"] = ls.file_sha256(mixed / "shards" / "train-00000.npz")
    (mixed / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SystemExit, match="made with other settings"):
        train.main(base + ["--labels", str(mixed)])
    with pytest.raises(SystemExit, match="has 1000 successful grasps"):
        train.main(base + ["--labels", str(labels), "--min-successes", "1000"])
    with pytest.raises(files.FileFormatError, match="file hash differs"):  # a damaged shard
        (mixed / "shards" / "train-00001.npz").write_bytes(b"junk")
        lr.read_label_split(mixed, "train", lr.label_entries(mixed, "train")[1:])


def test_clouds_only_builds_the_cache_of_the_picked_shards_and_lists_their_files(labels, tmp_path, capsys):
    from experiments import train

    entries = lr.label_entries(labels, "train")
    assert lr.spread_entries(entries, 1) == entries[:1] and lr.spread_entries(entries, 5) == entries
    cache = tmp_path / "clouds.npz"
    assert train.main(["--config", "tiny", "--labels", str(labels), "--max-shards", "1", "--val-labels", str(labels),
                       "--clouds-only", "--cloud-cache", str(cache), "--out", str(tmp_path / "run")]) == 0
    assert capsys.readouterr().out.split() == [str(labels / "shards" / "train-00000.npz"),
                                              str(labels / "shards" / "val-00000.npz")]
    assert sorted(files.read_npz(cache)) == sorted(lr.cloud_key("procedural", o) for o in
                                                   ("apple_0000000", "apple_0000001", "apple_1000000", "apple_1000001"))
    assert not (tmp_path / "run" / "state.npz").exists()


# --------------------------------------------------------------------------- the command line


def _train_argv(labels, out, cache, *extra):
    return ["--config", "tiny", "--backbone", "mlp", "--labels", str(labels), "--val-labels", str(labels),
            "--cloud-cache", str(cache), "--steps-per-call", "2", "--val-every", "4", "--no-plot", "--out", str(out),
            *extra]


def scenario(labels: str, tmp: str) -> None:
    """Run A: 4 steps in one go (2 calls of 2) with a simulated-success estimate at step 4; run B:
    2 steps, then --resume to 4; then the validation loss of B's step-2 EMA parameters, recomputed
    from the library."""
    from experiments import train

    cache = os.path.join(tmp, "clouds.npz")
    sim = ["--val-sim-every", "4", "--val-sim-grasps", "2", "--val-sim-objects", "1", "--val-sim-sampler", "tiny"]
    assert train.main(_train_argv(labels, os.path.join(tmp, "A"), cache, "--steps", "4", *sim)) == 0
    assert train.main(_train_argv(labels, os.path.join(tmp, "B"), cache, "--steps", "2")) == 0
    shutil.copyfile(os.path.join(tmp, "B", "state.npz"), os.path.join(tmp, "B-step2.npz"))
    assert train.main(_train_argv(labels, os.path.join(tmp, "B"), cache, "--steps", "4", "--resume")) == 0
    # the val_loss of B's step-2 parameters, from the library: the batch and key the run used
    sz = train.SIZES["tiny"]
    val = lr.load_success_records(labels, "val", num_points=sz["cloud_points"], cache_path=cache, progress=False)
    batch = trainer.fixed_val_batch(val.records, 64, 32, sz["points"], sz["batch_objects"], seed=0)
    opt = training.make_optimizer(training.TrainConfig())
    state, _, cfg, _, _ = trainer.load_train_state(os.path.join(tmp, "B-step2.npz"), opt)
    loss = trainer.make_val_loss(cfg)(trainer.host_values(state.ema_params), batch, trainer.val_key(0))
    with open(os.path.join(tmp, "val-B-step2.json"), "w") as f:
        json.dump({"val_loss": float(loss)}, f)


@pytest.fixture(scope="module")
def runs(labels, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    code = f"import sys; sys.path.insert(0, {ROOT!r}); from tests.test_train_labels import scenario; " \
           f"scenario({str(labels)!r}, {str(tmp)!r})"
    r = subprocess.run([sys.executable, "-c", code], env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    return tmp, r.stderr


def _log(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _state(path):
    return files.read_npz(path)


def test_training_on_labels_runs_with_finite_loss_and_records_its_data(runs, labels):
    tmp, _ = runs
    rows = _log(tmp / "A" / "log.csv")
    assert [int(r["step"]) for r in rows] == [2, 4]
    assert all(np.isfinite(float(r["loss"])) and float(r["loss"]) > 0 for r in rows)
    opt = training.make_optimizer(training.TrainConfig())
    state, _, _, _, record = trainer.load_train_state(str(tmp / "A" / "state.npz"), opt)
    counts = _counts(labels, "train")
    got = record["extra"]["labels"]
    assert got["objects"] == 4 and got["skipped_objects"] == sum(c < 1 for c in counts.values())
    assert got["trained_objects"] == sum(c >= 1 for c in counts.values()) and got["successes"] == sum(counts.values())
    import hashlib

    from hgd_jax.train import checkpoint
    _, _, meta = checkpoint.load_params(str(tmp / "A" / "params.npz"))
    assert meta["world_version"] == ls.PROCEDURAL_VERSION
    assert meta["data_manifest_sha256"] == hashlib.sha256((labels / "manifest.json").read_bytes()).hexdigest()
    assert meta["validation"]["split"] == "val" and meta["validation"]["objects"] >= 1


def test_resume_on_labels_equals_the_uninterrupted_run(runs):
    tmp, err = runs
    a, b = _state(tmp / "A" / "state.npz"), _state(tmp / "B" / "state.npz")
    assert sorted(a) == sorted(b)
    for k in a:
        if a[k].dtype.kind not in "US":  # the JSON record holds the run's settings
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    pa, pb = files.read_npz(tmp / "A" / "params.npz"), files.read_npz(tmp / "B" / "params.npz")
    for k in pa:
        if pa[k].dtype.kind not in "US":
            np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)
    assert "0 clouds built" in err  # the resumed runs read the cloud cache


def test_val_loss_at_the_validation_steps_and_identical_for_the_same_params(runs):
    tmp, _ = runs
    a, b = _log(tmp / "A" / "log.csv"), _log(tmp / "B" / "log.csv")
    assert list(a[0]) == ["step", "loss", "grad_norm", "wall_s", "val_loss", "val_success"]
    assert list(b[0]) == ["step", "loss", "grad_norm", "wall_s", "val_loss"]
    # every --val-every 4 steps and at the last step (B's first run ended at step 2), empty elsewhere
    assert [int(r["step"]) for r in b] == [2, 4]
    assert [r["val_loss"] != "" for r in a] == [False, True]
    assert [r["val_loss"] != "" for r in b] == [True, True]
    assert [r["val_success"] != "" for r in a] == [False, True]
    assert 0.0 <= float(a[1]["val_success"]) <= 100.0
    # the same parameters (step 4 of A and of the resumed B): the same number, to the last bit
    assert a[1]["val_loss"] == b[1]["val_loss"]
    assert np.isfinite(float(b[0]["val_loss"])) and b[0]["val_loss"] != b[1]["val_loss"]  # the parameters moved
    recomputed = json.loads((tmp / "val-B-step2.json").read_text())["val_loss"]
    assert float(b[0]["val_loss"]) == recomputed


def test_calls_end_at_the_validation_steps():
    from experiments.train import call_length

    steps, step = [], 0
    while step < 10:
        step += call_length(step, 10, 4, (3, 0))
        steps.append(step)
    assert steps == [3, 6, 9, 10]
    steps, step = [], 0
    while step < 9:
        step += call_length(step, 9, 2, (4, 6))
        steps.append(step)
    assert steps == [2, 4, 6, 8, 9]


# --------------------------------------------------------------------------- the GPU stage


def test_device_run_train_stage_trains_on_a_carried_label_folder(labels, tmp_path):
    from benchmarks import device_run
    from benchmarks.device_run import StageError

    opts = {**device_run.STAGES["train"].options, "backbones": "dit", "labels": str(labels),
            "val_labels": str(labels), "val_every": "500", "val_sim_every": "2000", "args": "--min-successes 4"}
    ((argv, log),) = device_run.train_jobs(device_run.StageContext("train", tmp_path, 0.0, opts, {}), 100)
    got = " ".join(argv)
    assert f"--labels {labels}" in got and "--data" not in argv and f"--val-labels {labels}" in got
    assert "--val-every 500" in got and "--val-sim-every 2000" in got and "--min-successes 4" in got
    assert "--val-split" not in argv  # empty options leave the command's defaults
    for key in ("labels", "val_labels"):
        with pytest.raises(StageError, match=f"train.{key}: no .*manifest.json"):
            device_run.train_jobs(device_run.StageContext("train", tmp_path, 0.0, {**opts, key: str(tmp_path)}, {}),
                                  100)
