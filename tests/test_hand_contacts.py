"""Contacts, P_region fallback and the wrist -> gripper orientation D_direct."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import se3
from hgd_jax.hand import builtin, mano
from hgd_jax.hand.contacts import ContactParams, contacts
from hgd_jax.hand.mano import forward, mano_params
from hgd_jax.hand.targets import (HAND_TO_GRIPPER, SOURCE_CONTACTS, SOURCE_FALLBACK, demo_to_target,
                                  wrist_orientation)

PALM_Y = -builtin._PALM_HALF[1]  # palmar face of the built-in palm in the rest pose (y)
CX, CZ = -builtin._PALM_CENTRE[0], builtin._PALM_CENTRE[2]  # palm centre (x, z)
HALF = 0.01  # half size of the box's top face (m)

_target = jax.jit(demo_to_target)
_contacts = jax.jit(contacts)


@pytest.fixture(scope="module")
def model():
    return builtin.builtin_hand()


@pytest.fixture(scope="module")
def flat(model):
    return forward(model, mano_params(pose=np.zeros(48)))


def box_cloud(top_y, band=0.008, depth=0.03, below=True):
    """Box of top face 2 cm x 2 cm centred under the palm; its side faces are sampled only
    further than ``band`` from the touching face.  Returns (points, is_touching_face)."""
    g = np.linspace(-HALF, HALF, 7)
    X, Z = np.meshgrid(g, g)
    face = np.stack([X.ravel() + CX, np.full(X.size, top_y), Z.ravel() + CZ], 1)
    sgn = -1.0 if below else 1.0
    other = face + np.array([0, sgn * depth, 0])
    ys = top_y + sgn * np.linspace(band, depth, 5)[:-1]
    sides = []
    for y in ys:
        for t in g:
            sides += [(CX - HALF, y, CZ + t), (CX + HALF, y, CZ + t), (CX + t, y, CZ - HALF), (CX + t, y, CZ + HALF)]
    pts = np.concatenate([face, other, np.array(sides)])
    is_face = np.zeros(len(pts), bool)
    is_face[: len(face)] = True
    return pts.astype(np.float32), is_face


def test_box_touching_palm_5mm_rule_contacts_exactly_that_face(flat):
    cloud, is_face = box_cloud(PALM_Y + 0.001)
    c = _contacts(flat, cloud, ContactParams(contact_dist=0.0, touch_dist=0.005))
    np.testing.assert_array_equal(np.asarray(c.mask), is_face)
    np.testing.assert_allclose(c.centre, [CX, PALM_Y + 0.001, CZ], atol=1e-6)
    assert np.all(np.asarray(c.part)[is_face] == 0)  # touched by the palm


def test_box_touching_palm_default_rule(flat):
    cloud, is_face = box_cloud(PALM_Y + 0.001)
    t = _target(flat, cloud)
    c = _contacts(flat, cloud)
    mask = np.asarray(c.mask)
    assert mask[is_face].all()
    assert np.all(cloud[mask, 1] >= PALM_Y + 0.001 - 0.021)  # within 20 mm along the palm normal
    assert int(t.source) == SOURCE_CONTACTS and int(t.num_contacts) == mask.sum()
    np.testing.assert_array_equal(np.asarray(t.contact_mask), mask)
    np.testing.assert_allclose(np.asarray(t.point)[[0, 2]], [CX, CZ], atol=2e-3)
    np.testing.assert_allclose(t.point, cloud[mask].mean(0), atol=1e-6)


@pytest.mark.parametrize("case", ["back_of_hand", "far_away", "masked_out"])
def test_no_contacts_falls_back_to_point_nearest_palm_centre(flat, case):
    mask = None
    if case == "back_of_hand":  # touching the dorsal side: palm-side vertices only count
        cloud, _ = box_cloud(-PALM_Y - 0.001, below=False)
    elif case == "far_away":
        cloud, _ = box_cloud(PALM_Y - 0.15)
    else:
        cloud, is_face = box_cloud(PALM_Y + 0.001)
        mask = ~is_face
    params = ContactParams(contact_dist=0.0, touch_dist=0.005) if case == "masked_out" else ContactParams()
    t = _target(flat, cloud, params, None, mask)
    assert int(t.source) == SOURCE_FALLBACK and int(t.num_contacts) == 0
    valid = np.ones(len(cloud), bool) if mask is None else mask
    palm_c = np.asarray(flat.joints)[[0, 5, 9, 17, 13]].mean(0)  # wrist + MCPs (21 order)
    np.testing.assert_allclose(flat.palm_centre, palm_c, atol=1e-7)
    d = np.linalg.norm(cloud - palm_c, axis=1)
    d[~valid] = np.inf
    np.testing.assert_allclose(t.point, cloud[np.argmin(d)], atol=1e-7)


def _palm_normal_measured(out):
    """Mean outward normal of the palm-side vertices of the palm surface (joint 0)."""
    s = builtin.segment_slices()[0]
    n = np.asarray(out.normals)[s][np.asarray(out.palm_mask)[s]].mean(0)
    return n / np.linalg.norm(n)


@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_offset_maps_palm_normal_to_approach_and_fingers_to_closing_axis(model, seed):
    root = np.zeros(3) if seed is None else Rotation.random(random_state=seed).as_rotvec()
    out = forward(model, mano_params(pose=np.concatenate([root, np.zeros(45)]), trans=[0.1, 0.0, -0.2]))
    D = np.asarray(wrist_orientation(out))
    assert bool(se3.is_rigid(se3.make_pose(jnp.asarray(D), jnp.zeros(3))))
    R = Rotation.from_rotvec(root).as_matrix()
    np.testing.assert_allclose(D, R @ HAND_TO_GRIPPER, atol=1e-5)
    if seed is None:  # canonical palm-down hand (y up): approach straight down
        np.testing.assert_allclose(D[:, 2], [0, -1, 0], atol=1e-6)
    assert D[:, 2] @ _palm_normal_measured(out) > np.cos(np.deg2rad(5))
    j = np.asarray(out.joints)
    fingers = j[9] - j[0]  # wrist -> middle MCP
    assert abs(D[:, 0] @ fingers / np.linalg.norm(fingers)) > 0.99


def test_target_is_equivariant_and_vmap_matches_loop(model):
    base, _ = box_cloud(PALM_Y + 0.001)
    hands, clouds = [], []
    for seed in range(3):
        R = Rotation.random(random_state=seed)
        t = np.random.default_rng(seed).normal(0, 0.1, 3)
        hands.append(mano_params(pose=np.concatenate([R.as_rotvec(), np.zeros(45)]), trans=t))
        clouds.append((base @ R.as_matrix().T + t).astype(np.float32))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *hands)
    f = jax.jit(jax.vmap(lambda p, c: demo_to_target(p, c, model=model)))
    out = f(batch, jnp.stack(clouds))
    chex.assert_shape([out.point, out.rot, out.source], [(3, 3), (3, 3, 3), (3,)])
    ref = _target(forward(model, mano_params(pose=np.zeros(48))), base)
    for i, (p, c) in enumerate(zip(hands, clouds)):
        one = _target(forward(model, p), c)
        np.testing.assert_allclose(out.point[i], one.point, atol=1e-6)
        np.testing.assert_allclose(out.rot[i], one.rot, atol=1e-6)
        assert int(out.source[i]) == int(one.source) == SOURCE_CONTACTS
        R = Rotation.from_rotvec(np.asarray(p.pose[:3])).as_matrix()
        np.testing.assert_allclose(one.point, R @ np.asarray(ref.point) + np.asarray(p.trans), atol=2e-4)
        np.testing.assert_allclose(one.rot, R @ np.asarray(ref.rot), atol=1e-5)


def test_bad_inputs_raise(flat):
    good, _ = box_cloud(PALM_Y)
    bad_clouds = [good[:, :2], good[:0], good[:5], np.where(np.arange(len(good))[:, None] == 3, np.nan, good),
                  np.zeros_like(good)]
    for c in bad_clouds:
        with pytest.raises(ValueError):
            demo_to_target(flat, c)
    with pytest.raises(ValueError):
        demo_to_target({"pose": np.zeros(48)}, good)
    with pytest.raises(ValueError):
        contacts(flat, good, None, np.ones(3, bool))
