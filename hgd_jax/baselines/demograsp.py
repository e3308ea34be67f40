"""DemoGrasp baseline: rule-based conversion of a human grasp into one gripper pose.

No sampling.  The grasp point is the midpoint of the centres of the thumb contacts and
the index-finger contacts (contacts as in :mod:`hgd_jax.hand.contacts`, attributed to the
finger of the nearest palm-side hand vertex); when the thumb or the index finger has no
contact, the midpoint of the thumb and index fingertips.  The orientation is the wrist
orientation D_direct (:func:`hgd_jax.hand.targets.wrist_orientation`).  The returned pose
(4, 4) (gripper frame -> object frame, metres) puts the grasp centre, 0.1034 m along the
approach axis, on the grasp point.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hgd_jax import gripper, se3
from hgd_jax.validation import check_cloud
from hgd_jax.hand.contacts import ContactParams, contacts, default_config, masked_mean
from hgd_jax.hand.mano import INDEX_JOINTS, THUMB_JOINTS, TIP21, HandModel, HandOutput, ManoParams
from hgd_jax.hand.targets import posed_hand, wrist_orientation

SOURCE_CONTACTS = 0  # thumb and index contacts
SOURCE_FINGERTIPS = 1  # fingertip midpoint


class DemoGraspResult(NamedTuple):
    """pose (4, 4) gripper -> object frame; point (3,) grasp point [m]; source int32
    (0 thumb + index contacts, 1 fingertip midpoint); num_thumb, num_index int32."""

    pose: jax.Array
    point: jax.Array
    source: jax.Array
    num_thumb: jax.Array
    num_index: jax.Array


def demograsp_detail(cloud: jax.Array, mano: HandOutput | ManoParams, model: HandModel | None = None,
                     params: ContactParams | None = None, cloud_mask: jax.Array | None = None) -> DemoGraspResult:
    """DemoGrasp with diagnostics; ``mano`` is a posed hand or ManoParams (+ ``model``,
    default the built-in hand), in the object frame of ``cloud`` (N, 3)."""
    check_cloud(cloud)
    h = posed_hand(mano, model)
    c = contacts(h, cloud, default_config() if params is None else params, cloud_mask)
    pts = jnp.asarray(cloud, h.vertices.dtype)
    thumb = c.mask & jnp.isin(c.part, jnp.asarray(THUMB_JOINTS))
    index = c.mask & jnp.isin(c.part, jnp.asarray(INDEX_JOINTS))
    thumb_c, n_t = masked_mean(pts, thumb)
    index_c, n_i = masked_mean(pts, index)
    tips = 0.5 * (h.joints[TIP21["thumb"]] + h.joints[TIP21["index"]])  # (3,)
    both = (n_t > 0) & (n_i > 0)
    point = jnp.where(both, 0.5 * (thumb_c + index_c), tips)  # (3,)
    rot = wrist_orientation(h)  # (3, 3)
    t = point - gripper.GRASP_CENTER[2] * rot[:, 2]
    pose = se3.make_pose(rot, t)  # (4, 4)
    source = jnp.where(both, SOURCE_CONTACTS, SOURCE_FINGERTIPS).astype(jnp.int32)
    return DemoGraspResult(pose, point, source, n_t, n_i)


def demograsp(cloud: jax.Array, mano: HandOutput | ManoParams, model: HandModel | None = None,
              params: ContactParams | None = None, cloud_mask: jax.Array | None = None) -> jax.Array:
    """The DemoGrasp gripper pose (4, 4) for one demonstration (see module doc)."""
    return demograsp_detail(cloud, mano, model, params, cloud_mask).pose
