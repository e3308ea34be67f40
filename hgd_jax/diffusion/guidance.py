"""Task constraints from a human demonstration as a differentiable guidance loss.

    L_region = ReLU(|c(H) - P_region| - tau_region)        c(H): grasp centre, metres
    L_direct = ReLU(d_sym(Rot(H), D_direct) - tau_direct)  d_sym: geodesic angle, rad
               (with approach_only = 1: the angle between the approach axes, as the
               authors' code does; blends linearly in between)
    L        = beta * L_region + L_direct                  (the paper's constraint loss)
    L_guide  = L + gamma * L_collision + pad_weight * L_pads
                 + pad_region_weight * L_pad_region + pad_gap_weight * L_pad_gap
                                                             (what the sampler follows)
    L_collision = max over cloud points x, open-hand boxes b of depth_b(x)   [m]
    L_pads   = 1 - sum_x w(x) k(x) / sum_x w(x)              (fraction, 0..1)
    L_pad_region = sum over the two pads of
               E_pad[ReLU(|x - P_region| - pad_region_radius)]                 [m]
    L_pad_gap = E_+pad[x_g] - E_-pad[x_g]     (x_g: gripper-frame closing coordinate) [m]

c(H) is the point between the finger pads, 0.1034 m along the approach axis (not the
hand base).  Because the parallel jaw looks the same after a half turn about its
approach axis, d_sym is the smaller geodesic distance of Rot(H) and Rot(H) @ Rz(pi) to
D_direct.  depth_b(x) is how far the object point x lies inside box b of the open hand
(:data:`hgd_jax.gripper.OPEN_HAND_BOXES` grown by ``collision_margin``), 0 outside: its
gradient pushes the hand out of the object along the shortest way (the deepest point's
exit direction, a unit-size gradient like L_region's, whatever the cloud's density).  It
is not in the paper: the sampler adds it only when built with ``collision=True``
(``SampleConfig(collision=True)``); otherwise, or with ``gamma = 0``, the guidance is the
paper's exactly.  All knobs are traced (:class:`GuidanceKnobs`), so changing them never
recompiles.  Defaults: see :func:`default_knobs`.

L_pads (not in the paper either; ``SampleConfig(pads=True)``) asks the jaws to close on
what the human touched: w(x) is a soft indicator (sigmoid edges, width ``pad_softness``)
that cloud point x lies in the slab the finger pads sweep while closing (|x| < 0.04 m,
|y| < 8.75 mm, z 95.4..111.9 mm, gripper frame) and k(x) in {0, 1} says whether the
demonstration's hand touches x (:func:`hgd_jax.hand.contacts.contacts`, carried in
``GraspTarget.contacts``).  It uses the demonstration only -- no part labels -- and is the
differentiable stand-in for the benchmark's "both pads on the demonstrated part".  An
empty slab (grasp in the air) gives 1 and no gradient; L_region then does the work.

L_pad_region (not in the paper; also ``SampleConfig(pads=True)``, weight ``pad_region_weight``
[1/m], 0 = off) asks that where each pad first meets the cloud while closing lies within
``pad_region_radius`` of P_region, so that neither pad closes on a neighbouring part far
from the demonstrated region.  E_pad is a soft "first point met": over the cloud points in
that pad's half of the closing slab (soft edges as in L_pads), weights
exp(+-x / pad_softness) in the gripper frame favour the point nearest the open pad (largest
x for the +x pad, smallest for the -x pad), the sweep of :func:`hgd_jax.metrics.pad_contact_parts`.
It uses the cloud and P_region only (no part labels, no contact mask); a pad whose half of
the slab is empty contributes 0.

L_pad_gap (not in the paper; ``SampleConfig(pads=True)``, weight ``pad_gap_weight`` [1/m], 0 =
off) is the gap [m] between the points the two pads first meet (the same soft weights),
0.04 m for a pad whose half is empty: it turns the closing axis towards the direction in which
the cloud between the pads is narrowest, the jaws closing across the part rather than along
it.  Cloud only.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import gripper, se3


class GraspTarget(NamedTuple):
    """What the demonstration asks for, object frame."""

    point: jax.Array  # (3,) P_region, metres
    rot: jax.Array  # (3, 3) D_direct, a gripper orientation
    contacts: jax.Array | None = None  # (N,) 1 where the hand touches cloud point n; L_pads only


class GuidanceKnobs(NamedTuple):
    beta: jax.Array  # weight of L_region [1/m]
    tau_region: jax.Array  # m
    tau_direct: jax.Array  # rad
    gamma: jax.Array = 0.0  # weight of L_collision [1/m] (like beta); 0 = the paper
    collision_margin: jax.Array = 0.0  # m, grows the hand's boxes for L_collision
    pad_weight: jax.Array = 0.0  # weight of L_pads (a fraction, like L_direct's radians); 0 = the paper
    pad_softness: jax.Array = 0.003  # m, width of the pad slab's soft edges in L_pads
    approach_only: jax.Array = 0.0  # 0: L_direct on the full rotation (paper); 1: approach axis only (authors' code)
    pad_region_weight: jax.Array = 0.0  # weight of L_pad_region [1/m] (like beta); 0 = the paper
    pad_region_radius: jax.Array = 0.03  # m, how far from P_region a pad may meet the cloud in L_pad_region
    pad_gap_weight: jax.Array = 0.0  # weight of L_pad_gap [1/m] (like beta); 0 = the paper


def default_knobs(beta: float = 10.0, tau_region: float = 0.01, tau_direct: float = 0.35,
                  gamma: float = 0.0, collision_margin: float = 0.0, pad_weight: float = 0.0,
                  pad_softness: float = 0.003, approach_only: float = 0.0, pad_region_weight: float = 0.0,
                  pad_region_radius: float = 0.03, pad_gap_weight: float = 0.0) -> GuidanceKnobs:
    """beta = 10 /m makes 1 cm of region error weigh like 0.1 rad (5.7 deg) of orientation.

    tau_region = 1 cm and tau_direct = 0.35 rad (20 deg) leave the learned score free to
    pick a stable grasp inside a small neighbourhood of the demonstration; the evaluation
    thresholds of the authors' code are looser (5 cm, 45 deg).  gamma = 0: no collision term;
    pad_weight = 0: no pad term; approach_only = 0: L_direct on the whole rotation (paper);
    pad_region_weight = 0: no pad-region term (radius 3 cm: about a handle's width);
    pad_gap_weight = 0: no pad-gap term.
    """
    return GuidanceKnobs(*(jnp.float32(v) for v in (beta, tau_region, tau_direct, gamma, collision_margin,
                                                    pad_weight, pad_softness, approach_only, pad_region_weight,
                                                    pad_region_radius, pad_gap_weight)))


def symmetric_angle(rot: jax.Array, target: jax.Array) -> jax.Array:
    """Geodesic angle [rad] from the nearer of rot and rot @ Rz(pi) to target. (..., 3, 3) -> (...)."""
    flip = jnp.asarray(gripper.HALF_TURN_Z, rot.dtype)
    return jnp.minimum(se3.geodesic_distance(rot, target), se3.geodesic_distance(rot @ flip, target))


def approach_angle(rot: jax.Array, target: jax.Array) -> jax.Array:
    """Angle [rad] between the approach (z) axes of rot and target. (..., 3, 3) -> (...).
    atan2 form: finite gradient everywhere except exactly at 0, which a positive tau_direct hides."""
    a, b = rot[..., :, 2], target[..., :, 2]
    cross = jnp.cross(a, b)
    c2 = jnp.sum(jnp.square(cross), -1)
    sin = jnp.where(c2 > 1e-12, jnp.sqrt(jnp.where(c2 > 1e-12, c2, 1.0)), 0.0)
    return jnp.arctan2(sin, jnp.sum(a * b, -1))


def region_distance(rot: jax.Array, trans: jax.Array, point: jax.Array) -> jax.Array:
    """Distance [m] from the grasp centre of (rot, trans) to point. (..., 3, 3), (..., 3) -> (...)."""
    centre = trans + rot[..., :, 2] * gripper.GRASP_CENTER[2]
    d2 = jnp.sum(jnp.square(centre - point), -1)
    safe = jnp.where(d2 > 1e-12, d2, 1.0)
    return jnp.where(d2 > 1e-12, jnp.sqrt(safe), 0.0)


def constraint_loss(rot: jax.Array, trans: jax.Array, target: GraspTarget, knobs: GuidanceKnobs) -> jax.Array:
    """L = beta * L_region + L_direct for grasps (..., 3, 3), (..., 3) metres, object frame."""
    l_region = jax.nn.relu(region_distance(rot, trans, target.point) - knobs.tau_region)
    w = knobs.approach_only
    angle = (1.0 - w) * symmetric_angle(rot, target.rot) + w * approach_angle(rot, target.rot)
    l_direct = jax.nn.relu(angle - knobs.tau_direct)
    return knobs.beta * l_region + l_direct


def penetration(rot: jax.Array, trans: jax.Array, cloud: jax.Array, margin=0.0) -> jax.Array:
    """L_collision [m]: depth of the deepest cloud point inside the open hand's boxes.

    rot (..., 3, 3), trans (..., 3) metres, object frame; cloud (N, 3) metres, object frame;
    margin [m] grows every box.  -> (...); 0 when no point is inside the open hand.
    """
    local = jnp.einsum("...ji,...nj->...ni", rot, cloud - trans[..., None, :])  # (..., N, 3) R^T (x - t)
    boxes = jnp.asarray(gripper.OPEN_HAND_BOXES, local.dtype)  # (5, 2, 3)
    gap = boxes[:, 1] + margin - jnp.abs(local[..., None, :] - boxes[:, 0])  # (..., N, 5, 3)
    depth = jax.nn.relu(jnp.min(gap, axis=-1))  # (..., N, 5) > 0 only inside
    return jnp.max(depth, axis=(-2, -1))


PAD_SLAB = np.array([[0.0, 0.0, 0.10365], [0.04, 0.00875, 0.00825]])  # (centre, half extents) m, gripper frame


def pads_off_contacts(rot: jax.Array, trans: jax.Array, cloud: jax.Array, contacts: jax.Array,
                      softness=0.003) -> jax.Array:
    """L_pads: the (soft) fraction of cloud points in the closing pads' slab that the hand
    does not touch.  rot (..., 3, 3), trans (..., 3) m, cloud (N, 3) m, object frame;
    contacts (N,) in [0, 1]; softness [m].  -> (...) in [0, 1]; 1 for an empty slab."""
    local = jnp.einsum("...ji,...nj->...ni", rot, cloud - trans[..., None, :])  # (..., N, 3) R^T (x - t)
    slab = jnp.asarray(PAD_SLAB, local.dtype)
    inside = jax.nn.sigmoid((slab[1] - jnp.abs(local - slab[0])) / softness)  # (..., N, 3)
    w = jnp.prod(inside, axis=-1)  # (..., N)
    touched = jnp.sum(w * jnp.asarray(contacts, w.dtype), -1)  # (...)
    return 1.0 - touched / (jnp.sum(w, -1) + 1e-3)


def pad_first_points(rot: jax.Array, trans: jax.Array, cloud: jax.Array, softness=0.003) -> jax.Array:
    """Soft weights (..., 2, N) of where the +x and -x pad first meet the cloud while closing.

    rot (..., 3, 3), trans (..., 3) m, cloud (N, 3) m, object frame; softness [m] (the slab's
    edges and the exp(+-x / softness) preference for the point nearest the open pad).  Each
    row sums to 1 over the cloud points in that pad's half of the slab (soft membership of
    at least 1/4), and to 0 when that half is empty.
    """
    local = jnp.einsum("...ji,...nj->...ni", rot, cloud - trans[..., None, :])  # (..., N, 3) R^T (x - t)
    slab = jnp.asarray(PAD_SLAB, local.dtype)
    inside = jnp.prod(jax.nn.sigmoid((slab[1] - jnp.abs(local - slab[0])) / softness), -1)  # (..., N)
    x = local[..., 0]
    sides = []
    for sign in (1.0, -1.0):
        s = sign * x  # (..., N): the pad's closing coordinate, 0.04 m at the open pad
        half = inside * jax.nn.sigmoid(s / softness)  # the pad's half of the slab
        # candidates: the points at least half inside (a hard set, so that the preference for the
        # open pad's side, up to 0.04 m / softness nats, never outweighs a soft edge); inside it
        # the soft edges and the preference (which stops at the open pad) both carry gradient
        near_open = jnp.minimum(s, slab[1, 0]) / softness
        logit = jnp.where(half > 0.25, near_open + jnp.log(jnp.maximum(half, 0.25)), -jnp.inf)
        top = jax.lax.stop_gradient(jnp.max(logit, -1, keepdims=True))
        top = jnp.where(jnp.isfinite(top), top, 0.0)
        e = jnp.exp(logit - top)  # (..., N), 0 outside
        total = jnp.sum(e, -1, keepdims=True)
        sides.append(e / jnp.maximum(total, 1e-12) * (total > 1e-12))
    return jnp.stack(sides, -2)


def pads_off_region(rot: jax.Array, trans: jax.Array, cloud: jax.Array, point: jax.Array, radius=0.03,
                    softness=0.003) -> jax.Array:
    """L_pad_region [m]: for each pad, how much farther than ``radius`` [m] from ``point``
    (P_region (3,), m) the cloud points it first meets lie on average; summed over the two
    pads.  rot (..., 3, 3), trans (..., 3), cloud (N, 3), object frame.  -> (...) >= 0."""
    return _off_region(pad_first_points(rot, trans, cloud, softness), cloud, point, radius)


def _off_region(w: jax.Array, cloud: jax.Array, point: jax.Array, radius) -> jax.Array:
    """pads_off_region from the pads' first-point weights w (..., 2, N)."""
    far = jax.nn.relu(jnp.linalg.norm(cloud - point, axis=-1) - radius)  # (N,)
    return jnp.sum(w * far, axis=(-2, -1))


def pad_gap(rot: jax.Array, trans: jax.Array, cloud: jax.Array, softness=0.003) -> jax.Array:
    """L_pad_gap [m]: the gap along the closing axis between the (soft) points the +x and -x pad
    first meet, a pad meeting nothing counting as open (0.04 m).  rot (..., 3, 3), trans (..., 3)
    m, cloud (N, 3) m, object frame.  -> (...) in [0, 0.08]."""
    return _gap(pad_first_points(rot, trans, cloud, softness), rot, trans, cloud)


def _gap(w: jax.Array, rot: jax.Array, trans: jax.Array, cloud: jax.Array) -> jax.Array:
    """pad_gap from the pads' first-point weights w (..., 2, N)."""
    x = jnp.einsum("...i,...ni->...n", rot[..., :, 0], cloud - trans[..., None, :])  # (..., N) gripper x
    open_x = PAD_SLAB[1, 0]
    mass = jnp.sum(w, -1)  # (..., 2): 1, or 0 for an empty half
    plus = jnp.sum(w[..., 0, :] * x, -1) + (1.0 - mass[..., 0]) * open_x
    minus = jnp.sum(w[..., 1, :] * x, -1) - (1.0 - mass[..., 1]) * open_x
    return plus - minus


def guidance_loss(rot: jax.Array, trans: jax.Array, target: GraspTarget, cloud: jax.Array,
                  knobs: GuidanceKnobs, *, collision: bool = True, pads: bool = False) -> jax.Array:
    """L_guide = constraint_loss (+ gamma * penetration) (+ pad_weight * pads_off_contacts
    + pad_region_weight * pads_off_region + pad_gap_weight * pad_gap): what the guided sampler
    descends. (...)
    collision / pads (static) switch the terms on."""
    loss = constraint_loss(rot, trans, target, knobs)
    if collision:
        loss = loss + knobs.gamma * penetration(rot, trans, cloud, knobs.collision_margin)
    if pads:
        if target.contacts is None:
            raise ValueError("pads=True needs target.contacts (N,): which cloud points the hand touches")
        loss = loss + knobs.pad_weight * pads_off_contacts(rot, trans, cloud, target.contacts, knobs.pad_softness)
        first = pad_first_points(rot, trans, cloud, knobs.pad_softness)  # (..., 2, N), shared by both terms
        loss = loss + knobs.pad_region_weight * _off_region(first, cloud, target.point, knobs.pad_region_radius)
        loss = loss + knobs.pad_gap_weight * _gap(first, rot, trans, cloud)
    return loss


def constraint_values(poses: jax.Array, target: GraspTarget) -> dict[str, jax.Array]:
    """Per-grasp region distance [m] and symmetric angle [rad] of poses (..., 4, 4)."""
    rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
    return {"region_distance": region_distance(rot, trans, target.point),
            "angle": symmetric_angle(rot, target.rot)}
