"""Frames of a camera-to-robot grasping scene: object, camera, robot base.

Conventions
-----------
A transform is a (..., 4, 4) homogeneous rigid pose (:mod:`hgd_jax.se3`).  The name
``a_from_b`` is the transform mapping points of frame b into frame a::

    p_a = a_from_b @ p_b        (R p_b + t; metres)

so ``a_from_b @ b_from_c = a_from_c`` and ``b_from_a = se3.invert(a_from_b)``.  A grasp
(4, 4) maps gripper-frame points into its parent frame: the sampler's grasps are
``object_from_gripper`` (:func:`hgd_jax.sample`), and a grasp in the robot base frame is
``base_from_object @ object_from_gripper``.

Frames (names accepted by every function taking ``frame``):

* ``"object"``: the object model's frame (origin at the bounding-box centre, metres),
  where the sampler works.
* ``"camera"``: the optical frame of a pinhole camera, OpenCV convention: x to the
  right of the image, y down the image, z along the optical axis into the scene
  (:mod:`hgd_jax.perception.depth`).
* ``"base"``: the robot base (or world) frame, z up, in which grasps are executed.

A scene is :class:`SceneFrames`: the camera's extrinsics (``base_from_camera``) and the
object's pose in the camera frame (``camera_from_object``, what registration estimates,
:mod:`hgd_jax.perception.registration`).  Everything here is a pure JAX function of
arrays (jit / vmap / grad); the frame names are static strings.

The demonstration (the paper's transfer phase) is seen in the camera frame: a MANO hand
(:class:`hgd_jax.hand.ManoParams`, OakInk's wrist-centred convention) or hand points, and
the object's pose in the camera frame.  :func:`demo_to_object_frame` moves it into the
object frame, where :func:`hgd_jax.sample` expects it; :func:`grasps_to_frame` maps the
sampled grasps back into the camera or base frame (the inference phase).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hgd_jax import se3
from hgd_jax.hand import mano as mano_lib

FRAMES = ("object", "camera", "base")


class SceneFrames(NamedTuple):
    """The two transforms that place the frames of a scene (each (4, 4), metres).

    base_from_camera: the camera's pose in the robot base frame (extrinsics).
    camera_from_object: the object's pose in the camera frame.
    """

    base_from_camera: jax.Array
    camera_from_object: jax.Array


def scene_frames(base_from_camera, camera_from_object=None, *, base_from_object=None) -> SceneFrames:
    """A :class:`SceneFrames` from the camera extrinsics and the object's pose, given either in
    the camera frame (``camera_from_object``) or in the base frame (``base_from_object``)."""
    base_from_camera = jnp.asarray(base_from_camera, jnp.float32)
    if (camera_from_object is None) == (base_from_object is None):
        raise ValueError("give exactly one of camera_from_object and base_from_object")
    if camera_from_object is None:
        camera_from_object = se3.compose(se3.invert(base_from_camera), jnp.asarray(base_from_object, jnp.float32))
    camera_from_object = jnp.asarray(camera_from_object, jnp.float32)
    for name, t in (("base_from_camera", base_from_camera), ("camera_from_object", camera_from_object)):
        if t.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (..., 4, 4), got {t.shape}")
    return SceneFrames(base_from_camera, camera_from_object)


def _check_frame(frame: str, name: str = "frame") -> str:
    if frame not in FRAMES:
        raise ValueError(f"{name} must be one of {FRAMES}, got {frame!r}")
    return frame


def frame_from_object(frames: SceneFrames, frame: str) -> jax.Array:
    """``frame_from_object`` (4, 4): maps object-frame points into ``frame``."""
    _check_frame(frame)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=frames.camera_from_object.dtype), frames.camera_from_object.shape)
    if frame == "object":
        return eye
    if frame == "camera":
        return frames.camera_from_object
    return se3.compose(frames.base_from_camera, frames.camera_from_object)


def transform(frames: SceneFrames, dst: str, src: str) -> jax.Array:
    """``dst_from_src`` (4, 4) between two named frames of the scene."""
    _check_frame(dst, "dst")
    _check_frame(src, "src")
    return se3.compose(frame_from_object(frames, dst), se3.invert(frame_from_object(frames, src)))


def points_to_frame(points: jax.Array, frames: SceneFrames, dst: str, src: str) -> jax.Array:
    """Points (..., P, 3) given in frame ``src`` -> the same points in frame ``dst`` (metres)."""
    return se3.transform_points(transform(frames, dst, src), points)


def grasps_to_frame(grasps: jax.Array, frames: SceneFrames, frame: str) -> jax.Array:
    """Grasps (..., 4, 4) gripper -> object frame -> the same grasps gripper -> ``frame``."""
    return frame_from_object(frames, frame) @ grasps


def grasps_from_frame(grasps: jax.Array, frames: SceneFrames, frame: str) -> jax.Array:
    """Inverse of :func:`grasps_to_frame`: grasps gripper -> ``frame`` -> gripper -> object frame."""
    return se3.invert(frame_from_object(frames, frame)) @ grasps


def mano_to_frame(mano: mano_lib.ManoParams, dst_from_src: jax.Array) -> mano_lib.ManoParams:
    """A MANO hand given in frame src -> the same hand in frame dst (one hand; vmap for batches).

    Exact under OakInk's wrist-centred convention (:func:`hgd_jax.hand.forward` with
    ``center_on_wrist=True``, what :func:`hgd_jax.sample` uses): the posed hand is
    ``R_root (hand relative to the wrist) + trans``, so a rigid motion (R, t) changes only
    the root rotation, ``R_root' = R R_root``, and the wrist position, ``trans' = R trans + t``;
    finger pose and shape are frame-free.  The vertices of the returned hand equal
    ``dst_from_src`` applied to the vertices of the given one.
    """
    rot, t = se3.pose_rot(dst_from_src), se3.pose_trans(dst_from_src)
    pose = jnp.asarray(mano.pose)
    root = se3.so3_log(rot @ se3.so3_exp(pose[..., :3]))
    return mano_lib.ManoParams(jnp.concatenate([root, pose[..., 3:]], -1), jnp.asarray(mano.shape),
                               jnp.einsum("...ij,...j->...i", rot, jnp.asarray(mano.trans)) + t)


class CameraDemo(NamedTuple):
    """A demonstration as the camera sees it (camera frame, metres).

    mano: the demonstrating hand (:class:`ManoParams`, wrist-centred) in the camera frame.
    camera_from_object: the object's pose in the camera frame (estimated, e.g. by
      :func:`hgd_jax.perception.registration.register`).
    """

    mano: mano_lib.ManoParams
    camera_from_object: jax.Array


def demo_to_object_frame(demo: CameraDemo) -> mano_lib.ManoParams:
    """The demonstrating hand in the object frame, ready for :func:`hgd_jax.sample`."""
    return mano_to_frame(demo.mano, se3.invert(jnp.asarray(demo.camera_from_object)))


def camera_points_to_object_frame(points: jax.Array, camera_from_object: jax.Array) -> jax.Array:
    """Points (..., P, 3) in the camera frame (hand vertices, an object cloud) -> object frame."""
    return se3.transform_points(se3.invert(jnp.asarray(camera_from_object)), points)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> jax.Array:
    """``parent_from_camera`` (4, 4) of a camera at ``eye`` (3,) looking at ``target`` (3,), both
    in the parent frame (metres), optical frame as in the module doc (z towards the target,
    x right, y down the image; ``up`` (3,) points up the image).  ``up`` must not be parallel
    to the viewing direction."""
    eye, target, up = (jnp.asarray(v, jnp.float32) for v in (eye, target, up))
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    return se3.make_pose(jnp.stack([x, y, z], -1), eye)


class PoseError(NamedTuple):
    """rotation: geodesic angle [deg]; translation: distance of the origins [m]."""

    rotation: jax.Array
    translation: jax.Array


def pose_error(estimate: jax.Array, truth: jax.Array) -> PoseError:
    """Error of a pose (..., 4, 4) against the true one: rotation angle [deg], translation [m]."""
    rot = jnp.degrees(se3.geodesic_distance(se3.pose_rot(estimate), se3.pose_rot(truth)))
    return PoseError(rot, jnp.linalg.norm(se3.pose_trans(estimate) - se3.pose_trans(truth), axis=-1))
