"""Hand-object contacts and the contact region P_region (object frame, metres).

Rule (per object point, after CPF / OakInk): find the nearest *palm-side* hand vertex;
the point is in contact if

  * it is within ``touch_dist`` (default 5 mm) of that vertex in any direction (touching
    or penetrating: the simple "within 5 mm" rule), or
  * it is within ``contact_dist`` (default 20 mm) and the direction vertex -> point lies
    within ``max_angle`` (default 30 deg) of the vertex's outward normal (CPF's rule).

``touch_dist = 0`` gives CPF's rule alone, ``contact_dist = 0`` the 5 mm rule alone.
Only palm-side vertices count (palm, palmar finger surfaces, thumb pad), so an object
touching the back of the hand has no contacts.  Everything has fixed sizes (masks, no
boolean indexing), so the functions jit and vmap; thresholds are traced.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.validation import check_cloud, shape_of
from hgd_jax.hand.mano import HandOutput


class ContactParams(NamedTuple):
    """Contact thresholds (traced): contact_dist [m], max_angle [rad], touch_dist [m]."""

    contact_dist: float = 0.02
    max_angle: float = float(np.deg2rad(30.0))
    touch_dist: float = 0.005


def default_config() -> ContactParams:
    """Defaults: 20 mm within 30 deg of the vertex normal, or 5 mm in any direction."""
    return ContactParams()


class Contacts(NamedTuple):
    """Per object point (N,): mask (bool, in contact), dist [m] to the nearest palm-side
    vertex, vertex (int32, its index), part (int32, the joint 0..15 moving it); count
    (int32, number of contacts); centre (3,) mean contact point (zeros when count == 0)."""

    mask: jax.Array
    dist: jax.Array
    vertex: jax.Array
    part: jax.Array
    count: jax.Array
    centre: jax.Array


def _check_hand(hand):
    if not isinstance(hand, HandOutput):
        raise ValueError(f"expected a HandOutput (hgd_jax.hand.forward), got {type(hand).__name__}")
    v = shape_of(hand.vertices)
    if len(v) != 2 or v[1] != 3 or shape_of(hand.normals) != v or shape_of(hand.palm_mask) != v[:1]:
        raise ValueError(f"hand vertices / normals / palm_mask must be (V, 3) / (V, 3) / (V,), got "
                         f"{v} / {shape_of(hand.normals)} / {shape_of(hand.palm_mask)}")


def _cloud_mask(cloud, cloud_mask):
    n = shape_of(cloud)[0]
    if cloud_mask is None:
        return jnp.ones((n,), bool)
    if shape_of(cloud_mask) != (n,):
        raise ValueError(f"cloud_mask must have shape ({n},), got {shape_of(cloud_mask)}")
    return jnp.asarray(cloud_mask, bool)


def contacts(hand: HandOutput, cloud: jax.Array, params: ContactParams | None = None,
             cloud_mask: jax.Array | None = None) -> Contacts:
    """Contacts between a posed hand and an object cloud (N, 3), same frame, metres.

    ``cloud_mask`` (N,) marks valid points of a padded cloud (default: all valid).
    """
    _check_hand(hand)
    check_cloud(cloud)
    params = default_config() if params is None else params
    valid = _cloud_mask(cloud, cloud_mask)
    cloud = jnp.asarray(cloud, hand.vertices.dtype)
    v, n = hand.vertices, hand.normals
    d2 = (jnp.sum(cloud**2, -1)[:, None] - 2.0 * cloud @ v.T
          + jnp.sum(v**2, -1)[None, :])  # (N, V)
    d2 = jnp.where(hand.palm_mask[None, :], d2, jnp.inf)
    idx = jnp.argmin(d2, axis=1)  # (N,)
    diff = cloud - v[idx]  # (N, 3) exact, not from the expanded form
    dist = jnp.linalg.norm(diff, axis=-1)  # (N,)
    cosang = jnp.sum(diff * n[idx], -1) / jnp.maximum(dist, 1e-12)  # (N,)
    near = dist < params.touch_dist
    along_normal = (dist < params.contact_dist) & (cosang > jnp.cos(params.max_angle))
    mask = (near | along_normal) & valid & jnp.any(hand.palm_mask)
    count = jnp.sum(mask).astype(jnp.int32)
    centre = jnp.sum(jnp.where(mask[:, None], cloud, 0.0), 0) / jnp.maximum(count, 1)  # (3,)
    return Contacts(mask, dist, idx.astype(jnp.int32), hand.part[idx], count, centre)


def nearest_point(cloud: jax.Array, query: jax.Array, cloud_mask: jax.Array | None = None) -> jax.Array:
    """The cloud point (3,) nearest to ``query`` (3,), among valid points."""
    valid = _cloud_mask(cloud, cloud_mask)
    d2 = jnp.sum((jnp.asarray(cloud) - query) ** 2, -1)  # (N,)
    return jnp.asarray(cloud)[jnp.argmin(jnp.where(valid, d2, jnp.inf))]


def masked_mean(points: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean (3,) of ``points`` (N, 3) where ``mask`` (N,) holds, and the count (int32)."""
    count = jnp.sum(mask).astype(jnp.int32)
    mean = jnp.sum(jnp.where(mask[:, None], points, 0.0), 0) / jnp.maximum(count, 1)
    return mean, count
