"""Kill tests: a run killed (SIGKILL) at a seeded random point never leaves a file that a later
run accepts but cannot read, and the resumed run ends with the files of an uninterrupted one.

The commands run in a subprocess under a small wrapper (:data:`KILLER`) that counts the write
events of every atomic write (``hgd_jax.atomic``: the temp file is being written, the temp
file is complete and not yet moved, it was just moved into place) and kills its own process
with SIGKILL at event number ``$HGD_KILL_AT``; at a "being written" event it first writes half
of the file's bytes to the temp file, so the kill leaves a half-written temp file behind.  An
uninterrupted run under the wrapper counts the events; the kill point is drawn from them with
a seeded generator.  The subprocesses share a persistent JAX compilation cache, so only the
first one compiles.
"""
import csv
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from hgd_jax.data import label_shards

REPO = pathlib.Path(__file__).resolve().parents[1]

KILLER = r'''
import atexit, io, os, runpy, signal, sys
target = int(os.environ.get("HGD_KILL_AT", "0"))  # 0: never kill, only count the events
events = 0


def tick(before_kill=None):
    global events
    events += 1
    if events == target:
        if before_kill is not None:
            before_kill()
        os.kill(os.getpid(), signal.SIGKILL)


import hgd_jax.atomic as atomic
_atomic_write, _replace = atomic.atomic_write, os.replace


def atomic_write(path, write):
    buf = io.BytesIO()
    write(buf)
    data = buf.getvalue()

    def write_temp(f):
        tick(lambda: (f.write(data[:len(data) // 2]), f.flush()))  # killed while the temp file is written
        f.write(data)

    _atomic_write(path, write_temp)
    tick()  # killed just after the file was moved into place
    return path


def replace(src, dst):
    tick()  # killed with the temp file complete, not yet moved
    return _replace(src, dst)


atomic.atomic_write, os.replace = atomic_write, replace
if os.environ.get("HGD_KILL_COUNT"):
    atexit.register(lambda: open(os.environ["HGD_KILL_COUNT"], "w").write(str(events)))
module, sys.argv = sys.argv[1], sys.argv[1:]
runpy.run_module(module, run_name="__main__", alter_sys=True)
'''


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax_cache")
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
                JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", TQDM_DISABLE="1")


def run(env, module, args, cwd, kill_at=0, count_file=None):
    e = dict(env, HGD_KILL_AT=str(kill_at))
    if count_file is not None:
        e["HGD_KILL_COUNT"] = str(count_file)
    return subprocess.run([sys.executable, "-c", KILLER, module, *args], cwd=cwd, env=e, capture_output=True,
                          text=True, timeout=600)


def uninterrupted(env, module, args, cwd):
    """Run to the end under the wrapper; -> the number of write events it made."""
    count = pathlib.Path(cwd) / "events.txt"
    r = run(env, module, args, cwd, count_file=count)
    assert r.returncode == 0, r.stderr[-3000:]
    return int(count.read_text())


def killed(env, module, args, cwd, events: int, seed: int) -> int:
    """Run, killed at a write event drawn from [1, events] by ``seed``; -> that event."""
    at = int(np.random.default_rng(seed).integers(1, events + 1))
    r = run(env, module, args, cwd, kill_at=at)
    assert r.returncode == -9, (at, r.returncode, r.stderr[-3000:])
    return at


# --- make_dataset --world ------------------------------------------------------------------------------

# 3 shards of 1 procedural object, 8 candidates each, geometric labels: shards 0, 3414 and 6828 of
# the train split belong to process 0 of 3414
WORLD = ["--world", "--world-source", "procedural", "--labeller", "geometric", "--shard-objects", "1",
         "--candidates-per-object", "8", "--num-processes", "3414", "--process-id", "0", "--out", "labels"]


def _shards(folder):
    """(split, index, content sha256) of the shards of process 0's manifest, each loaded."""
    m = label_shards.read_label_manifest(folder / "labels" / "manifest-p0.json")
    for e in m["shards"]:
        assert label_shards.shard_ok(folder / "labels", e), e  # what a later run accepts...
        label_shards.load_label_shard(folder / "labels" / e["file"])  # ...it can read
    return sorted((e["split"], e["index"], e["content_sha256"]) for e in m["shards"])


@pytest.mark.parametrize("seed", [0, 1])
def test_make_dataset_world_killed_and_resumed(env, tmp_path, seed):
    base, work = tmp_path / "base", tmp_path / "work"
    base.mkdir(), work.mkdir()
    events = uninterrupted(env, "experiments.make_dataset", WORLD, base)
    want = _shards(base)
    assert [i for _, i, _ in want] == [0, 3414, 6828]
    at = killed(env, "experiments.make_dataset", WORLD, work, events, seed)
    if (work / "labels" / "manifest-p0.json").exists():
        got = _shards(work)  # every listed shard reads, and is one of the uninterrupted run's
        assert set(got) <= set(want), at
    r = run(env, "experiments.make_dataset", WORLD, work)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _shards(work) == want, at


# --- experiments.train -----------------------------------------------------------------------------------

TRAIN = ["--data", "data", "--steps", "3", "--steps-per-call", "1", "--batch-objects", "2", "--grasps-per-object",
         "4", "--points", "32", "--out", "run"]


def _toy_dataset(folder):
    from hgd_jax.data.dataset import DatasetWriter, ObjectRecord
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(0)
    w = DatasetWriter(folder / "data", {"source": "kill-test"})
    for i in range(3):
        g = np.tile(np.eye(4, dtype=np.float32), (8, 1, 1))
        g[:, :3, :3] = Rotation.random(8, random_state=i).as_matrix()
        g[:, :3, 3] = rng.normal(size=(8, 3)) * 0.05
        w.add(ObjectRecord(f"toy_{i}", "toy", (rng.exponential(size=(48, 3)) * 0.03).astype(np.float32), g,
                           np.arange(8) % 3 != 0))


def _train_files(folder):
    """What a later run reads of a run folder, each read: the state, the parameters, the log rows."""
    from hgd_jax.train import checkpoint
    from hgd_jax.files import read_npz
    run_dir = folder / "run"
    out = {}
    if (run_dir / "state.npz").exists():
        out["state"] = read_npz(run_dir / "state.npz")
    if (run_dir / "params.npz").exists():
        checkpoint.load_params(str(run_dir / "params.npz"))
        out["params"] = read_npz(run_dir / "params.npz")
    if (run_dir / "log.csv").exists():
        with open(run_dir / "log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert all(len(r) == 4 and None not in r.values() for r in rows), rows  # whole rows only
        out["log"] = [(int(r["step"]), r["loss"], r["grad_norm"]) for r in rows]
    return out


def test_train_killed_and_resumed(env, tmp_path):
    base, work = tmp_path / "base", tmp_path / "work"
    for d in (base, work):
        d.mkdir()
        _toy_dataset(d)
    events = uninterrupted(env, "experiments.train", TRAIN + ["--no-plot"], base)
    want = _train_files(base)
    assert [s for s, _, _ in want["log"]] == [1, 2, 3]
    # 24 events: per step the log (3) then the state (3), then the last state and params.npz; seed 5
    # kills at 17, the third step's state complete and not yet moved: the log is a step ahead of it
    assert events == 24
    at = killed(env, "experiments.train", TRAIN + ["--no-plot"], work, events, seed=5)
    half = _train_files(work)  # whatever the kill left reads
    assert [s for s, _, _ in half.get("log", [])] == [1, 2, 3][:len(half.get("log", []))], at
    r = run(env, "experiments.train", TRAIN + ["--no-plot", "--resume"], work)
    assert r.returncode == 0, r.stderr[-3000:]
    got = _train_files(work)
    assert got["log"] == want["log"], at
    for name in ("state", "params"):
        assert sorted(got[name]) == sorted(want[name])
        for k in want[name]:
            if k == "meta" or want[name][k].dtype.kind in "US":  # JSON records: timestamps may differ
                continue
            np.testing.assert_array_equal(got[name][k], want[name][k], err_msg=f"{name}/{k} (killed at {at})")


# --- result writers (hgd_jax.atomic) -----------------------------------------------------------------


def test_result_writer_killed_leaves_a_complete_file(env, tmp_path):
    # a results file rewritten after each of 20 cases, as the benchmarks write theirs: a kill at any
    # write event leaves the file of a finished case (or none), never a half-written one
    script = tmp_path / "writer.py"
    script.write_text(
        "import json, sys\n"
        "from hgd_jax.atomic import atomic_write_text\n"
        "rows = []\n"
        "for i in range(20):\n"
        "    rows.append({'case': i, 'value': [i] * 2000})\n"
        "    atomic_write_text('result.json', json.dumps({'rows': rows}))\n")
    e = dict(env, PYTHONPATH=os.pathsep.join([str(tmp_path), env["PYTHONPATH"]]))
    events = uninterrupted(e, "writer", [], tmp_path)
    assert events == 60
    rng = np.random.default_rng(0)
    for at in sorted(rng.choice(np.arange(1, events + 1), 3, replace=False)):
        (tmp_path / "result.json").unlink(missing_ok=True)
        r = run(e, "writer", [], tmp_path, kill_at=int(at))
        assert r.returncode == -9
        if (tmp_path / "result.json").exists():
            rows = json.loads((tmp_path / "result.json").read_text())["rows"]
            assert [row["case"] for row in rows] == list(range(len(rows))) and rows[-1]["value"] == [len(rows) - 1] * 2000
        else:
            assert at <= 3  # before the first file was moved into place
