"""DemoGrasp baseline: thumb/index contact midpoint, wrist orientation, no sampling."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import gripper, se3
from hgd_jax.baselines import demograsp
from hgd_jax.baselines.demograsp import SOURCE_CONTACTS, SOURCE_FINGERTIPS, demograsp_detail
from hgd_jax.hand import builtin, mano
from hgd_jax.hand.mano import forward, mano_params
from hgd_jax.hand.targets import wrist_orientation

_detail = jax.jit(demograsp_detail)


@pytest.fixture(scope="module")
def model():
    return builtin.builtin_hand()


def _pad_cluster(out, joint, offset=0.002):
    """Points 2 mm outside the palm-side vertices of the distal half of ``joint``'s bone."""
    s = builtin.segment_slices()[joint]
    v, n, pm = (np.asarray(x)[s] for x in (out.vertices, out.normals, out.palm_mask))
    base = np.asarray(out.joints)[{15: 3, 3: 7}[joint]]  # the distal bone's joint (21 order)
    tip = np.asarray(out.joints)[{15: 4, 3: 8}[joint]]
    d = (tip - base) / np.linalg.norm(tip - base)
    keep = pm & ((v - base) @ d > 0.4 * np.linalg.norm(tip - base))
    return v[keep] + offset * n[keep]


@pytest.mark.parametrize("seed", [0, 1])
def test_grasp_centre_at_midpoint_of_thumb_and_index_contacts(model, seed):
    pose = np.zeros(48)
    pose[:3] = Rotation.random(random_state=seed).as_rotvec()
    pose[3 * 13: 3 * 16] = [0.2, -0.3, -0.2, 0, 0, -0.3, 0, 0, -0.3]  # some thumb motion
    p = mano_params(pose=pose, trans=[0.05, -0.02, 0.1])
    out = forward(model, p)
    thumb, index = _pad_cluster(out, 15), _pad_cluster(out, 3)
    far = thumb.mean(0) + np.random.default_rng(seed).normal(0, 0.01, (40, 3)) + 0.2  # not touched
    cloud = np.concatenate([thumb, index, far]).astype(np.float32)
    r = _detail(cloud, p, model)
    assert int(r.source) == SOURCE_CONTACTS
    assert int(r.num_thumb) == len(thumb) and int(r.num_index) == len(index)
    expect = 0.5 * (thumb.mean(0) + index.mean(0))
    np.testing.assert_allclose(r.point, expect, atol=1e-5)
    np.testing.assert_allclose(gripper.grasp_center(r.pose), expect, atol=1e-5)
    np.testing.assert_allclose(r.pose[:3, :3], wrist_orientation(out), atol=1e-6)
    assert bool(se3.is_rigid(r.pose))
    np.testing.assert_allclose(demograsp(cloud, out), r.pose, atol=1e-6)  # HandOutput works too


def test_without_finger_contacts_uses_fingertip_midpoint(model):
    p = mano_params(pose=np.zeros(48))
    out = forward(model, p)
    g = np.linspace(-0.01, 0.01, 5)
    X, Z = np.meshgrid(g, g)
    cloud = np.stack([X.ravel() - builtin._PALM_CENTRE[0], np.full(X.size, 0.001 - builtin._PALM_HALF[1]),
                      Z.ravel() + builtin._PALM_CENTRE[2]], 1).astype(np.float32)
    r = _detail(cloud, p, model)  # the palm touches, thumb and index do not
    assert int(r.source) == SOURCE_FINGERTIPS and int(r.num_thumb) == 0
    j = np.asarray(out.joints)
    tips = 0.5 * (j[mano.TIP21["thumb"]] + j[mano.TIP21["index"]])
    np.testing.assert_allclose(gripper.grasp_center(r.pose), tips, atol=1e-6)
    np.testing.assert_allclose(r.pose[:3, 2], [0, -1, 0], atol=1e-6)  # approach = palm normal


def test_vmap_matches_loop_and_bad_inputs(model):
    rng = np.random.default_rng(3)
    ps = [mano_params(pose=np.concatenate([Rotation.random(random_state=i).as_rotvec(), rng.normal(0, 0.2, 45)]),
                      trans=rng.normal(0, 0.05, 3)) for i in range(3)]
    clouds = rng.normal(0, 0.05, (3, 64, 3)).astype(np.float32)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *ps)
    poses = jax.jit(jax.vmap(lambda c, p: demograsp(c, p, model)))(clouds, batch)
    for i in range(3):
        np.testing.assert_allclose(poses[i], _detail(clouds[i], ps[i], model).pose, atol=1e-5)
    with pytest.raises(ValueError):
        demograsp(clouds[0][:4], ps[0], model)
    with pytest.raises(ValueError):
        demograsp(clouds[0], np.zeros(48), model)
