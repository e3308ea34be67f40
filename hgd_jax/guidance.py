"""Task constraints from a human demonstration as a differentiable guidance loss.

    L_region = ReLU(|c(H) - P_region| - tau_region)        c(H): grasp centre, metres
    L_direct = ReLU(d_sym(Rot(H), D_direct) - tau_direct)  d_sym: geodesic angle, rad
    L        = beta * L_region + L_direct

c(H) is the point between the finger pads, 0.1034 m along the approach axis (not the
hand base).  Because the parallel jaw looks the same after a half turn about its
approach axis, d_sym is the smaller geodesic distance of Rot(H) and Rot(H) @ Rz(pi) to
D_direct.  All knobs are traced (:class:`GuidanceKnobs`), so changing them never
recompiles.  Defaults: see :func:`default_knobs`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hgd_jax import gripper, se3


class GraspTarget(NamedTuple):
    """What the demonstration asks for, object frame."""

    point: jax.Array  # (3,) P_region, metres
    rot: jax.Array  # (3, 3) D_direct, a gripper orientation


class GuidanceKnobs(NamedTuple):
    beta: jax.Array  # weight of L_region [1/m]
    tau_region: jax.Array  # m
    tau_direct: jax.Array  # rad


def default_knobs(beta: float = 10.0, tau_region: float = 0.01, tau_direct: float = 0.35) -> GuidanceKnobs:
    """beta = 10 /m makes 1 cm of region error weigh like 0.1 rad (5.7 deg) of orientation.

    tau_region = 1 cm and tau_direct = 0.35 rad (20 deg) leave the learned score free to
    pick a stable grasp inside a small neighbourhood of the demonstration; the evaluation
    thresholds of the authors' code are looser (5 cm, 45 deg).
    """
    return GuidanceKnobs(jnp.float32(beta), jnp.float32(tau_region), jnp.float32(tau_direct))


def symmetric_angle(rot: jax.Array, target: jax.Array) -> jax.Array:
    """Geodesic angle [rad] from the nearer of rot and rot @ Rz(pi) to target. (..., 3, 3) -> (...)."""
    flip = jnp.asarray(gripper.HALF_TURN_Z, rot.dtype)
    return jnp.minimum(se3.geodesic_distance(rot, target), se3.geodesic_distance(rot @ flip, target))


def region_distance(rot: jax.Array, trans: jax.Array, point: jax.Array) -> jax.Array:
    """Distance [m] from the grasp centre of (rot, trans) to point. (..., 3, 3), (..., 3) -> (...)."""
    centre = trans + rot[..., :, 2] * gripper.GRASP_CENTER[2]
    d2 = jnp.sum(jnp.square(centre - point), -1)
    safe = jnp.where(d2 > 1e-12, d2, 1.0)
    return jnp.where(d2 > 1e-12, jnp.sqrt(safe), 0.0)


def constraint_loss(rot: jax.Array, trans: jax.Array, target: GraspTarget, knobs: GuidanceKnobs) -> jax.Array:
    """L = beta * L_region + L_direct for grasps (..., 3, 3), (..., 3) metres, object frame."""
    l_region = jax.nn.relu(region_distance(rot, trans, target.point) - knobs.tau_region)
    l_direct = jax.nn.relu(symmetric_angle(rot, target.rot) - knobs.tau_direct)
    return knobs.beta * l_region + l_direct


def constraint_values(poses: jax.Array, target: GraspTarget) -> dict[str, jax.Array]:
    """Per-grasp region distance [m] and symmetric angle [rad] of poses (..., 4, 4)."""
    rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
    return {"region_distance": region_distance(rot, trans, target.point),
            "angle": symmetric_angle(rot, target.rot)}
