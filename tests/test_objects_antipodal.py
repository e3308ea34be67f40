"""Antipodal grasp candidates: geometry of the sampled Franka grasps."""
import numpy as np
import pytest

from hgd_jax import gripper
from hgd_jax.objects import ObjectSDF, categories, make_object
from hgd_jax.objects.antipodal import (CLOUD_CONFIG, GRIPPER_BOXES, default_config, grasp_poses, hand_contains,
                                       sample_antipodal, sample_antipodal_cloud)
from hgd_jax.objects.pointcloud import random_camera, sample_partial, sample_surface

FAST = default_config(batch=256, max_rounds=12)


@pytest.mark.parametrize("cat", ["mug", "hammer", "bowl", "knife", "bottle", "scissors", "teapot"])
def test_candidates_are_antipodal_franka_grasps(cat):
    obj = make_object(cat, 2)
    cfg = FAST
    g = sample_antipodal(obj, 150, seed=0, config=cfg)
    assert 0 < len(g) <= 150
    R, t = g.poses[:, :3, :3], g.poses[:, :3, 3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(g.poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(g), 4)))
    p, q = g.contacts[:, 0], g.contacts[:, 1]
    sdf = ObjectSDF(obj)
    np.testing.assert_allclose(sdf(p), 0, atol=1e-6)
    np.testing.assert_allclose(sdf(q), 0, atol=1e-6)  # the exit point is on the surface too
    w = np.linalg.norm(q - p, axis=-1)
    np.testing.assert_allclose(w, g.widths, atol=1e-9)
    assert np.all(w <= gripper.MAX_OPENING) and np.all(w >= cfg.min_width)
    axis = (q - p) / w[:, None]
    # the fingers close along the contact line (x, up to the half-turn symmetry) ...
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", R[:, :, 0], axis)), 1.0, atol=1e-9)
    # ... which runs along the inward normal at p, and the normal at q is within the cone
    np.testing.assert_allclose(np.einsum("ij,ij->i", g.normals[:, 0], axis), -1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", g.normals[:, 1], axis) >= np.cos(cfg.cone_angle) - 1e-6)
    # the contact midpoint lies on the approach axis at the grasp centre + depth offset
    mid = t + (gripper.GRASP_CENTER[2] + g.depth)[:, None] * R[:, :, 2]
    np.testing.assert_allclose(mid, (p + q) / 2, atol=1e-9)
    assert np.all((g.depth >= cfg.depth_range[0]) & (g.depth <= cfg.depth_range[1]))
    # the open hand contains no surface point of the object
    assert hand_contains(g.poses, sample_surface(obj, 3000, seed=9).points, margin=-5e-4).mean() < 0.02
    # labelled contact parts are those of primitives the contacts lie on
    per = np.abs(sdf.per_primitive(q))
    names = [obj.primitives[i].part for i in range(len(obj.primitives))]
    for k in range(len(g)):
        assert g.part_names[g.parts[k, 1]] in {names[i] for i in np.nonzero(per[k] < 1e-6)[0]}
    # both finger orientations (half turn about z) occur
    sgn = np.sign(np.einsum("ij,ij->i", R[:, :, 0], axis))
    assert (sgn > 0).any() and (sgn < 0).any()


@pytest.mark.parametrize("cat", categories())
def test_every_category_has_franka_graspable_candidates(cat):
    g = sample_antipodal(make_object(cat, 0), 10, seed=1, config=default_config(batch=256, max_rounds=6))
    assert len(g) >= 5, cat


def test_deterministic_from_seed():
    obj = make_object("wrench", 1)
    a = sample_antipodal(obj, 40, seed=3, config=FAST)
    b = sample_antipodal(obj, 40, seed=3, config=FAST)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.array_equal(a.poses, sample_antipodal(obj, 40, seed=4, config=FAST).poses)


def test_grasp_pose_construction_and_hand_boxes():
    p = np.array([[0.02, 0.0, 0.0]])
    q = np.array([[-0.02, 0.0, 0.0]])
    for flip in (False, True):
        H = grasp_poses(p, q, np.array([0.7]), np.array([0.0]), np.array([flip]))[0]
        centre = H[:3, :3] @ gripper.GRASP_CENTER + H[:3, 3]
        np.testing.assert_allclose(centre, 0.0, atol=1e-12)
        assert abs(H[:3, 2] @ np.array([1.0, 0, 0])) < 1e-12  # approach perpendicular to the closing line
        # the object's points between the pads are not "inside the hand"; the palm is
        assert not hand_contains(H[None], np.concatenate([p, q, [[0, 0, 0]]]) * 0.99)[0]
        palm = H[:3, :3] @ GRIPPER_BOXES[0, 0] + H[:3, 3]
        assert hand_contains(H[None], palm[None])[0]


def test_bad_request():
    with pytest.raises(ValueError):
        sample_antipodal(make_object("mug", 0), 0)
    with pytest.raises(ValueError):
        sample_antipodal_cloud(np.zeros((10, 3)), np.zeros((10, 3)), 0)


@pytest.mark.parametrize("views", [1, 4])
def test_cloud_candidates_pair_opposite_cloud_points(views):
    obj = make_object("mug", 2_000_000)
    vs = [sample_partial(obj, 512, camera=random_camera(np.random.default_rng([0, k])), seed=k) for k in range(views)]
    pts = np.concatenate([v.points for v in vs]).astype(float)
    nrm = np.concatenate([v.normals for v in vs]).astype(float)
    cfg = CLOUD_CONFIG
    g = sample_antipodal_cloud(pts, nrm, 100, seed=1)
    if views == 1:  # one view sees a mug's outside only: few or no opposite pairs
        assert len(g) < 100
    else:
        assert len(g) == 100
    if len(g) == 0:
        return
    p, q = g.contacts[:, 0], g.contacts[:, 1]
    # both contacts are cloud points, their normals the cloud's
    for c, n in ((p, g.normals[:, 0]), (q, g.normals[:, 1])):
        i = np.linalg.norm(pts[None] - c[:, None], axis=-1).argmin(1)
        np.testing.assert_allclose(pts[i], c, atol=1e-12)
        np.testing.assert_allclose(nrm[i], n, atol=1e-12)
    w = np.linalg.norm(q - p, axis=-1)
    np.testing.assert_allclose(w, g.widths, atol=1e-12)
    n_p = g.normals[:, 0]
    s = -np.einsum("ij,ij->i", q - p, n_p)  # q lies along the ray p - s n_p, within line_radius of it
    assert np.all((s > cfg.min_width) & (s < cfg.max_width))
    assert np.all(np.linalg.norm(q - p + s[:, None] * n_p, axis=-1) < cfg.line_radius)
    assert np.all(-np.einsum("ij,ij->i", g.normals[:, 1], n_p) >= np.cos(cfg.cone_angle) - 1e-9)
    R, t = g.poses[:, :3, :3], g.poses[:, :3, 3]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", R[:, :, 0], (q - p) / w[:, None])), 1.0, atol=1e-9)
    mid = t + (gripper.GRASP_CENTER[2] + g.depth)[:, None] * R[:, :, 2]
    np.testing.assert_allclose(mid, (p + q) / 2, atol=1e-9)
    assert np.all((g.depth >= cfg.depth_range[0]) & (g.depth <= cfg.depth_range[1]))
    assert not hand_contains(g.poses, pts).any()  # the open hand holds no cloud point
    assert np.all(g.parts == -1) and g.part_names == ()
    np.testing.assert_array_equal(g.poses, sample_antipodal_cloud(pts, nrm, 100, seed=1).poses)
    assert not np.array_equal(g.poses, sample_antipodal_cloud(pts, nrm, 100, seed=2).poses)
