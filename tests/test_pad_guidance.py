"""Pad-contact term of the guidance (hgd_jax.diffusion.guidance.pads_off_contacts): the fraction of
cloud points between the closing pads that the hand does not touch.  It must be 0 on the
touched region, 1 off it and in the air, exactly the paper's loss at weight 0, and its
gradient must move a grasp onto the touched region."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import api, gripper
from hgd_jax.diffusion import guidance
from tests.test_collision_guidance import box_cloud

GC = float(gripper.GRASP_CENTER[2])
BAR = [0.015, 0.10, 0.015]  # m half extents: a bar along y that fits between the open fingers


def bar_and_contacts():
    """Bar cloud (N, 3) and the hand's contacts (N,): the +y end (y > 0.05 m) was touched."""
    cloud = box_cloud(BAR, n=4096)
    return cloud, (cloud[:, 1] > 0.05).astype(jnp.float32)


def across_bar(y):
    """Approach +z, jaws closing along x across the bar, grasp centre at (0, y, 0)."""
    return jnp.eye(3), jnp.array([0.0, y, -GC], jnp.float32)


@pytest.mark.parametrize("y, lo, hi", [(0.08, 0.0, 0.02), (-0.05, 0.98, 1.0), (0.0, 0.98, 1.0)])
def test_zero_on_the_touched_part_one_off_it(y, lo, hi):
    cloud, touched = bar_and_contacts()
    v = float(jax.jit(guidance.pads_off_contacts)(*across_bar(y), cloud, touched))
    assert lo <= v <= hi


def test_empty_slab_is_one_with_no_gradient():
    cloud, touched = bar_and_contacts()
    rot, t = across_bar(0.08)
    t_air = t + jnp.array([0.3, 0.0, 0.0])
    f = lambda tt: guidance.pads_off_contacts(rot, tt, cloud, touched)
    assert float(f(t_air)) == pytest.approx(1.0, abs=1e-6)
    assert float(jnp.abs(jax.grad(f)(t_air)).max()) < 1e-6


def test_gradient_descent_moves_the_jaws_onto_the_touched_region():
    cloud, touched = bar_and_contacts()
    rot, t = across_bar(0.035)  # the slab straddles the edge of the touched region
    f = jax.jit(lambda tt: guidance.pads_off_contacts(rot, tt, cloud, touched))
    before = float(f(t))
    step = jax.jit(lambda tt: tt - 1e-3 * jax.grad(f)(tt))
    for _ in range(100):
        t = step(t)
    assert float(t[1]) > 0.05 and float(f(t)) < 0.05 < before
    assert abs(float(t[0])) < 1e-3  # along the bar, not sideways


def test_weight_zero_is_the_papers_loss_and_missing_contacts_is_an_error():
    cloud, touched = bar_and_contacts()
    rot, t = across_bar(0.0)
    kn = guidance.default_knobs()
    tgt = guidance.GraspTarget(jnp.array([0.0, 0.02, 0.0]), rot, touched)
    paper = guidance.constraint_loss(rot, t, tgt, kn)
    np.testing.assert_allclose(guidance.guidance_loss(rot, t, tgt, cloud, kn, collision=False, pads=True), paper)
    kn2 = kn._replace(pad_weight=jnp.float32(2.0))
    off = guidance.pads_off_contacts(rot, t, cloud, touched)
    np.testing.assert_allclose(guidance.guidance_loss(rot, t, tgt, cloud, kn2, collision=False, pads=True),
                               paper + 2.0 * off, rtol=1e-6)
    with pytest.raises(ValueError, match="contacts"):
        guidance.guidance_loss(rot, t, tgt._replace(contacts=None), cloud, kn2, collision=False, pads=True)


def test_api_pads_config_sorts_by_the_pad_term_and_stays_finite():
    """The public call with pads=True runs jitted, carries the hand's contacts in the
    target, and its reported (sorted-by) loss is the paper's loss plus pad_weight times the
    pad term of the returned grasps."""
    import dataclasses
    from hgd_jax.nn import score_network as model
    from hgd_jax.hand import builtin, mano as mano_lib
    from hgd_jax.hand.contacts import contacts
    from tests.test_api import CFG, demo
    params = model.init(jax.random.PRNGKey(0), CFG.model)
    cloud, p = demo(1)
    knobs = api.default_knobs(pad_weight=1.5)
    r = api.sample(params, cloud, p, key=jax.random.PRNGKey(1), num_grasps=6,
                   config=dataclasses.replace(CFG, pads=True, select="best"), knobs=knobs)
    assert np.isfinite(np.asarray(r.grasps)).all()
    touched = contacts(mano_lib.forward(builtin.builtin_hand(), p), jnp.asarray(cloud)).mask
    np.testing.assert_array_equal(np.asarray(r.target.contacts) > 0.5, np.asarray(touched))
    rot, trans = r.grasps[:, :3, :3], r.grasps[:, :3, 3]
    paper = guidance.constraint_loss(rot, trans, r.target, knobs.guidance)
    pad = guidance.pads_off_contacts(rot, trans, jnp.asarray(cloud), r.target.contacts)
    np.testing.assert_allclose(r.loss, paper + 1.5 * pad, rtol=1e-5, atol=1e-6)
    assert np.all(np.diff(np.asarray(r.loss)) >= 0)  # sorted, lowest first
