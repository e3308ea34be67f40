"""Choosing among K guided candidates of one object: a ranking score and optional verification.

Score of candidate i (lower is better)::

    s_i = disc_weight * softplus(-logit_i)        # -log p(hold), the discriminator (hgd_jax.nn.discriminator)
        + loss_weight * loss_i                    # the guidance loss the sampler returns
        + contact_weight * pad_distance_i         # [1/m] x [m], the pads' distance to the demonstrated contacts
        + clear_weight * penetration_i            # [1/m] x [m], the deepest cloud point inside the open hand
        + empty_weight * empty_i                  # 1 when a closing pad meets no cloud point, else 0

``pad_distance`` (:func:`pad_contact_distance`) is the larger of the two pads' distances from
where each pad first meets the cloud while closing to the nearest cloud point the
demonstrating hand touches (``contact_mask``, :func:`hgd_jax.hand.targets.demo_to_target`):
0 when both pads close on the touched region, large when a pad closes on a neighbouring
part while the grasp centre is on P_region.  It needs no part labels.

Verification (``SelectConfig.verify_top = m > 0``): the m best-scored candidates go through
``check(obj_index, poses) -> GraspResult`` (the pure MJX check of
:func:`hgd_jax.sim.make_check_fn`, or any jittable function of that signature) inside the
same program; the kept grasps are then ordered in tiers, by score within a tier:

  0. verified success whose approach is within ``compliant_angle`` of D_direct and whose pads
     are within ``contact_tolerance`` of the contacts (the run-time stand-in for task compliance),
  1. other verified successes,
  2. candidates left unchecked (rank > m),
  3. verified failures (collision, no contact, slipped, unstable).

So a verified selection never returns a candidate the check failed while a checked one holds.

Everything is a pure function of arrays of one object (the fields of
:class:`hgd_jax.api.SampleResult`: grasps (K, 4, 4), loss (K,), the target's D_direct, plus
the cloud and the demonstration's contact mask); jit and vmap over objects at the caller.
The last two terms (``SelectConfig.clearance``) need nothing but the cloud: what a grasp's
open hand would hit, and whether both pads would close on something.
Knobs are traced (:class:`SelectKnobs`), the config is static (:class:`SelectConfig`).
Units: metres, radians, object frame.

Cost per object (K candidates, N cloud points): the pad term is O(K N + N^2) (the distance of
every cloud point to the contact set once, then a gather per pad); the discriminator is one
encoder pass plus a small network per candidate on its M local points; verification runs
the MJX protocol (325 ticks) on m grasps, the dominant cost on a GPU.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import discriminator as disc_lib

SUCCESS = 0  # hgd_jax.sim.SUCCESS (kept here so that this module imports no simulator)
UNCHECKED = -1  # outcome of a candidate the check did not run on
PAD_HALF_Y = 0.00875  # m, the Franka pad's half width (hgd_jax.metrics)
PAD_Z = (0.0954, 0.1119)  # m, the pad's extent along the approach axis
PAD_OPEN_X = 0.04  # m, |x| of the open pads' inner faces


class SelectKnobs(NamedTuple):
    """Traced knobs (float32 scalars; names distinct from :class:`hgd_jax.api.Knobs`' fields).
    disc_weight: weight of -log p(hold); loss_weight: weight of the guidance loss;
    contact_weight [1/m]: weight of the pads' distance to the demonstrated contacts;
    contact_empty [m]: the distance of a pad that closes on nothing; contact_margin [m]: how
    far outside the pad's face a cloud point still counts as met; compliant_angle [rad],
    contact_tolerance [m]: the compliance stand-in of verified tier 0; clear_weight [1/m]: weight
    of the open hand's penetration; empty_weight: weight of a pad that closes on nothing."""

    disc_weight: jax.Array
    loss_weight: jax.Array
    contact_weight: jax.Array
    contact_empty: jax.Array
    contact_margin: jax.Array
    compliant_angle: jax.Array
    contact_tolerance: jax.Array
    clear_weight: jax.Array
    empty_weight: jax.Array


def default_knobs(disc_weight: float = 1.0, loss_weight: float = 1.0, contact_weight: float = 30.0,
                  contact_empty: float = 0.1, contact_margin: float = 0.002,
                  compliant_angle: float = float(np.pi / 4), contact_tolerance: float = 0.015,
                  clear_weight: float = 300.0, empty_weight: float = 1.0) -> SelectKnobs:
    """contact_weight = 30 /m makes 1 cm of pad distance weigh 0.3, like 0.3 rad of orientation
    loss or a drop of p(hold) from 1 to 0.74; clear_weight = 300 /m makes 1 mm of penetration
    weigh as much, and a pad that closes on nothing (empty_weight 1) more than 3 mm."""
    return SelectKnobs(*(jnp.float32(v) for v in (disc_weight, loss_weight, contact_weight, contact_empty,
                                                  contact_margin, compliant_angle, contact_tolerance,
                                                  clear_weight, empty_weight)))


@dataclasses.dataclass(frozen=True)
class SelectConfig:
    """Static selection settings.  discriminator: score with the discriminator (needs its
    params); pads: add the pad-contact term (needs the contact mask); clearance: add the
    open-hand penetration and empty-pad terms (the cloud only); verify_top: check the m
    best-scored candidates (0: no check; needs ``check``); num_keep: grasps returned.
    disc: the discriminator's config."""

    discriminator: bool = True
    pads: bool = True
    clearance: bool = False
    verify_top: int = 0
    num_keep: int = 1
    disc: disc_lib.DiscriminatorConfig = disc_lib.DiscriminatorConfig()

    def __post_init__(self):
        if self.verify_top < 0 or self.num_keep < 1:
            raise ValueError(f"verify_top must be >= 0 and num_keep >= 1, got {self.verify_top}, {self.num_keep}")


class Selection(NamedTuple):
    """The kept candidates (k = num_keep), best first.  index (k,) int32 into the K candidates;
    grasps (k, 4, 4); score (k,); probability (k,) p(hold) of the discriminator (-1 without
    one); pad_distance (k,) m; approach_angle (k,) rad to D_direct's approach; outcome (k,)
    int32, the check's outcome code (-1: not checked); tier (k,) int32 (module doc; 2 for
    every grasp without verification)."""

    index: jax.Array
    grasps: jax.Array
    score: jax.Array
    probability: jax.Array
    pad_distance: jax.Array
    approach_angle: jax.Array
    outcome: jax.Array
    tier: jax.Array


def contact_distance(cloud: jax.Array, contact_mask: jax.Array) -> jax.Array:
    """(N,) m: each cloud point's distance to the nearest cloud point in ``contact_mask`` (N,)
    bool; 0 everywhere when the mask is empty (the term then ranks nothing)."""
    mask = jnp.asarray(contact_mask, bool)
    d2 = jnp.sum(jnp.square(cloud[:, None, :] - cloud[None, :, :]), -1)  # (N, N)
    d = jnp.sqrt(jnp.min(jnp.where(mask[None, :], d2, jnp.inf), -1))
    return jnp.where(jnp.any(mask), d, 0.0)


def pad_contact_points(poses: jax.Array, cloud: jax.Array, margin=0.002) -> tuple[jax.Array, jax.Array]:
    """Where each pad meets the cloud while closing: (index (K, 2) int32 into the cloud, hit
    (K, 2) bool) for the +x and -x pad of poses (K, 4, 4).  Each pad sweeps its half of the
    gap, from |x| = 0.04 m to the centre, as :func:`hgd_jax.metrics.pad_contact_parts` does, and
    meets the first cloud point there (within the pad's y and z extent, all grown by ``margin``
    m): the one with the largest x for the +x pad, the smallest for the -x pad."""
    rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
    local = jnp.einsum("kji,knj->kni", rot, cloud[None] - trans[:, None, :])  # (K, N, 3)
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    inside = ((jnp.abs(x) <= PAD_OPEN_X + margin) & (jnp.abs(y) <= PAD_HALF_Y + margin)
              & (z >= PAD_Z[0] - margin) & (z <= PAD_Z[1] + margin))  # (K, N)
    on_plus, on_minus = inside & (x >= -margin), inside & (x <= margin)  # each pad sweeps its half
    plus = jnp.argmax(jnp.where(on_plus, x, -jnp.inf), -1)
    minus = jnp.argmin(jnp.where(on_minus, x, jnp.inf), -1)
    hit = jnp.stack([jnp.any(on_plus, -1), jnp.any(on_minus, -1)], -1)
    return jnp.stack([plus, minus], -1).astype(jnp.int32), hit


def pad_contact_distance(poses: jax.Array, cloud: jax.Array, contact_mask: jax.Array, empty=0.1,
                         margin=0.002) -> jax.Array:
    """(K,) m: the larger of the two pads' distances from where they meet the cloud to the
    demonstrated contacts (``empty`` [m] when a pad meets nothing) for poses (K, 4, 4),
    cloud (N, 3), contact_mask (N,)."""
    d = contact_distance(cloud, contact_mask)  # (N,)
    idx, hit = pad_contact_points(poses, cloud, margin)
    return jnp.max(jnp.where(hit, d[idx], empty), -1)


def approach_angle(poses: jax.Array, target_rot: jax.Array) -> jax.Array:
    """(K,) rad between each grasp's approach (+z) and D_direct's (3, 3) z column."""
    z, zt = poses[..., :3, 2], target_rot[:, 2]
    c = jnp.sum(z * zt, -1) / (jnp.linalg.norm(z, axis=-1) * jnp.linalg.norm(zt) + 1e-12)
    return jnp.arccos(jnp.clip(c, -1.0, 1.0))


def clearance_terms(poses: jax.Array, cloud: jax.Array, margin=0.002) -> tuple[jax.Array, jax.Array]:
    """(penetration (K,) m, the deepest cloud point inside the open hand
    (:func:`hgd_jax.diffusion.guidance.penetration`); empty (K,) float, 1 where a closing pad
    meets no cloud point (:func:`pad_contact_points`)) for poses (K, 4, 4), cloud (N, 3)."""
    pen = guidance.penetration(se3.pose_rot(poses), se3.pose_trans(poses), cloud)
    _, hit = pad_contact_points(poses, cloud, margin)
    return pen, (~jnp.all(hit, -1)).astype(poses.dtype)


def clearance_score(poses: jax.Array, cloud: jax.Array, knobs: SelectKnobs | None = None) -> jax.Array:
    """(K,) ``clear_weight * penetration + empty_weight * empty`` (:func:`clearance_terms`) of
    poses (K, 4, 4) on cloud (N, 3), ``knobs`` default :func:`default_knobs`; lower is clearer."""
    knobs = default_knobs() if knobs is None else knobs
    pen, empty = clearance_terms(poses, cloud, knobs.contact_margin)
    return knobs.clear_weight * pen + knobs.empty_weight * empty


def selection_score(loss: jax.Array, knobs: SelectKnobs, logit: jax.Array | None = None,
                    pad_distance: jax.Array | None = None,
                    clearance: jax.Array | None = None) -> jax.Array:
    """(K,) the ranking score (module doc; lower is better); a term whose input is None is off.
    clearance: :func:`clearance_score` (its weights already applied)."""
    s = knobs.loss_weight * loss
    if logit is not None:
        s = s + knobs.disc_weight * jax.nn.softplus(-logit)
    if pad_distance is not None:
        s = s + knobs.contact_weight * pad_distance
    if clearance is not None:
        s = s + clearance
    return s


def rank(score: jax.Array, tier: jax.Array | None = None) -> jax.Array:
    """(K,) int32 candidate order: by tier, then by score (stable: ties keep candidate order)."""
    order = jnp.argsort(score, stable=True)
    if tier is None:
        return order.astype(jnp.int32)
    return order[jnp.argsort(tier[order], stable=True)].astype(jnp.int32)


def verified_tiers(order: jax.Array, outcome_top: jax.Array, compliant: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(tier (K,) int32, outcome (K,) int32 with -1 unchecked) from the score order (K,), the
    check's outcomes of its first m candidates (m,) and the compliance stand-in (K,) bool."""
    k, m = order.shape[0], outcome_top.shape[0]
    outcome = jnp.full((k,), UNCHECKED, jnp.int32).at[order[:m]].set(outcome_top.astype(jnp.int32))
    ok = outcome == SUCCESS
    tier = jnp.where(ok & compliant, 0, jnp.where(ok, 1, jnp.where(outcome == UNCHECKED, 2, 3)))
    return tier.astype(jnp.int32), outcome


def make_selector(config: SelectConfig = SelectConfig(),
                  check: Callable | None = None):
    """Pure ``select(disc_params, cloud, contact_mask, grasps, loss, target_rot, knobs, obj_index)
    -> Selection`` for one object (jit / vmap it over objects).

    disc_params: the discriminator's parameters (ignored without ``config.discriminator``:
    pass None); cloud (N, 3) m; contact_mask (N,) bool, the cloud points the demonstrating
    hand touches (ignored without ``config.pads``); grasps (K, 4, 4) the candidates; loss (K,)
    their guidance loss; target_rot (3, 3) D_direct; knobs :class:`SelectKnobs`; obj_index:
    int, the object's index in ``check`` (ignored without verification).  ``check``:
    ``check(obj_index, poses (m, 4, 4)) -> result with .outcome (m,)``, e.g.
    :func:`hgd_jax.sim.make_check_fn`; required when ``config.verify_top > 0``.
    """
    if config.verify_top and check is None:
        raise ValueError("config.verify_top > 0 needs check (e.g. hgd_jax.sim.make_check_fn(objects))")

    def select(disc_params, cloud, contact_mask, grasps, loss, target_rot, knobs: SelectKnobs, obj_index=0):
        k = grasps.shape[0]
        if config.num_keep > k:
            raise ValueError(f"num_keep {config.num_keep} > {k} candidates")
        logit = disc_lib.apply(disc_params, cloud, grasps, config.disc) if config.discriminator else None
        pad_d = (pad_contact_distance(grasps, cloud, contact_mask, knobs.contact_empty, knobs.contact_margin)
                 if config.pads else jnp.zeros((k,), grasps.dtype))
        clear = clearance_score(grasps, cloud, knobs) if config.clearance else None
        score = selection_score(loss, knobs, logit, pad_d if config.pads else None, clear)
        angle = approach_angle(grasps, target_rot)
        order = rank(score)
        if config.verify_top:
            m = min(config.verify_top, k)
            res = check(jnp.broadcast_to(jnp.asarray(obj_index, jnp.int32), (m,)), grasps[order[:m]])
            compliant = (angle <= knobs.compliant_angle) & (pad_d <= knobs.contact_tolerance)
            tier, outcome = verified_tiers(order, res.outcome, compliant)
            order = rank(score, tier)
        else:
            tier = jnp.full((k,), 2, jnp.int32)
            outcome = jnp.full((k,), UNCHECKED, jnp.int32)
        keep = order[:config.num_keep]
        prob = jax.nn.sigmoid(logit) if logit is not None else -jnp.ones((k,), grasps.dtype)
        return Selection(keep, grasps[keep], score[keep], prob[keep], pad_d[keep], angle[keep], outcome[keep],
                         tier[keep])

    return select


__all__ = ["SelectConfig", "SelectKnobs", "Selection", "approach_angle", "clearance_score", "clearance_terms",
           "contact_distance", "default_knobs", "make_selector", "pad_contact_distance", "pad_contact_points", "rank", "selection_score",
           "verified_tiers"]
