"""Labelled world shards: compact round trip, resume, corrupt files, budget, merge, processes."""
import json
import os
import socket
import subprocess
import sys
import textwrap
import types

import numpy as np
import pytest

from hgd_jax import files
from hgd_jax.data import label_shards as ls
from hgd_jax.data.generate import GeometricLabeller, MujocoLabeller, SimLabeller
from hgd_jax.shapes import CompoundObject, Primitive

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# five quick-to-sample procedural objects as a tiny world: K=2 -> shards {0, 1}, {2, 3}, {4}
TINY = [("can", 0), ("pen", 0), ("phone", 0), ("apple", 0), ("hammer", 0)]
CONFIG = ls.default_config(shard_objects=2, candidates_per_object=12, seed=3, world="procedural")


def tiny_world(objects=TINY) -> ls.WorldSource:
    from hgd_jax.objects.procedural import object_name

    specs = [ls.ProceduralSpec(object_name(c, s), c, "train", s) for c, s in objects]
    proc = ls.resolve_world("procedural")
    return ls.WorldSource("procedural", "tiny-1", lambda split: specs if split == "train" else [], proc.make)


class Counting(GeometricLabeller):
    """GeometricLabeller that records the objects of every call."""

    def __init__(self):
        object.__setattr__(self, "calls", [])

    def __call__(self, objects, obj_index, poses, candidates=None):
        self.calls.append([o.name for o in objects])
        return super().__call__(objects, obj_index, poses, candidates=candidates)


@pytest.fixture(scope="module", autouse=True)
def memo_candidates():
    """The candidates of an object are a pure function of (object, id, config): drawn once per module."""
    real, memo = ls.object_candidates, {}

    def cached(obj, object_id, config):
        key = (object_id, config)
        if key not in memo:
            memo[key] = real(obj, object_id, config)
        return memo[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ls, "object_candidates", cached)
        yield real


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("labels")
    lab = Counting()
    run = ls.label_split(root, "train", lab, CONFIG, world=tiny_world(), progress=False)
    return root, lab, run


def test_pose_codec_keeps_a_quarter_millimetre_and_a_tenth_of_a_degree():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    p = np.tile(np.eye(4), (5000, 1, 1))
    p[:, :3, :3] = Rotation.random(5000, random_state=1).as_matrix()
    p[:, :3, 3] = rng.uniform(-0.3, 0.3, (5000, 3))  # gripper origins of grasps on 25 cm objects
    pos, quat = ls.encode_poses(p)
    assert pos.dtype == np.float16 and quat.dtype == np.float16 and np.all(quat[:, 0] >= 0)
    back = ls.decode_poses(pos, quat)
    assert np.abs(back[:, :3, 3] - p[:, :3, 3]).max() < 1.3e-4
    rel = np.einsum("nji,njk->nik", p[:, :3, :3], back[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 0.1
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", back[:, :3, :3], back[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (5000, 3, 3)), atol=1e-12)  # rigid
    with pytest.raises(ValueError, match="N, 4, 4"):
        ls.encode_poses(np.eye(4))


def test_shards_round_trip_the_candidates_and_codes(labelled, memo_candidates):
    root, lab, run = labelled
    assert run.labelled == [0, 1, 2] and not run.skipped and not run.remaining
    assert lab.calls == [["can_0000000", "pen_0000000"], ["phone_0000000", "apple_0000000"], ["hammer_0000000"]]
    world = tiny_world()
    for e in run.manifest["shards"]:
        sh = ls.load_label_shard(root / e["file"])
        specs = ls.shard_specs(world.object_specs("train"), sh.index, 2)
        assert sh.object_ids == tuple(s.object_id for s in specs) and sh.split == "train"
        assert sh.grasp_object.dtype == np.uint16 and sh.outcome.dtype == np.uint8
        assert sh.settings_hash == run.manifest["settings_hash"] and sh.world_version == "tiny-1"
        assert e["num_grasps"] == len(sh) and e["num_success"] == int(sh.success.sum())
        # the candidates regenerate from code alone, and the stored poses are them, rounded
        for j, s in enumerate(specs):
            obj = world.make(s)
            c = memo_candidates(obj, s.object_id, CONFIG)
            mine = sh.grasp_object == j
            assert mine.sum() == len(c) == CONFIG.candidates_per_object
            got = sh.poses()[mine]
            assert np.abs(got[:, :3, 3] - c.poses[:, :3, 3]).max() < 1.3e-4
            assert np.abs(got[:, :3, :3] - c.poses[:, :3, :3]).max() < 2e-3
            # codes exact: the labeller's outcome of those candidates
            np.testing.assert_array_equal(sh.outcome[mine], GeometricLabeller()([obj], None, got, candidates=[c]))


def test_shard_bytes_per_grasp_is_compact(labelled):
    root, _, run = labelled
    sh = ls.load_label_shard(root / run.manifest["shards"][0]["file"])
    arrays = ls.shard_arrays(sh)
    per = sum(arrays[k].nbytes for k in ("grasp_object", "position", "quat", "outcome")) / len(sh)
    assert per == ls.BYTES_PER_GRASP == 17
    assert ls.BYTES_PER_GRASP * 1_000_000 < 64 * 2 ** 20 / 3


def test_resume_skips_finished_shards_and_redoes_corrupt_or_missing_ones(labelled, tmp_path):
    root, _, first = labelled
    work = tmp_path / "work"
    import shutil

    shutil.copytree(root, work)
    lab = Counting()
    again = ls.label_split(work, "train", lab, CONFIG, world=tiny_world(), progress=False)
    assert lab.calls == [] and again.skipped == [0, 1, 2] and again.labelled == []
    entries = {e["index"]: e for e in first.manifest["shards"]}
    (work / entries[1]["file"]).write_bytes(b"not a zip file")  # corrupt
    os.remove(work / entries[2]["file"])  # lost
    redo = ls.label_split(work, "train", lab, CONFIG, world=tiny_world(), progress=False)
    assert redo.labelled == [1, 2] and redo.skipped == [0] and len(lab.calls) == 2
    new = {e["index"]: e for e in redo.manifest["shards"]}
    for i in (1, 2):  # deterministic: the same arrays again
        assert new[i]["content_sha256"] == entries[i]["content_sha256"]
    with pytest.raises(ValueError, match="other settings"):
        ls.label_split(work, "train", lab, ls.default_config(shard_objects=2, candidates_per_object=13, seed=3),
                       world=tiny_world(), progress=False)
    with pytest.raises(files.FileFormatError, match="bad.npz: not a readable hgd-jax label shard"):
        (work / "bad.npz").write_bytes(b"xx")
        ls.load_label_shard(work / "bad.npz")


class PerObject(Counting):
    """A labeller of one object at a time (as the plain-MuJoCo one) that can be cut after N calls."""

    per_object = True

    def __init__(self, fail_at=None):
        super().__init__()
        object.__setattr__(self, "fail_at", fail_at)

    def __call__(self, objects, obj_index, poses, candidates=None):
        if self.fail_at is not None and len(self.calls) == self.fail_at:
            raise KeyboardInterrupt("cut")
        return super().__call__(objects, obj_index, poses, candidates=candidates)


def _cut_run(folder):
    """Label until the labeller is cut at its 4th object: shard 0 written, shard 1's first object kept."""
    cut = PerObject(fail_at=3)
    with pytest.raises(KeyboardInterrupt):
        ls.label_split(folder, "train", cut, CONFIG, world=tiny_world(), progress=False)
    return cut


def test_a_run_cut_inside_a_shard_resumes_from_the_objects_it_finished(labelled, tmp_path):
    """Each object's outcomes are kept under partial/ as it finishes: a run cut in the middle of
    a shard labels only the rest on its rerun, with the same shards as an uninterrupted run, and
    a written shard's objects leave partial/."""
    _, _, first = labelled
    want = {e["index"]: e["content_sha256"] for e in first.manifest["shards"]}
    work = tmp_path / "work"
    cut = _cut_run(work)
    assert [len(c) for c in cut.calls] == [1, 1, 1]  # one object per labeller call
    third = tiny_world().object_specs("train")[2].object_id
    partial = os.listdir(work / ls.PARTIAL_DIR)
    assert len(partial) == 1 and partial[0].startswith(third + "-")  # shard 0's objects are gone from it
    again = PerObject()
    run = ls.label_split(work, "train", again, CONFIG, world=tiny_world(), progress=False)
    assert run.labelled == [1, 2] and [len(c) for c in again.calls] == [1, 1]  # objects 3 and 4 only
    assert {e["index"]: e["content_sha256"] for e in run.manifest["shards"]} == want
    assert os.listdir(work / ls.PARTIAL_DIR) == []
    # a damaged partial file is labelled again, not trusted
    other = tmp_path / "other"
    _cut_run(other)
    (name,) = os.listdir(other / ls.PARTIAL_DIR)
    (other / ls.PARTIAL_DIR / name).write_bytes(b"junk")
    again = PerObject()
    run = ls.label_split(other, "train", again, CONFIG, world=tiny_world(), progress=False)
    assert len(again.calls) == 3 and {e["index"]: e["content_sha256"] for e in run.manifest["shards"]} == want


def test_merge_carries_the_partial_files_of_a_source(tmp_path):
    src, dest = tmp_path / "returned", tmp_path / "merged"
    _cut_run(src)
    (name,) = os.listdir(src / ls.PARTIAL_DIR)
    m = ls.merge(dest, [src])
    assert m["num_shards"] == 1 and os.listdir(dest / ls.PARTIAL_DIR) == [name]
    again = PerObject()
    run = ls.label_split(dest, "train", again, CONFIG, world=tiny_world(), progress=False)
    assert run.skipped == [0] and run.labelled == [1, 2] and len(again.calls) == 2  # the carried object is reused


def test_budget_stops_before_a_shard_that_would_not_fit_and_a_rerun_finishes(tmp_path):
    t = [0.0]

    class Slow(Counting):
        def __call__(self, *a, **k):
            t[0] += 10.0  # each labeller call takes 10 s of the fake clock
            return super().__call__(*a, **k)

    lab = Slow()
    r = ls.label_split(tmp_path, "train", lab, CONFIG, world=tiny_world(), budget_s=25.0, progress=False,
                       clock=lambda: t[0])
    assert r.labelled == [0, 1] and r.remaining == [2] and r.stopped_by_budget
    assert r.label_seconds == 20.0 and r.grasps == 4 * CONFIG.candidates_per_object
    r2 = ls.label_split(tmp_path, "train", lab, CONFIG, world=tiny_world(), budget_s=25.0, progress=False,
                        clock=lambda: t[0])
    assert r2.labelled == [2] and r2.skipped == [0, 1] and not r2.stopped_by_budget
    r3 = ls.label_split(tmp_path / "capped", "train", lab, CONFIG, world=tiny_world(), max_shards=1, progress=False)
    assert r3.labelled == [0] and r3.remaining == [1, 2]


def test_spread_order_visits_every_shard_once_with_prefixes_that_span_the_split():
    n, procs = 640, 17
    for p in range(procs):
        ours = [i for i in range(n) if ls.owner(i, procs) == p]
        order = ls.visit_order(ours, p, "spread")
        assert sorted(order) == ours and len(set(order)) == len(ours)
        frac = np.sort([ours.index(i) / len(ours) for i in order[:10]])
        gaps = np.diff(np.concatenate([frac, [frac[0] + 1.0]]))  # circular gaps between the first 10 visits
        assert gaps.max() < 0.25  # increasing order leaves 73 % of the list unvisited after 10
        assert ls.visit_order(ours, p) == ours
    firsts = [ls.visit_order([i for i in range(n) if ls.owner(i, procs) == p], p, "spread")[0] for p in range(16)]
    assert len({i * 8 // n for i in firsts}) == 8  # the first shards of 16 processes fill all eighths
    assert ls.visit_order([], 3, "spread") == [] and ls.visit_order([7], 3, "spread") == [7]  # a process with 0 or 1 shard
    with pytest.raises(ValueError, match="order"):
        ls.visit_order(ours, 0, "random")


def test_a_spread_run_labels_its_shards_in_visit_order_as_the_same_files(labelled, tmp_path):
    one = ls.default_config(shard_objects=1, candidates_per_object=12, seed=3, world="procedural")
    lab = Counting()
    r = ls.label_split(tmp_path / "s", "train", lab, one, world=tiny_world(), max_shards=2, order="spread",
                       progress=False)
    assert r.labelled == ls.visit_order(range(5), 0, "spread")[:2] == [0, 3]
    assert lab.calls == [["can_0000000"], ["apple_0000000"]]  # TINY[0], TINY[3]
    plain = ls.label_split(tmp_path / "i", "train", Counting(), one, world=tiny_world(), progress=False)
    ids = {e["index"]: e["content_sha256"] for e in plain.manifest["shards"]}
    assert {e["index"]: e["content_sha256"] for e in r.manifest["shards"]} == {0: ids[0], 3: ids[3]}
    assert r.manifest["settings_hash"] == plain.manifest["settings_hash"]  # the order is not a setting


def test_processes_take_disjoint_shards_and_merge_unions_them(labelled, tmp_path):
    _, _, whole = labelled
    a, b = tmp_path / "a", tmp_path / "b"
    ra = ls.label_split(a, "train", Counting(), CONFIG, world=tiny_world(), process_index=0, process_count=2,
                        progress=False)
    rb = ls.label_split(b, "train", Counting(), CONFIG, world=tiny_world(), process_index=1, process_count=2,
                        progress=False)
    assert ra.labelled == [0, 2] and rb.labelled == [1]
    assert (a / "manifest-p0.json").is_file() and (b / "manifest-p1.json").is_file()
    m = ls.merge(a, [b])
    assert [e["index"] for e in m["shards"]] == [0, 1, 2] and (a / ls.shard_file("train", 1)).is_file()
    assert {e["index"]: e["content_sha256"] for e in m["shards"]} == {
        e["index"]: e["content_sha256"] for e in whole.manifest["shards"]}  # same data as one process
    assert [s.index for s in ls.iter_label_shards(a, "train", verify=True)] == [0, 1, 2]
    # a carried manifest (shards elsewhere) is skipped without its files
    lab = Counting()
    r = ls.label_split(tmp_path / "c", "train", lab, CONFIG, world=tiny_world(), skip=[a / ls.MANIFEST],
                       progress=False)
    assert lab.calls == [] and r.skipped == [0, 1, 2]
    # a source shard that does not match its entry is not merged
    c = tmp_path / "d"
    ls.label_split(c, "train", Counting(), CONFIG, world=tiny_world(), process_index=1, process_count=2,
                   progress=False)
    (c / ls.shard_file("train", 1)).write_bytes(b"stale")
    os.remove(a / ls.shard_file("train", 1))
    m2 = ls.merge(a, [c])
    assert [e["index"] for e in m2["shards"]] == [0, 2] and [e["index"] for e in m2["rejected"]] == [1]
    with pytest.raises(ValueError, match="process_index"):
        ls.label_split(a, "train", Counting(), CONFIG, world=tiny_world(), process_index=2, process_count=2)


def test_plain_mujoco_labels_a_tiny_shard_as_reference_check_does(tmp_path):
    import hgd_jax.sim as sim

    cfg = ls.default_config(shard_objects=1, candidates_per_object=6, seed=1, world="procedural")
    world = tiny_world([("can", 0)])
    lab = MujocoLabeller(sim.default_config())
    r = ls.label_split(tmp_path, "train", lab, cfg, world=world, progress=False)
    sh = ls.load_label_shard(tmp_path / r.manifest["shards"][0]["file"])
    ref = sim.reference_check(world.make(world.object_specs("train")[0]), sh.poses(), sim.default_config())
    np.testing.assert_array_equal(sh.outcome, np.asarray(ref.outcome))
    assert sh.outcome_names == sim.OUTCOME_NAMES and r.manifest["settings"]["labeller"] == "mujoco"
    assert "chunk_size" not in r.manifest["settings"]["sim"]


def test_padding_objects_fix_the_layout_and_differ_everywhere():
    import hgd_jax.sim as sim

    a, b = ls.padding_objects((2, 1, 3, 4), hull_vertices=20)
    assert sim.Layout.of(a) == sim.Layout.of(b) == sim.Layout((2, 1, 3, 4))
    assert a.density != b.density and a.friction != b.friction
    assert all(pa.pos != pb.pos for pa, pb in zip(a.primitives, b.primitives))
    lab = ls.PaddedSimLabeller(sim.default_config(chunk_size=8), objects_per_call=4, layouts=(2, 1, 3, 4))
    objs = lab.checker_objects([tiny_world().make(s) for s in tiny_world().object_specs("train")[:1]])
    assert len(objs) == 6 and sim.Layout.union(objs) == sim.Layout((2, 1, 3, 4))
    with pytest.raises(ValueError, match="layout"):
        ls.padding_objects((1, 2, 3))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_jax_distributed_processes_label_disjoint_shards_whose_union_is_all(tmp_path):
    script = textwrap.dedent("""
        import sys
        sys.path.insert(0, %r)
        import jax
        jax.distributed.initialize(coordinator_address="localhost:%d", num_processes=2, process_id=int(sys.argv[1]))
        from tests.test_label_shards import CONFIG, Counting, tiny_world
        from hgd_jax.data import label_shards as ls
        r = ls.label_split(%r, "train", Counting(), CONFIG, world=tiny_world(), process_index=jax.process_index(),
                           process_count=jax.process_count(), progress=False)
        print("LABELLED", jax.process_index(), jax.process_count(), r.labelled)
    """) % (ROOT, _free_port(), str(tmp_path))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env, cwd=ROOT) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, o + e
    lines = sorted(line for o, _ in outs for line in o.splitlines() if line.startswith("LABELLED"))
    assert lines == ["LABELLED 0 2 [0, 2]", "LABELLED 1 2 [1]"]
    m = ls.merge(tmp_path)
    assert [e["index"] for e in m["shards"]] == [0, 1, 2]
    assert sorted(e["process_index"] for e in m["shards"]) == [0, 0, 1]


def test_make_dataset_world_mode_writes_shards_stats_and_documents_its_flags(tmp_path, capsys):
    from experiments import make_dataset

    out, stats = tmp_path / "labels", tmp_path / "stats.json"
    argv = ["--world", "--world-source", "procedural", "--split", "val", "--shard-objects", "2",
            "--candidates-per-object", "8", "--labeller", "geometric", "--max-shards", "1", "--out", str(out),
            "--stats-out", str(stats)]
    assert make_dataset.main(argv) == 0
    s = json.loads(stats.read_text())
    assert s["shards_labelled"] == [0] and s["grasps"] == 16 and s["shards_remaining"] == 511
    assert s["world"] == "procedural" and s["trials_per_s"] > 0
    m = ls.read_label_manifest(out / ls.MANIFEST)
    assert m["num_shards"] == 1 and m["shards"][0]["first_object"] == "apple_1000000"
    assert make_dataset.main(argv) == 0
    assert json.loads(stats.read_text())["shards_labelled"] == [1]  # resumed
    with pytest.raises(SystemExit):
        make_dataset.parse_args(["--help"])
    text = capsys.readouterr().out
    for words in ("--world", "--shard-objects", "--budget-s", "objects [i*K, (i+1)*K)", "hgd_jax.objects.world",
                  "--distributed", "--merge"):
        assert words in text, words
    with pytest.raises(SystemExit):
        make_dataset.parse_args(["--split", "val_families"])  # a world split needs --world


def test_device_label_stage_runs_make_dataset_and_records_the_rate(tmp_path):
    from benchmarks import device_run

    carried = tmp_path / "carried"
    ls.label_split(carried, "val", GeometricLabeller(), ls.default_config(shard_objects=2, candidates_per_object=8,
                                                                          world="procedural"),
                   max_shards=1, progress=False)
    ls.merge(carried)
    opts = {**device_run.STAGES["label"].options, "split": "val", "shard_objects": "2", "candidates": "8",
            "labeller": "geometric", "world_source": "procedural", "max_shards": "2", "workers": "1",
            "skip": str(carried / ls.MANIFEST), "timeout": "150"}
    env = dict(os.environ, PYTHONPATH=ROOT)
    summary = device_run.run_stages(["label"], {"label": device_run.STAGES["label"]}, 200.0, tmp_path / "out",
                                    device_run.DeviceInfo("cpu", "-", [], "cpu", None), env, {"label": opts})
    (rec,) = summary["stages"]
    assert rec["status"] == "ok", rec
    s = json.loads((tmp_path / "out" / "label.json").read_text())
    n = ls.num_shards(len(ls.resolve_world("procedural").object_specs("val")), 2)
    spread = [i for i in ls.visit_order(range(n), 0, "spread") if i != 0][:2]  # the stage's default order
    assert s["shards_labelled"] == spread and s["shards_skipped"] == 1 and s["trials_per_s"] > 0
    assert ls.read_label_manifest(tmp_path / "out" / "labels" / ls.MANIFEST)["num_shards"] == 2


def test_ladder_layout_picks_the_first_layout_that_holds_the_object():
    ladder = ((0, 0, 0, 2), (1, 1, 2, 4), (2, 1, 4, 8))
    assert ls.ladder_layout((0, 0, 0, 1), ladder) == (0, 0, 0, 2)
    assert ls.ladder_layout((1, 0, 0, 0), ladder) == (1, 1, 2, 4)  # one box: not in the hull-only layout
    assert ls.ladder_layout((0, 0, 3, 1), ladder) == (2, 1, 4, 8)
    assert ls.ladder_layout((0, 3, 0, 9), ladder) == (2, 3, 4, 9)  # beyond the last: grown kind by kind
    assert ls.parse_ladder("0,0,0,2/1,1,2,4") == ladder[:2]
    for bad in ("1,2,3", "a,b,c,d", "", "0,0,0,0"):
        with pytest.raises(ValueError, match="layout"):
            ls.parse_ladder(bad)


class _FakeChecker:
    """Stands in for the MJX checker: a grasp's outcome is its object's position in the stack
    (so a wrong object index shows) plus 10 x the x-position's sign of the pose."""

    def __init__(self, objs, calls):
        self.objs = objs
        calls.append(objs)

    def check(self, idx, poses, prescreen=True):
        assert not prescreen and len(idx) % 8 == 0  # padded to the chunk
        names = np.array([hash(self.objs[i].name) % 97 for i in idx])
        return types.SimpleNamespace(outcome=names + 10 * (poses[:, 0, 3] > 0))


def test_the_ladder_labeller_checks_each_object_in_its_layout_and_returns_outcomes_in_order(monkeypatch):
    import hgd_jax.sim as sim

    objs = [tiny_world().make(s) for s in tiny_world().object_specs("train")]
    lay = [sim.Layout.of(o).counts for o in objs]
    small = tuple(int(c) for c in np.max(lay, axis=0))
    ladder = (small, tuple(c + 1 for c in small))
    big = CompoundObject("big", "x", tuple(Primitive("sphere", (0.01,), (0.01 * k, 0, 0)) for k in range(small[1] + 1)))
    objs = objs + [big]
    lab = ls.PaddedSimLabeller(sim.default_config(chunk_size=8), objects_per_call=2, layouts=ladder)
    calls = []
    monkeypatch.setattr(lab.sim, "make_checker", lambda o, cfg: _FakeChecker(o, calls))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(objs), 41)
    poses = np.tile(np.eye(4), (41, 1, 1))
    poses[:, 0, 3] = rng.normal(size=41)
    out = lab(objs, idx, poses)
    want = np.array([hash(objs[i].name) % 97 for i in idx]) + 10 * (poses[:, 0, 3] > 0)
    np.testing.assert_array_equal(out, want)
    # every checker: at most objects_per_call real objects, then its layout's padding; one layout each
    for stack in calls:
        real = [o for o in stack if o.category != "padding"]
        assert 1 <= len(real) <= 2 and len(stack) == 2 + 2
        layout = sim.Layout.union(stack).counts
        assert all(lab.layout_of(o) == layout for o in real)
    assert {c[0] for c in lab.calls} == {ladder[1]} | {lab.layout_of(o) for o in objs[:-1]}
    assert lab.layout_of(big) == ladder[1] and lab.layout_of(objs[0]) == small


def test_shards_labelled_in_rounds_equal_shards_labelled_one_by_one(labelled, tmp_path):
    root, _, run = labelled  # 5 objects in shards of 2: 3 shards
    lab = Counting()
    r = ls.label_split(tmp_path, "train", lab, CONFIG, world=tiny_world(), progress=False, round_shards=2)
    assert r.labelled == run.labelled == [0, 1, 2]
    ids = [s.object_id for s in tiny_world().object_specs("train")]
    assert lab.calls == [ids[:4], ids[4:]]  # two rounds: 4 objects, then 1
    for a, b in zip(run.manifest["shards"], r.manifest["shards"]):
        assert a["content_sha256"] == b["content_sha256"] and a["num_grasps"] == b["num_grasps"]
    with pytest.raises(ValueError, match="round_shards"):
        ls.label_split(tmp_path / "x", "train", lab, CONFIG, world=tiny_world(), progress=False, round_shards=0)


def test_the_contact_budget_enters_the_settings_only_when_it_is_set():
    # label shards and results recorded before the budget fields existed keep their hashes
    import hgd_jax.sim as sim
    from hgd_jax.data.dataset import config_hash

    world = tiny_world()
    plain = ls.label_settings(CONFIG, SimLabeller(sim.default_config()), world)
    capped = ls.label_settings(CONFIG, SimLabeller(sim.default_config(max_contact_points=48)), world)
    assert "max_contact_points" not in plain["sim"] and "max_geom_pairs" not in plain["sim"]
    assert capped["sim"]["max_contact_points"] == 48 and "max_geom_pairs" not in capped["sim"]
    assert config_hash(plain) != config_hash(capped)


def test_compact_keeps_only_successes_at_most_n_an_object_and_the_trainer_reads_it(labelled, tmp_path, monkeypatch):
    from hgd_jax.data import label_records
    from hgd_jax.data.dataset import file_sha256

    import shutil

    root = tmp_path / "src"
    shutil.copytree(labelled[0], root)
    src_manifest = ls.merge(root)  # the folder's manifest.json, what compact reads
    m = ls.compact(root, tmp_path / "a", max_successes=3)
    assert m["settings_hash"] != src_manifest["settings_hash"]
    assert m["settings"]["compact"] == {"max_successes": 3, "seed": 0,
                                        "source_settings_hash": src_manifest["settings_hash"]}
    assert m["compacted_from"]["manifest_sha256"] == file_sha256(root / ls.MANIFEST)
    assert m["num_shards"] == src_manifest["num_shards"]
    capped = 0
    for e_src, e in zip(src_manifest["shards"], m["shards"]):
        big, small = ls.load_label_shard(root / e_src["file"]), ls.load_label_shard(tmp_path / "a" / e["file"])
        assert small.settings_hash == m["settings_hash"] and small.object_ids == big.object_ids
        assert small.success.all() and e["num_grasps"] == e["num_success"] == len(small)
        for i in range(len(big.object_ids)):
            src = {(tuple(p), tuple(q)) for p, q, g, ok in zip(big.position.tolist(), big.quat.tolist(),
                                                               big.grasp_object, big.success) if g == i and ok}
            kept = [(tuple(p), tuple(q)) for p, q, g in zip(small.position.tolist(), small.quat.tolist(),
                                                            small.grasp_object) if g == i]
            assert len(kept) == min(3, len(src)) and set(kept) <= src  # the object's own successes, up to 3
            capped += len(src) > 3
    assert capped > 0  # some object had more successes than the cap
    again = ls.compact(root, tmp_path / "b", max_successes=3)
    assert [e["content_sha256"] for e in again["shards"]] == [e["content_sha256"] for e in m["shards"]]
    tiny = tiny_world()
    monkeypatch.setattr(ls, "resolve_world", lambda kind="auto": tiny)  # the tiny world's version
    data = label_records.read_label_split(tmp_path / "a", "train")  # the trainer's reader: hashes and settings agree
    assert len(data.poses) == m["num_grasps"] and (data.outcome == data.success_code).all()
    with pytest.raises(ValueError, match="source folder"):
        ls.compact(root, root)
    with pytest.raises(ValueError, match="max_successes"):
        ls.compact(root, tmp_path / "c", max_successes=0)
