"""Dataset shards, manifest, resumable writer, batch loader and make_dataset."""
import json
import os

import numpy as np
import pytest

from experiments import make_dataset
from hgd_jax.data import generate
from hgd_jax.data.dataset import (DatasetWriter, GraspDataset, ObjectRecord, iterate_batches, load_dataset,
                                  load_shard, read_manifest, save_shard, shard_sha256)
from hgd_jax.data.generate import GeometricLabeller, label_objects
from hgd_jax.objects import make_object


def fake_record(name="obj_a", k=10, n_success=4, m=300, seed=0):
    rng = np.random.default_rng(seed)
    grasps = np.tile(np.eye(4, dtype=np.float32), (k, 1, 1))
    grasps[:, :3, 3] = rng.normal(size=(k, 3))
    success = np.zeros(k, bool)
    success[rng.permutation(k)[:n_success]] = True
    return ObjectRecord(name=name, category="mug", cloud=rng.normal(size=(m, 3)).astype(np.float32), grasps=grasps,
                        success=success, cloud_normals=rng.normal(size=(m, 3)).astype(np.float32),
                        cloud_parts=rng.integers(0, 2, m).astype(np.int16), part_names=("body", "handle"),
                        outcome=np.where(success, 0, 3).astype(np.int8),
                        outcome_names=("success", "collision", "no_contact", "slipped", "unstable"),
                        widths=rng.random(k).astype(np.float32), contacts=rng.normal(size=(k, 2, 3)).astype(np.float32),
                        contact_parts=rng.integers(0, 2, (k, 2)).astype(np.int16), seed=7, split="val", scale=0.5)


def test_shard_round_trip(tmp_path):
    rec = fake_record()
    sha = save_shard(tmp_path / "a.npz", rec)
    back = load_shard(tmp_path / "a.npz")
    assert sha == shard_sha256(tmp_path / "a.npz")
    for f in ("name", "category", "part_names", "outcome_names", "source", "split", "seed", "scale", "density",
              "friction"):
        assert getattr(back, f) == getattr(rec, f), f
    for f in ("cloud", "grasps", "success", "cloud_normals", "cloud_parts", "outcome", "widths", "contacts",
              "contact_parts"):
        np.testing.assert_array_equal(getattr(back, f), getattr(rec, f), err_msg=f)
    assert back.grasps.dtype == np.float32 and back.success.dtype == bool
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]  # atomic write left no temp file


def test_bad_shards(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_shard(tmp_path / "nope.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a"):
        load_shard(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="cloud"):
        ObjectRecord("x", "mug", np.zeros((0, 3)), np.zeros((0, 4, 4)), np.zeros(0, bool))


def test_writer_manifest_resume_and_config_guard(tmp_path):
    cfg = {"grasps_per_object": 10}
    w = DatasetWriter(tmp_path, cfg)
    w.add(fake_record("a", seed=1))
    w.add(fake_record("b", n_success=0, seed=2))
    m = read_manifest(tmp_path)
    assert m["num_objects"] == 2 and m["num_grasps"] == 20 and m["num_success"] == 4
    assert [e["name"] for e in m["objects"]] == ["a", "b"]
    w2 = DatasetWriter(tmp_path, cfg, verify=True)
    assert w2.done("a") and w2.done("b") and not w2.done("c")
    assert w2.manifest["content_hash"] == m["content_hash"]
    save_shard(tmp_path / "shards" / "a.npz", fake_record("a", seed=99))  # tamper
    assert not DatasetWriter(tmp_path, cfg, verify=True).done("a")
    with pytest.raises(ValueError, match="manifest hash"):
        load_dataset(tmp_path, verify=True)
    os.remove(tmp_path / "shards" / "b.npz")
    assert not DatasetWriter(tmp_path, cfg).done("b")
    with pytest.raises(ValueError, match="another config"):
        DatasetWriter(tmp_path, {"grasps_per_object": 11})
    assert DatasetWriter(tmp_path, {"grasps_per_object": 11}, overwrite=True).entries == {}
    with pytest.raises(FileNotFoundError):
        read_manifest(tmp_path / "missing")


def test_content_hash_identifies_content(tmp_path):
    hashes = []
    for d, seed in (("x", 1), ("y", 1), ("z", 2)):
        w = DatasetWriter(tmp_path / d, {"c": 1})
        w.add(fake_record("a", seed=seed))
        hashes.append(w.manifest["content_hash"])
    assert hashes[0] == hashes[1] != hashes[2]


def test_iterate_batches_shapes_and_successes_only():
    recs = [fake_record(f"o{i}", k=12, n_success=s, m=200, seed=i) for i, s in enumerate([5, 0, 12, 3, 9])]
    batches = list(iterate_batches(GraspDataset(recs), batch_objects=2, grasps_per_object=6, points=128, seed=0,
                                   epochs=2))
    assert len(batches) == 4  # 4 objects with successes, 2 per batch, 2 epochs; "o1" is skipped
    for b in batches:
        assert set(b) == {"cloud", "grasps", "mask"}
        assert b["cloud"].shape == (2, 128, 3) and b["cloud"].dtype == np.float32
        assert b["grasps"].shape == (2, 6, 4, 4) and b["grasps"].dtype == np.float32
        assert b["mask"].shape == (2, 6) and b["mask"].dtype == bool
        for o in range(2):
            # identify the record by its cloud; points are distinct rows of its stored cloud
            rec = next(r for r in recs if np.isin(b["cloud"][o, :, 0], r.cloud[:, 0]).all())
            assert len(np.unique(b["cloud"][o], axis=0)) == 128
            good = rec.grasps[rec.success]
            for g in b["grasps"][o]:
                assert np.any(np.all(np.isclose(good, g), axis=(1, 2)))  # successful grasps only
            assert b["mask"][o].sum() == min(6, rec.num_success)
            real = b["grasps"][o][b["mask"][o]]
            assert len(np.unique(real.reshape(len(real), -1), axis=0)) == len(real)  # masked-in ones are distinct
    a = list(iterate_batches(recs, 2, 6, 128, seed=3))
    b = list(iterate_batches(recs, 2, 6, 128, seed=3))
    c = list(iterate_batches(recs, 2, 6, 128, seed=4))
    assert all(np.array_equal(x["grasps"], y["grasps"]) for x, y in zip(a, b))
    assert not all(np.array_equal(x["cloud"], y["cloud"]) for x, y in zip(a, c))


def test_iterate_batches_accepts_jax_keys_and_paths(tmp_path):
    import jax

    w = DatasetWriter(tmp_path, {})
    for i in range(3):
        w.add(fake_record(f"o{i}", seed=i))
    k1 = list(iterate_batches(tmp_path, 3, 4, 64, seed=jax.random.key(0)))
    k2 = list(iterate_batches(str(tmp_path), 3, 4, 64, seed=jax.random.PRNGKey(0)))
    assert len(k1) == len(k2) == 1 and k1[0]["cloud"].shape == (3, 64, 3)
    inf = iterate_batches(tmp_path, 2, 4, 64, epochs=None, drop_last=False)
    assert len([next(inf) for _ in range(7)]) == 7
    with pytest.raises(ValueError, match="no object"):
        next(iterate_batches([fake_record(n_success=0)], 1, 4, 64))
    with pytest.raises(ValueError, match="batch_objects"):
        next(iterate_batches(tmp_path, 4, 4, 64))


def test_geometric_labels_on_real_objects():
    recs = label_objects([make_object("mug", 0), make_object("knife", 1)], GeometricLabeller(), 24, 256, seed=0)
    for r in recs:
        assert len(r.grasps) == 24 and r.cloud.shape == (256, 3)
        assert 0 < r.num_success <= 24
        assert np.all(r.widths <= 0.08)
        assert set(np.unique(r.contact_parts)) <= set(range(len(r.part_names)))


def _args(out, *extra):
    return make_dataset.parse_args(["--out", str(out), "--labeller", "geometric", "--categories", "mug,hammer",
                                    "--grasps-per-object", "8", "--cloud-points", "128", *extra])


def test_make_dataset_resumes_and_grows(tmp_path, monkeypatch):
    calls = []
    real = make_dataset.label_procedural
    monkeypatch.setattr(make_dataset, "label_procedural", lambda inst, *a, **k: calls.append(list(inst)) or
                        real(inst, *a, **k))
    m1 = make_dataset.run(_args(tmp_path))
    assert m1["num_objects"] == 2 and sum(map(len, calls)) == 2
    shards = {f: os.path.getmtime(tmp_path / "shards" / f) for f in os.listdir(tmp_path / "shards")}
    calls.clear()
    m2 = make_dataset.run(_args(tmp_path))
    assert calls == [] and m2["content_hash"] == m1["content_hash"]  # nothing redone
    assert shards == {f: os.path.getmtime(tmp_path / "shards" / f) for f in os.listdir(tmp_path / "shards")}
    m3 = make_dataset.run(_args(tmp_path, "--objects-per-category", "2"))
    assert sorted(sum(calls, [])) == [("hammer", 1), ("mug", 1)]  # only the new instances
    assert m3["num_objects"] == 4
    # interrupted run: a shard lost before the manifest was updated is regenerated identically
    os.remove(tmp_path / "shards" / "mug_0000001.npz")
    calls.clear()
    m4 = make_dataset.run(_args(tmp_path, "--objects-per-category", "2"))
    assert sum(calls, []) == [("mug", 1)] and m4["content_hash"] == m3["content_hash"]
    with pytest.raises(ValueError, match="another config"):
        make_dataset.run(_args(tmp_path, "--grasps-per-object", "9"))
    ds = load_dataset(tmp_path, split="train")
    assert len(ds) == 4 and {r.split for r in ds} == {"train"}
    b = next(iterate_batches(ds, 2, 4, 64))
    assert b["grasps"].shape == (2, 4, 4, 4)


def test_make_dataset_splits_are_disjoint(tmp_path):
    m = make_dataset.run(_args(tmp_path, "--split", "all", "--categories", "mug"))
    by_split = {e["split"]: e["seed"] for e in m["objects"]}
    assert set(by_split) == {"train", "val", "test"} and len(set(by_split.values())) == 3
    with open(tmp_path / "manifest.json") as f:
        assert json.load(f)["content_hash"] == m["content_hash"]


def test_sim_labeller_plugs_in(tmp_path, monkeypatch):
    """The MJX labeller's interface, with the simulator's checker replaced by a stub."""
    from hgd_jax import sim
    seen = {}

    class Stub:
        def check(self, idx, poses):
            seen["n"] = len(poses)
            return sim.GraspResult(**{f: np.zeros(len(poses)) for f in sim.GraspResult._fields}) \
                ._replace(outcome=np.where(np.arange(len(poses)) % 2 == 0, sim.SUCCESS, sim.SLIPPED))

    monkeypatch.setattr(sim, "make_checker", lambda objs, cfg=None: Stub())
    lab = generate.SimLabeller()
    recs = label_objects([make_object("can", 0)], lab, 6, 64)
    assert seen["n"] == 6 and recs[0].num_success == 3
    assert recs[0].outcome_names == tuple(sim.OUTCOME_NAMES)


def test_mujoco_labeller_routes_each_object(monkeypatch):
    """The plain-MuJoCo labeller checks each object's own grasps (reference_check stubbed)."""
    from hgd_jax import sim
    seen = []

    def fake_check(obj, poses, config=None):
        seen.append((obj.name, len(poses)))
        code = sim.SUCCESS if obj.category == "can" else sim.NO_CONTACT
        return sim.GraspResult(**{f: np.zeros(len(poses)) for f in sim.GraspResult._fields})._replace(
            outcome=np.full(len(poses), code))

    monkeypatch.setattr(sim, "reference_check", fake_check)
    recs = label_objects([make_object("can", 0), make_object("pen", 0)], generate.MujocoLabeller(), 5, 64)
    assert sorted(seen) == [("can_0000000", 5), ("pen_0000000", 5)]
    assert recs[0].num_success == 5 and recs[1].num_success == 0


def test_plain_mujoco_labels_real_candidates():
    """End to end with the real plain-MuJoCo protocol (no compilation): valid codes per grasp."""
    from hgd_jax import sim
    recs = label_objects([make_object("can", 1)], generate.MujocoLabeller(), 3, 64, seed=0)
    r = recs[0]
    assert len(r.grasps) == 3 and r.outcome.shape == (3,)
    assert set(r.outcome.tolist()) <= set(range(len(sim.OUTCOME_NAMES)))
    np.testing.assert_array_equal(r.success, r.outcome == sim.SUCCESS)
