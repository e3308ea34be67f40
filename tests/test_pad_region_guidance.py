"""Pad-region and pad-gap terms of the guidance (hgd_jax.diffusion.guidance.pads_off_region,
pad_gap): how far from P_region the cloud points lie that each closing pad meets first, and
the gap between those points.  On a handle that ends in a wide body the region term must be
large when the jaws close along the handle (one pad meets the body), near 0 when they close
across it; the gap must be the handle's width across it and near the open 8 cm along it;
both gradients must turn the closing axis across the handle, and at weight 0 the guidance
must be the paper's loss exactly."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import gripper
from hgd_jax.diffusion import guidance
from tests.test_collision_guidance import box_cloud

GC = float(gripper.GRASP_CENTER[2])
P_REGION = jnp.array([-0.03, 0.0, 0.01], jnp.float32)  # on the handle's top face, m


@pytest.fixture(scope="module")
def pan():
    """A handle along x (2 cm square, x -0.09..0.01 m) ending in a wide body (x 0.01..0.11 m)."""
    handle = np.asarray(box_cloud([0.05, 0.01, 0.01], n=1500, seed=1)) + np.array([-0.04, 0.0, 0.0])
    body = np.asarray(box_cloud([0.05, 0.05, 0.02], n=2500, seed=2)) + np.array([0.06, 0.0, 0.0])
    return jnp.asarray(np.concatenate([handle, body]), jnp.float32)


def top_down(roll, centre=P_REGION):
    """Approach along object -z, closing axis at angle `roll` from object x, grasp centre at `centre`."""
    c, s = jnp.cos(roll), jnp.sin(roll)
    x = jnp.stack([c, s, jnp.zeros_like(c)])
    z = jnp.array([0.0, 0.0, -1.0])
    rot = jnp.stack([x, jnp.cross(z, x), z], -1)
    return rot, centre - GC * rot[:, 2]


def term(cloud, roll, centre=P_REGION):
    return guidance.pads_off_region(*top_down(roll, centre), cloud, P_REGION)


def test_along_the_handle_is_penalised_across_it_is_not(pan):
    along = float(jax.jit(term)(pan, 0.0))
    across = float(jax.jit(term)(pan, np.pi / 2))
    assert along > 0.01  # the +x pad meets the body ~4 cm from P_region, the -x pad the handle ~4 cm away
    assert across < 1e-3
    rot, t = top_down(0.0)
    w = guidance.pad_first_points(rot, t, pan)
    np.testing.assert_allclose(np.asarray(w.sum(-1)), 1.0, atol=1e-5)
    first_plus = np.asarray(pan)[int(jnp.argmax(w[0]))]
    assert 0.005 < first_plus[0] < 0.015  # the point nearest the open +x pad, not beyond it


def test_half_turn_swaps_the_pads_and_keeps_the_value(pan):
    rot, t = top_down(0.4)
    flip = jnp.asarray(gripper.HALF_TURN_Z, jnp.float32)
    a = guidance.pads_off_region(rot, t, pan, P_REGION)
    b = guidance.pads_off_region(rot @ flip, t, pan, P_REGION)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-5)
    w, wf = guidance.pad_first_points(rot, t, pan), guidance.pad_first_points(rot @ flip, t, pan)
    np.testing.assert_allclose(np.asarray(w[0]), np.asarray(wf[1]), atol=1e-6)


def test_gradient_turns_the_closing_axis_across_the_handle(pan):
    f = jax.jit(lambda r: term(pan, r))
    step = jax.jit(lambda r: r - 50.0 * jax.grad(f)(r))
    roll = jnp.float32(0.3)  # 17 deg off the handle's axis: the +x pad still meets the body
    before = float(f(roll))
    for _ in range(100):
        roll = step(roll)
    assert float(roll) > 0.65  # turned towards across the handle (pi / 2), not back along it
    assert float(f(roll)) < 0.1 * before


def test_empty_slab_is_zero_with_a_finite_zero_gradient(pan):
    air = P_REGION + jnp.array([0.0, 0.4, 0.0])
    g = jax.grad(lambda c: term(pan, 0.3, c))(air)
    assert float(term(pan, 0.3, air)) == 0.0
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g).max()) == 0.0


def test_weight_zero_is_the_papers_loss_and_the_term_adds_linearly_under_vmap(pan):
    kn = guidance.default_knobs()
    assert float(kn.pad_region_weight) == 0.0
    rolls = jnp.linspace(0.0, np.pi, 5)
    rot, t = jax.vmap(top_down)(rolls)
    tgt = guidance.GraspTarget(P_REGION, rot[0], jnp.zeros(pan.shape[0]))
    loss = jax.jit(lambda r, tt, k: guidance.guidance_loss(r, tt, tgt, pan, k, collision=False, pads=True))
    paper = guidance.constraint_loss(rot, t, tgt, kn)
    np.testing.assert_array_equal(np.asarray(loss(rot, t, kn)), np.asarray(paper))
    kn2 = kn._replace(pad_region_weight=jnp.float32(10.0))
    one = np.stack([float(guidance.pads_off_region(rot[i], t[i], pan, P_REGION)) for i in range(5)])
    np.testing.assert_allclose(np.asarray(loss(rot, t, kn2)), np.asarray(paper) + 10.0 * one, rtol=1e-5, atol=1e-7)
    assert one[0] > 0.01 and one[2] < 1e-3  # along (0, pi) penalised, across (pi / 2) not


def gap(cloud, roll, centre=P_REGION):
    return guidance.pad_gap(*top_down(roll, centre), cloud)


def test_gap_is_the_handles_width_across_it_and_open_along_it(pan):
    across = float(jax.jit(gap)(pan, np.pi / 2))
    along = float(jax.jit(gap)(pan, 0.0))
    assert 0.015 < across < 0.021  # the handle is 2 cm wide; the soft first points sit just inside
    assert along > 0.07  # the pads meet the cloud almost where they open (|x| = 4 cm)
    np.testing.assert_allclose(float(gap(pan, 0.0, P_REGION + jnp.array([0.0, 0.4, 0.0]))), 0.08, atol=1e-6)


def test_gap_gradient_turns_the_closing_axis_across_the_handle(pan):
    f = jax.jit(lambda r: gap(pan, r))
    step = jax.jit(lambda r: r - 10.0 * jax.grad(f)(r))
    roll = jnp.float32(0.3)
    for _ in range(100):
        roll = step(roll)
    assert abs(float(roll) - np.pi / 2) < 0.2
    kn = guidance.default_knobs()._replace(pad_gap_weight=jnp.float32(3.0))
    rot, t = top_down(0.3)
    tgt = guidance.GraspTarget(P_REGION, rot, jnp.zeros(pan.shape[0]))
    paper = guidance.constraint_loss(rot, t, tgt, kn)
    np.testing.assert_allclose(float(guidance.guidance_loss(rot, t, tgt, pan, kn, collision=False, pads=True)),
                               float(paper + 3.0 * gap(pan, 0.3)), rtol=1e-5)


def test_target_ceiling_helpers_keep_the_approach_and_find_the_thin_roll():
    from experiments import target_ceiling as tc
    rot = np.asarray(top_down(0.0)[0], float)
    r = tc.rolled(rot, np.pi / 3)
    np.testing.assert_allclose(r[:, 2], rot[:, 2], atol=1e-12)
    np.testing.assert_allclose(r[:, 0] @ rot[:, 0], 0.5, atol=1e-12)
    pose = tc.hand_pose(r, np.asarray(P_REGION, float))
    np.testing.assert_allclose(pose[:3, 3] + GC * pose[:3, 2], np.asarray(P_REGION), atol=1e-12)
    bar = np.asarray(box_cloud([0.06, 0.01, 0.01], n=2000, seed=3))  # long along x: thin across it (y)
    assert tc.thin_roll(bar, np.zeros(3), rot) == pytest.approx(np.pi / 2)
