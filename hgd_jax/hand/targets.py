"""Human demonstration -> grasp target (P_region, D_direct) for the guidance loss.

Everything is in the object frame, metres.  ``P_region`` is the mean of the hand-object
contact points (:mod:`hgd_jax.hand.contacts`); when there are none (hand too far or
touching only with the back of the hand) it falls back to the object point nearest the
palm centre (the authors' code's target) and ``source`` says so.

Wrist orientation -> gripper orientation.  ``D_direct = R_root @ HAND_TO_GRIPPER`` where
``R_root = so3_exp(pose[:3])`` is the hand frame in the object frame and the fixed offset
has, as columns in the MANO hand frame (right hand: fingers -x, palm -y, thumb +z):

  gripper x (closing axis)   = finger axis, wrist -> fingers     = (-1, 0, 0)
  gripper y (= z cross x)    = thumb -> little-finger side       = ( 0, 0, -1)
  gripper z (approach)       = palm normal, out of the palm      = ( 0, -1, 0)

so ``HAND_TO_GRIPPER = [[-1, 0, 0], [0, 0, -1], [0, -1, 0]]``.  The gripper approaches the
object the way the palm faces it, and its jaws close along the line along which the thumb
opposes the curled fingers in a wrap / pad grasp (the object is held between the thumb
base and the finger pads across the palm's length), with the finger plane (gripper x-z)
the hand's flexion plane.  The gripper's half-turn symmetry about z makes the sign of x
irrelevant (the guidance takes the min over ``R`` and ``R @ HALF_TURN_Z``).  For a left
MANO model ``finger_axis`` is +x and the same construction is used.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.validation import check_cloud
from hgd_jax.hand.contacts import ContactParams, contacts, default_config, nearest_point
from hgd_jax.hand.mano import HandModel, HandOutput, ManoParams, forward

SOURCE_CONTACTS = 0
SOURCE_FALLBACK = 1

HAND_TO_GRIPPER = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])


class GraspTarget(NamedTuple):
    """point (3,) P_region [m, object frame]; rot (3, 3) D_direct (gripper orientation in
    the object frame); source int32 (0 contacts, 1 fallback: point nearest the palm
    centre); num_contacts int32; contact_mask (N,) bool, the cloud points in contact."""

    point: jax.Array
    rot: jax.Array
    source: jax.Array
    num_contacts: jax.Array
    contact_mask: jax.Array


def hand_to_gripper_offset(palm_normal=(0.0, -1.0, 0.0), finger_axis=(-1.0, 0.0, 0.0)) -> jax.Array:
    """Gripper axes (3, 3) as columns in the hand frame: x = finger axis (made
    perpendicular to the palm normal), y = z cross x, z = palm normal."""
    z = jnp.asarray(palm_normal, jnp.float32)
    z = z / jnp.linalg.norm(z)
    x = jnp.asarray(finger_axis, z.dtype)
    x = x - z * jnp.dot(x, z)
    x = x / jnp.linalg.norm(x)
    return jnp.stack([x, jnp.cross(z, x), z], -1)


def wrist_orientation(hand: HandOutput) -> jax.Array:
    """D_direct (3, 3): the gripper orientation matching the hand's wrist, object frame.

    Equals ``hand.root_rot @ hand_to_gripper_offset(model.palm_normal, model.finger_axis)``.
    """
    return hand_to_gripper_offset(hand.palm_normal, hand.finger_axis).astype(hand.root_rot.dtype)


def posed_hand(hand: HandOutput | ManoParams, model: HandModel | None = None) -> HandOutput:
    """A posed hand from a HandOutput (returned as is) or ManoParams (+ model, default
    built-in hand)."""
    if isinstance(hand, HandOutput):
        return hand
    if isinstance(hand, ManoParams):
        if model is None:
            from hgd_jax.hand.builtin import builtin_hand
            model = builtin_hand()
        return forward(model, hand)
    raise ValueError(f"hand must be HandOutput or ManoParams, got {type(hand).__name__}")


def demo_to_target(hand: HandOutput | ManoParams, cloud: jax.Array, params: ContactParams | None = None,
                   model: HandModel | None = None, cloud_mask: jax.Array | None = None) -> GraspTarget:
    """Grasp target from one demonstration: hand (posed, or ManoParams with ``model``) and
    the object cloud (N, 3), both in the object frame.  Jittable; vmap over batches."""
    check_cloud(cloud)
    h = posed_hand(hand, model)
    params = default_config() if params is None else params
    c = contacts(h, cloud, params, cloud_mask)
    fallback = nearest_point(jnp.asarray(cloud, h.vertices.dtype), h.palm_centre, cloud_mask)
    has = c.count > 0
    point = jnp.where(has, c.centre, fallback)  # (3,)
    source = jnp.where(has, SOURCE_CONTACTS, SOURCE_FALLBACK).astype(jnp.int32)
    return GraspTarget(point, wrist_orientation(h), source, c.count, c.mask)
