"""From a camera to the robot: frames, depth views, object registration, grasp files.

The paper's transfer and inference phases around the sampler:

- :mod:`~hgd_jax.perception.frames`: object, camera and robot-base frames (``a_from_b``
  (4, 4) transforms, :class:`SceneFrames`); a demonstration seen in the camera frame moved
  into the object frame (:func:`demo_to_object_frame`, :func:`mano_to_frame`); grasps mapped
  into any frame (:func:`grasps_to_frame`, :func:`grasps_from_frame`); :func:`look_at`,
  :func:`pose_error`.
- :mod:`~hgd_jax.perception.depth`: pinhole intrinsics, depth image -> camera-frame cloud
  (:func:`depth_to_cloud`, :func:`resample_points`), a ray-cast depth renderer of meshes with
  occluders and noise (:func:`render_depth`, :class:`DepthNoise`).
- :mod:`~hgd_jax.perception.registration`: the object's pose from a partial, noisy cloud
  (:func:`register`; :func:`make_registration` is the pure, vmappable function), ADD-S
  (:func:`symmetric_error`).
- :mod:`~hgd_jax.perception.grasp_file`: grasps written for a robot as JSON / npz in a named
  frame (:func:`grasp_set`, :func:`write_grasps`, :func:`read_grasps`).

Units: metres; frames are named in every docstring.
"""
from hgd_jax.perception.depth import (DepthImage, DepthNoise, PinholeIntrinsics, depth_noise, depth_to_cloud,
                                      intrinsics, intrinsics_from_fov, render_depth, resample_points)
from hgd_jax.perception.frames import (FRAMES, CameraDemo, PoseError, SceneFrames, demo_to_object_frame,
                                       frame_from_object, grasps_from_frame, grasps_to_frame, look_at, mano_to_frame,
                                       points_to_frame, pose_error, scene_frames, transform)
from hgd_jax.perception.grasp_file import GraspSet, grasp_set, read_grasps, write_grasps
from hgd_jax.perception.registration import (Registration, RegistrationConfig, RegistrationKnobs, make_registration,
                                             register, symmetric_error)

__all__ = ["FRAMES", "CameraDemo", "DepthImage", "DepthNoise", "GraspSet", "PinholeIntrinsics", "PoseError",
           "Registration", "RegistrationConfig", "RegistrationKnobs", "SceneFrames", "demo_to_object_frame",
           "depth_noise", "depth_to_cloud", "frame_from_object", "grasp_set", "grasps_from_frame", "grasps_to_frame",
           "intrinsics", "intrinsics_from_fov", "look_at", "make_registration", "mano_to_frame", "points_to_frame",
           "pose_error", "read_grasps", "register", "render_depth", "resample_points", "scene_frames",
           "symmetric_error", "transform", "write_grasps"]
