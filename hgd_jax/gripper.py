"""Franka (panda) parallel-jaw gripper geometry in the ACRONYM / Contact-GraspNet frame.

Gripper frame (metres): origin at the hand base, +z is the approach direction, the
fingers close along x, y is the normal of the closing plane.  The jaw opens to 0.08 m
(0.04 m per finger); the grasp centre between the finger pads is at z = 0.1034 m.
The gripper is symmetric under a half turn about its approach (z) axis.
"""
from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from hgd_jax import se3

MAX_OPENING = 0.08  # m, both fingers
FINGER_TRAVEL = 0.04  # m, per finger
GRASP_CENTER = np.array([0.0, 0.0, 0.1034])  # m, between the finger pads
FINGER_TIP_Z = 0.1122  # m
FINGER_BASE_Z = 0.066  # m, crossbar height (finger roots)
PAD_X = 0.0407  # m, |x| of the pad surfaces when fully open (0.0399..0.0415)

# Contact-GraspNet's 5 control points (gripper frame, metres).
CONTROL_POINTS = np.array(
    [[0.0, 0.0, 0.0], [0.05269, 0.0, 0.07527], [-0.05269, 0.0, 0.07527],
     [0.05269, 0.0, 0.10527], [-0.05269, 0.0, 0.10527]]
)

# The open Franka hand as boxes (centre, half extents), gripper frame, metres: the palm,
# then per finger the pad (inner face at |x| = 0.04) and the knuckle.  Same numbers as the
# simulator's primitive hand (hgd_jax.sim.mjcf); used by the antipodal candidate filter and
# by the collision term of the guidance (hgd_jax.diffusion.guidance.penetration).
OPEN_HAND_BOXES = np.array([
    [[0.0, 0.0, 0.030], [0.102, 0.024, 0.026]],
    [[0.0476, 0.0, 0.10365], [0.0076, 0.00875, 0.00825]],
    [[-0.0476, 0.0, 0.10365], [0.0076, 0.00875, 0.00825]],
    [[0.0575, 0.0, 0.0764], [0.0085, 0.011, 0.018]],
    [[-0.0575, 0.0, 0.0764], [0.0085, 0.011, 0.018]],
])

# Half turn about the approach axis: the gripper looks the same after it.
HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])

# Box in which the default gripper points lie (the authors' code: uniform in a box of
# scale [0.7, 0.5, 0.7] around [0, 0, 0.5] in network units, i.e. / 8 in metres).
POINTS_BOX_CENTER = np.array([0.0, 0.0, 0.5]) / 8.0  # m
POINTS_BOX_SIZE = np.array([0.7, 0.5, 0.7]) / 8.0  # m, full edge lengths


def _halton(n: int, base: int) -> np.ndarray:
    """First n terms (starting at index 1) of the van der Corput sequence in `base`."""
    out = np.zeros(n)
    for i in range(n):
        f, r, k = 1.0, 0.0, i + 1
        while k > 0:
            f /= base
            r += f * (k % base)
            k //= base
        out[i] = r
    return out


def gripper_points(num_points: int = 30) -> np.ndarray:
    """The fixed, deterministic set of `num_points` gripper points (g, 3), metres, gripper frame.

    Points of a 3-d Halton sequence (bases 2, 3, 5) mapped into the box
    ``POINTS_BOX_CENTER +- POINTS_BOX_SIZE / 2``: evenly spread like the authors'
    uniform random box, but the same on every machine and with no file to ship.
    One point becomes one transformer token.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    u = np.stack([_halton(num_points, b) for b in (2, 3, 5)], -1)  # (g, 3) in [0, 1)
    return POINTS_BOX_CENTER + (u - 0.5) * POINTS_BOX_SIZE


def grasp_points(poses: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Map grasps H (..., 4, 4) to the gripper points X_g (..., g, 3) in H's parent frame."""
    return se3.transform_points(poses, jnp.asarray(points, poses.dtype))


def grasp_center(poses: jnp.ndarray) -> jnp.ndarray:
    """Point between the finger pads (..., 3) for grasps (..., 4, 4), parent frame, metres."""
    return se3.pose_trans(poses) + se3.pose_rot(poses)[..., :, 2] * GRASP_CENTER[2]


def marker_segments(pose: np.ndarray | None = None, opening: float = MAX_OPENING) -> np.ndarray:
    """Line segments (S, 2, 3) of the usual gripper marker, for drawing; metres."""
    h = opening / 2 + 0.001
    segs = np.array(
        [[[0, 0, 0], [0, 0, FINGER_BASE_Z]],
         [[-h, 0, FINGER_BASE_Z], [h, 0, FINGER_BASE_Z]],
         [[-h, 0, FINGER_BASE_Z], [-h, 0, FINGER_TIP_Z]],
         [[h, 0, FINGER_BASE_Z], [h, 0, FINGER_TIP_Z]]], dtype=float)
    if pose is None:
        return segs
    pose = np.asarray(pose)
    return segs @ pose[:3, :3].T + pose[:3, 3]
