"""ACRONYM reader on a small file written here in the ACRONYM layout."""
import os

import numpy as np
import pytest
import trimesh

import h5py  # a dev dependency: a missing one is a broken install, not a skip

from experiments import make_dataset  # noqa: E402
from hgd_jax.data.acronym import load_acronym, load_acronym_record, parse_acronym_name, read_acronym  # noqa: E402
from hgd_jax.data.dataset import iterate_batches, load_dataset  # noqa: E402

SCALE = 0.01  # the mesh file is in centimetres-like units, ACRONYM scales it to metres
OFFSET = np.array([3.0, -2.0, 5.0])  # box centre in file units, off the origin
EXT = np.array([4.0, 6.0, 10.0])  # file units -> 0.04 x 0.06 x 0.10 m


def write_acronym(tmp_path, name="Box_abc123_0.01", n=20, with_success=True):
    mesh_dir = tmp_path / "meshes" / "meshes" / "Box"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=EXT)
    box.apply_translation(OFFSET)
    box.export(mesh_dir / "abc123.obj")
    rng = np.random.default_rng(0)
    tf = np.tile(np.eye(4), (n, 1, 1))
    tf[:, :3, 3] = OFFSET * SCALE + rng.normal(scale=0.01, size=(n, 3))  # scaled-mesh frame, metres
    tf[0, :3, 3] = OFFSET * SCALE  # a grasp at the box centre
    ok = (np.arange(n) % 3 == 0).astype(np.int64)
    h5 = tmp_path / "grasps" / f"{name}.h5"
    h5.parent.mkdir(exist_ok=True)
    with h5py.File(h5, "w") as f:
        f["grasps/transforms"] = tf
        if with_success:
            f["grasps/qualities/flex/object_in_gripper"] = ok
        f["grasps/qualities/flex/object_motion_during_shaking_linear"] = rng.random(n)
        f["object/file"] = "meshes/Box/abc123.obj"
        f["object/scale"] = SCALE
        f["object/mass"] = 0.036
        f["object/com"] = OFFSET * SCALE
        f["object/density"] = 150.0
        f["object/friction"] = 1.0
        f["gripper/type"] = "panda"
        f["gripper/configuration"] = np.array([0.04])
    return h5, tf, ok


def test_read_acronym_file(tmp_path):
    h5, tf, ok = write_acronym(tmp_path)
    a = read_acronym(h5)
    np.testing.assert_array_equal(a.transforms, tf)
    np.testing.assert_array_equal(a.success, ok > 0)
    assert (a.category, a.object_id, a.scale) == ("Box", "abc123", SCALE)
    assert a.mesh_file == "meshes/Box/abc123.obj" and a.gripper_type == "panda"
    assert a.density == 150.0 and a.friction == 1.0 and a.mass == pytest.approx(0.036)
    assert "object_motion_during_shaking_linear" in a.qualities
    assert parse_acronym_name("x/Mug_10f6e09036350e92b3f21f1137c3c347_0.0109.h5") == (
        "Mug", "10f6e09036350e92b3f21f1137c3c347", 0.0109)


def test_record_is_in_the_bounding_box_centred_frame(tmp_path):
    h5, tf, ok = write_acronym(tmp_path)
    rec, mesh = load_acronym_record(h5, tmp_path / "meshes", cloud_points=500)
    np.testing.assert_allclose(mesh.bounds, [-EXT * SCALE / 2, EXT * SCALE / 2], atol=1e-12)
    np.testing.assert_allclose(rec.grasps[0, :3, 3], 0.0, atol=1e-7)  # the centre grasp moved with the mesh
    np.testing.assert_allclose(rec.grasps[:, :3, 3], tf[:, :3, 3] - OFFSET * SCALE, atol=1e-7)
    np.testing.assert_allclose(rec.grasps[:, :3, :3], tf[:, :3, :3], atol=1e-7)
    on_face = np.isclose(np.abs(rec.cloud), EXT * SCALE / 2, atol=1e-6).any(-1)
    assert rec.cloud.shape == (500, 3) and on_face.all()
    assert rec.source == "acronym" and rec.scale == SCALE and rec.num_success == ok.sum()


def test_acronym_feeds_the_loader_and_converts_to_shards(tmp_path):
    write_acronym(tmp_path, "Box_abc123_0.01")
    write_acronym(tmp_path, "Box_abc123_0.02")
    ds = load_acronym(tmp_path / "grasps", tmp_path / "meshes", cloud_points=256)
    assert len(ds) == 2
    b = next(iterate_batches(ds, 2, 8, 128, seed=0))
    assert b["cloud"].shape == (2, 128, 3) and b["grasps"].shape == (2, 8, 4, 4)
    assert b["mask"].sum(1).tolist() == [7, 7]  # 7 of 20 successes each
    out = tmp_path / "converted"
    args = make_dataset.parse_args(["--out", str(out), "--acronym", str(tmp_path / "grasps"), "--mesh-root",
                                    str(tmp_path / "meshes"), "--cloud-points", "256"])
    m = make_dataset.run(args)
    assert m["num_objects"] == 2 and m["num_success"] == 14
    assert make_dataset.run(args)["content_hash"] == m["content_hash"]
    conv = load_dataset(out, verify=True)
    np.testing.assert_array_equal(conv[0].grasps, ds[0].grasps)


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        read_acronym(tmp_path / "missing.h5")
    h5, _, _ = write_acronym(tmp_path, with_success=False)
    with pytest.raises(ValueError, match="object_in_gripper"):
        read_acronym(h5)
    h5, _, _ = write_acronym(tmp_path, "Box_abc123_0.03")
    with pytest.raises(FileNotFoundError, match="abc123.obj"):
        load_acronym_record(h5, tmp_path / "nowhere")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(ValueError, match="HDF5"):
        read_acronym(tmp_path / "junk.h5")
    assert os.path.exists(h5)
