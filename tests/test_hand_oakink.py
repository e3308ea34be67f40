"""OakInk-Shape hand_param.pkl reader / writer and the bounding-box object frame."""
from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from hgd_jax.hand import oakink
from hgd_jax.hand.mano import ManoParams, mano_params


@pytest.mark.parametrize("as_dict", [False, True])
def test_hand_param_round_trip(tmp_path, as_dict):
    rng = np.random.default_rng(int(as_dict))
    pose, shape, tsl = rng.normal(0, 0.5, 48), rng.normal(0, 1, 10), rng.normal(0, 0.1, 3)
    src = {"pose": pose, "shape": shape, "tsl": tsl} if as_dict else mano_params(pose=pose, shape=shape, trans=tsl)
    path = oakink.save_hand_param(tmp_path / "cup" / "C1" / "g0" / "hand_param.pkl", src)
    with open(path, "rb") as fh:  # the on-disk layout OakInk uses
        raw = pickle.load(fh)
    assert sorted(raw) == ["pose", "shape", "tsl"]
    assert raw["pose"].shape == (48,) and raw["shape"].shape == (10,) and raw["tsl"].shape == (3,)
    assert raw["pose"].dtype == np.float32
    back = oakink.load_hand_param(path)
    assert isinstance(back, ManoParams)
    np.testing.assert_allclose(back.pose, pose.astype(np.float32))
    np.testing.assert_allclose(back.shape, shape.astype(np.float32))
    np.testing.assert_allclose(back.trans, tsl.astype(np.float32))


def test_hand_param_reader_accepts_leading_singletons_and_rejects_bad_files(tmp_path):
    good = {"pose": np.zeros((1, 48)), "shape": np.zeros((1, 10)), "tsl": np.ones((1, 3))}
    p = tmp_path / "a.pkl"
    p.write_bytes(pickle.dumps(good))
    np.testing.assert_allclose(oakink.load_hand_param(p).trans, [1, 1, 1])
    cases = {
        "extra": dict(good, obj_rot=np.zeros(3)),
        "missing": {"pose": np.zeros(48), "shape": np.zeros(10)},
        "short": dict(good, pose=np.zeros(45)),
        "nan": dict(good, tsl=np.array([0, np.nan, 0])),
    }
    for name, d in cases.items():
        q = tmp_path / f"{name}.pkl"
        q.write_bytes(pickle.dumps(d))
        with pytest.raises(ValueError):
            oakink.load_hand_param(q)
    q = tmp_path / "extra.pkl"
    np.testing.assert_allclose(oakink.load_hand_param(q, strict=False).trans, [1, 1, 1])
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"pose": os.getcwd}))  # a non-numpy global
    with pytest.raises(ValueError):
        oakink.load_hand_param(evil)
    with pytest.raises(FileNotFoundError, match="nothing.pkl"):
        oakink.load_hand_param(tmp_path / "nothing.pkl")


def test_object_frame_is_bounding_box_centre_not_mean(tmp_path):
    import trimesh

    rng = np.random.default_rng(0)
    lo, hi = np.array([0.1, -0.2, 0.3]), np.array([0.16, -0.1, 0.42])
    pts = np.concatenate([[lo, hi], lo + (hi - lo) * rng.random((200, 3)) ** 3])  # mean != bbox centre
    centred, off = oakink.to_object_frame(pts)
    np.testing.assert_allclose(off, (lo + hi) / 2)
    np.testing.assert_allclose(centred.min(0), -centred.max(0), atol=1e-12)
    assert np.linalg.norm(centred.mean(0)) > 0.005
    np.testing.assert_allclose(centred + off, pts)
    mesh = trimesh.creation.box(extents=[0.04, 0.06, 0.1])
    mesh.apply_translation([0.3, -0.1, 0.05])
    path = tmp_path / "obj.ply"
    mesh.export(path)
    v, f, off = oakink.load_object_mesh(path)
    np.testing.assert_allclose(off, [0.3, -0.1, 0.05], atol=1e-6)
    np.testing.assert_allclose(v.max(0), [0.02, 0.03, 0.05], atol=1e-6)
    assert f.shape[1] == 3
    for bad in (np.zeros((0, 3)), np.zeros((4, 2)), np.array([[0, 0, np.inf]])):
        with pytest.raises(ValueError):
            oakink.bbox_centre(bad)
    with pytest.raises(FileNotFoundError):
        oakink.load_object_mesh(tmp_path / "none.obj")
