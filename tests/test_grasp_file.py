"""Grasp files (JSON, npz): round trips in every frame, the documented fields, validation."""
import json

import jax
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.files import FileFormatError
from hgd_jax.perception import frames, grasp_file as gf


@pytest.fixture(scope="module")
def poses():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    return np.asarray(se3.make_pose(se3.random_rotation(k1, (6,)), 0.1 * jax.random.normal(k2, (6, 3))), np.float64)


@pytest.fixture(scope="module")
def scene():
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    return frames.scene_frames(frames.look_at([0.5, 0.1, 0.4], [0.0, 0.0, 0.0]),
                               base_from_object=se3.make_pose(se3.random_rotation(k1), 0.05 * jax.random.normal(k2, (3,))))


def _set(poses, frame="object", **kw):
    args = dict(opening_width=np.linspace(0.02, 0.08, len(poses)), pregrasp_offset=0.12,
                score=np.arange(len(poses)) * 0.5, outcome=np.array([0, 1, 2, 3, 4, 0]), object_name="mug_2000000")
    args.update(kw)
    return gf.grasp_set(poses, frame, **args)


@pytest.mark.parametrize("suffix", ["json", "npz"])
@pytest.mark.parametrize("frame", frames.FRAMES)
def test_round_trip(tmp_path, poses, scene, suffix, frame):
    in_frame = np.asarray(frames.grasps_to_frame(poses, scene, frame), np.float64)
    gs = _set(in_frame, frame, frame_from_object=frames.frame_from_object(scene, frame))
    path = gf.write_grasps(tmp_path / f"g.{suffix}", gs)
    back = gf.read_grasps(path)
    assert back.frame == frame and back.object == "mug_2000000"
    np.testing.assert_allclose(back.poses, in_frame, atol=1e-6)  # float32 input, made orthonormal
    np.testing.assert_allclose(back.opening_width, gs.opening_width)
    np.testing.assert_allclose(back.score, gs.score)
    assert back.outcome.tolist() == ["success", "collision", "no_contact", "slipped", "unstable", "success"]
    # mapped back into the object frame with the stored transform: the grasps we started from
    obj = np.linalg.inv(back.frame_from_object) @ back.poses
    np.testing.assert_allclose(obj, poses, atol=1e-5)


def test_json_fields_are_the_documented_ones(tmp_path, poses):
    gs = _set(poses, score=None, outcome=None, object_name=None)
    doc = json.loads(open(gf.write_grasps(tmp_path / "g.json", gs)).read())
    assert doc["format"] == "hgd_jax.grasps" and doc["quaternion"] == "wxyz" and doc["units"] == "m"
    g = doc["grasps"][2]
    assert set(g) == set(gf.FIELDS)
    rot, pos = poses[2, :3, :3], poses[2, :3, 3]
    w, x, y, z = g["quaternion_wxyz"]
    assert w >= 0
    # the quaternion rotates gripper vectors into the frame: its z column is the approach axis
    approach = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(approach, g["approach_axis"], atol=1e-12)
    np.testing.assert_allclose(g["approach_axis"], rot[:, 2], atol=1e-6)
    np.testing.assert_allclose(g["closing_axis"], rot[:, 0], atol=1e-6)
    np.testing.assert_allclose(g["grasp_center"], pos + 0.1034 * np.array(g["approach_axis"]), atol=1e-12)
    np.testing.assert_allclose(g["pregrasp_position"], pos - 0.12 * np.array(g["approach_axis"]), atol=1e-12)
    assert g["score"] is None and g["outcome"] == "unchecked"
    back = gf.read_grasps(tmp_path / "g.json")
    np.testing.assert_allclose(back.pregrasp_poses[:, :3, 3], poses[:, :3, 3] - 0.12 * poses[:, :3, 2], atol=1e-6)
    assert np.all(np.isnan(back.score))


def test_empty_set_round_trips(tmp_path):
    for suffix in ("json", "npz"):
        back = gf.read_grasps(gf.write_grasps(tmp_path / f"e.{suffix}", gf.grasp_set(np.zeros((0, 4, 4)), "base")))
        assert back.poses.shape == (0, 4, 4) and back.frame == "base"


def _rewrite(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("edit, problem", [
    (lambda d: d.update(format="other"), "format"),
    (lambda d: d.update(version=7), "version"),
    (lambda d: d.update(frame="world"), "frame"),
    (lambda d: d.update(num_grasps=99), "num_grasps"),
    (lambda d: d["grasps"][0].pop("score"), "no field 'score'"),
    (lambda d: d["grasps"][1].update(quaternion_wxyz=[1.0, 1.0, 0.0, 0.0]), "unit quaternion"),
    (lambda d: d["grasps"][1].update(approach_axis=[1.0, 0.0, 0.0]), "approach_axis"),
    (lambda d: d["grasps"][1].update(position=[0.0, "a", 0.0]), "not numeric"),
    (lambda d: d["grasps"][1].update(grasp_center=[9.0, 9.0, 9.0]), "grasp_center"),
    (lambda d: d["grasps"][1].update(opening_width=0.5), "opening_width"),
    (lambda d: d["grasps"][1].update(outcome="great"), "outcome"),
    (lambda d: d.update(grasps={}), "grasps"),
])
def test_reader_names_the_file_and_the_problem(tmp_path, poses, edit, problem):
    path = tmp_path / "bad.json"
    gf.write_grasps(path, _set(poses))
    _rewrite(path, edit)
    with pytest.raises(FileFormatError, match=problem) as e:
        gf.read_grasps(path)
    assert str(e.value).startswith(str(path))


def test_damaged_npz_and_missing_files(tmp_path, poses):
    path = tmp_path / "g.npz"
    gf.write_grasps(path, _set(poses))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match=str(path)):
        gf.read_grasps(path)
    arrays = {"position": np.zeros((2, 3))}
    np.savez(tmp_path / "other.npz", **arrays)
    with pytest.raises(FileFormatError, match="header"):
        gf.read_grasps(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError):
        gf.read_grasps(tmp_path / "none.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(FileFormatError, match="junk.json"):
        gf.read_grasps(tmp_path / "junk.json")


def test_writer_rejects_bad_input(poses):
    with pytest.raises(ValueError, match="frame"):
        gf.grasp_set(poses, "world")
    with pytest.raises(ValueError, match="rigid"):
        gf.grasp_set(poses * 2, "object")
    with pytest.raises(ValueError, match="opening_width"):
        gf.grasp_set(poses, "object", opening_width=0.2)
    with pytest.raises(ValueError, match="outcome"):
        gf.grasp_set(poses, "object", outcome=["fine"] * len(poses))
    with pytest.raises(ValueError, match=".json or .npz"):
        gf.write_grasps("grasps.txt", gf.grasp_set(poses, "object"))
