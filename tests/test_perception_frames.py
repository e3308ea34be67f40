"""Frames of a camera-to-robot scene: round trips, composition, the MANO move, look_at."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.hand import builtin_hand, forward, ManoParams
from hgd_jax.perception import frames


def _pose(seed, scale=0.3):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return se3.make_pose(se3.random_rotation(k1), scale * jax.random.normal(k2, (3,)))


@pytest.fixture(scope="module")
def scene():
    return frames.scene_frames(_pose(1), _pose(2))


@pytest.fixture(scope="module")
def grasps():
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    return se3.make_pose(se3.random_rotation(k1, (5,)), 0.1 * jax.random.normal(k2, (5, 3)))


def test_transform_composes_and_inverts(scene):
    for a in frames.FRAMES:
        for b in frames.FRAMES:
            t_ab = frames.transform(scene, a, b)
            np.testing.assert_allclose(t_ab @ frames.transform(scene, b, a), np.eye(4), atol=1e-5)
            for c in frames.FRAMES:
                np.testing.assert_allclose(t_ab @ frames.transform(scene, b, c), frames.transform(scene, a, c),
                                           atol=1e-5)
    np.testing.assert_allclose(frames.transform(scene, "camera", "object"), scene.camera_from_object, atol=1e-6)
    np.testing.assert_allclose(frames.transform(scene, "base", "camera"), scene.base_from_camera, atol=1e-6)


def test_scene_from_base_pose_matches():
    base_from_object = _pose(5)
    s = frames.scene_frames(_pose(4), base_from_object=base_from_object)
    np.testing.assert_allclose(frames.frame_from_object(s, "base"), base_from_object, atol=1e-5)
    with pytest.raises(ValueError, match="exactly one"):
        frames.scene_frames(_pose(4))
    with pytest.raises(ValueError, match="frame"):
        frames.frame_from_object(s, "world")


@pytest.mark.parametrize("frame", frames.FRAMES)
def test_grasp_round_trip_and_points(scene, grasps, frame):
    g = frames.grasps_to_frame(grasps, scene, frame)
    np.testing.assert_allclose(frames.grasps_from_frame(g, scene, frame), grasps, atol=1e-5)
    # the grasp centre mapped as a point equals the centre of the mapped grasp
    centre = jnp.array([[0.0, 0.0, 0.1034]])
    in_obj = jax.vmap(lambda p: se3.transform_points(p, centre))(grasps)[:, 0]
    in_frame = jax.vmap(lambda p: se3.transform_points(p, centre))(g)[:, 0]
    np.testing.assert_allclose(frames.points_to_frame(in_obj, scene, frame, "object"), in_frame, atol=1e-5)
    assert bool(jnp.all(se3.is_rigid(g)))


def test_mano_to_frame_moves_the_hand_rigidly():
    model = builtin_hand()
    key = jax.random.PRNGKey(0)
    pose = 0.3 * jax.random.normal(key, (48,))
    mano = ManoParams(pose, 0.5 * jnp.ones(10), jnp.array([0.05, -0.02, 0.3]))
    t = _pose(7)
    moved = frames.mano_to_frame(mano, t)
    v_src = forward(model, mano).vertices
    v_dst = forward(model, moved).vertices
    np.testing.assert_allclose(v_dst, se3.transform_points(t, v_src), atol=2e-5)
    np.testing.assert_array_equal(moved.pose[3:], mano.pose[3:])
    back = frames.mano_to_frame(moved, se3.invert(t))
    np.testing.assert_allclose(forward(model, back).vertices, v_src, atol=2e-5)


def test_demo_to_object_frame_and_jit():
    model = builtin_hand()
    camera_from_object = _pose(8)
    mano_obj = ManoParams(0.2 * jnp.ones(48), jnp.zeros(10), jnp.array([0.0, 0.08, 0.02]))
    mano_cam = frames.mano_to_frame(mano_obj, camera_from_object)
    demo = frames.CameraDemo(mano_cam, camera_from_object)
    got = jax.jit(frames.demo_to_object_frame)(demo)
    np.testing.assert_allclose(forward(model, got).vertices, forward(model, mano_obj).vertices, atol=2e-5)
    pts = forward(model, mano_cam).vertices
    np.testing.assert_allclose(frames.camera_points_to_object_frame(pts, camera_from_object),
                               forward(model, mano_obj).vertices, atol=2e-5)
    # vmap over several scenes
    poses = jnp.stack([_pose(9), _pose(10)])
    batch = jax.vmap(lambda p: frames.mano_to_frame(mano_obj, p))(poses)
    assert batch.pose.shape == (2, 48) and batch.trans.shape == (2, 3)


def test_look_at_optical_axis():
    eye, target = jnp.array([0.5, 0.1, 0.4]), jnp.array([0.0, 0.0, 0.05])
    cam = frames.look_at(eye, target)
    assert bool(se3.is_rigid(cam))
    # the target lies on the camera's +z axis, the image's up (-y) has a positive world z
    p = se3.transform_points(se3.invert(cam), target[None])[0]
    np.testing.assert_allclose(p[:2], 0.0, atol=1e-6)
    assert float(p[2]) == pytest.approx(float(jnp.linalg.norm(eye - target)), rel=1e-5)
    assert float(-cam[2, 1]) > 0


def test_pose_error_values():
    a = se3.make_pose(se3.so3_exp(jnp.array([0.0, 0.0, np.radians(10.0)])), jnp.array([0.0, 0.003, 0.004]))
    e = frames.pose_error(a, jnp.eye(4))
    assert float(e.rotation) == pytest.approx(10.0, abs=1e-3)
    assert float(e.translation) == pytest.approx(0.005, abs=1e-7)
