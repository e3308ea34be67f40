"""Collision term of the guidance: penetration depth of cloud points in the open hand,
exact agreement with the paper's loss at gamma = 0, and that it pushes grasps out."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import gripper, se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model
from hgd_jax.diffusion import langevin as sampler
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.objects.antipodal import hand_contains

GC = float(gripper.GRASP_CENTER[2])


def box_cloud(half, n=1024, seed=0):
    """Points on the surface of an axis-aligned box with half extents `half` (m), centred at 0."""
    rng = np.random.default_rng(seed)
    half = np.asarray(half, float)
    p = rng.uniform(-1, 1, (n, 3)) * half
    ax = rng.integers(0, 3, n)
    p[np.arange(n), ax] = np.sign(rng.uniform(-1, 1, n)) * half[ax]
    return jnp.asarray(p, jnp.float32)


def top_down(depth=0.0):
    """Approach along -z of the object (gripper +z = object -z), grasp centre at (0, 0, -depth)."""
    rot = jnp.asarray(np.diag([1.0, -1.0, -1.0]), jnp.float32)
    return rot, jnp.asarray([0.0, 0.0, GC - depth], jnp.float32)


def test_penetration_zero_for_a_clean_grasp_positive_through_the_object():
    cloud = box_cloud([0.02, 0.02, 0.02])  # fits between the open fingers (0.08 m)
    rot, t = top_down()
    assert float(guidance.penetration(rot, t, cloud)) == 0.0
    assert float(guidance.penetration(rot, t + jnp.array([0.0, 0.0, 1.0]), cloud)) == 0.0  # far off
    deeper = [float(guidance.penetration(*top_down(d), cloud)) for d in (0.03, 0.04, 0.05)]
    assert 0.0 < deeper[0] < deeper[1] < deeper[2]  # the palm sinks into the top face
    side = float(guidance.penetration(rot, t + jnp.array([0.03, 0.0, 0.0]), cloud))
    assert side > 0.0  # a pad inside the box
    assert float(guidance.penetration(rot, t + jnp.array([0.03, 0.0, 0.0]), cloud, margin=-0.02)) < side


@pytest.mark.parametrize("seed", [0, 1])
def test_penetration_positive_exactly_where_the_numpy_box_test_says(seed):
    cloud = box_cloud([0.05, 0.03, 0.08], n=512, seed=seed)
    rng = np.random.default_rng(seed)
    rots = Rotation.random(256, random_state=seed).as_matrix()
    trans = rng.normal(0, 0.08, (256, 3))
    poses = np.asarray(se3.make_pose(jnp.asarray(rots), jnp.asarray(trans)))
    pen = np.asarray(jax.jit(jax.vmap(guidance.penetration, (0, 0, None)))(
        jnp.asarray(rots, jnp.float32), jnp.asarray(trans, jnp.float32), cloud))
    hit = hand_contains(poses, np.asarray(cloud, float))
    assert 0.1 < hit.mean() < 0.9  # both kinds are tested
    np.testing.assert_array_equal(pen > 1e-7, hit)


def test_gamma_zero_is_the_papers_loss_and_gradient():
    cloud = box_cloud([0.02, 0.02, 0.07])
    rot, t = top_down(0.01)
    target = guidance.GraspTarget(jnp.zeros(3), rot)
    gk = guidance.default_knobs()
    assert float(gk.gamma) == 0.0
    f_paper = lambda tt: guidance.constraint_loss(rot, tt, target, gk)
    f_guide = lambda tt: guidance.guidance_loss(rot, tt, target, cloud, gk)
    assert float(f_paper(t)) == float(f_guide(t))
    np.testing.assert_array_equal(jax.grad(f_paper)(t), jax.grad(f_guide)(t))
    gk3 = guidance.default_knobs(gamma=3.0)
    pen = guidance.penetration(rot, t, cloud)
    assert float(pen) > 0
    np.testing.assert_allclose(guidance.guidance_loss(rot, t, target, cloud, gk3), f_paper(t) + 3.0 * pen, rtol=1e-6)
    assert float(jnp.linalg.norm(jax.grad(lambda tt: guidance.guidance_loss(rot, tt, target, cloud, gk3))(t)
                                 - jax.grad(f_paper)(t))) == pytest.approx(3.0, rel=1e-4)  # unit-size gradient


def test_collision_guidance_pulls_the_hand_out_of_the_object():
    """A tall box (14 cm) grasped from the top at its centre: the paper's guidance puts the
    palm 2.3 cm into the top face; with gamma (30 /m) > beta (10 /m) the same chains end
    (almost) clear of it, trading ~2 cm of region distance for it."""
    cfg = model.small_config()
    params = model.init(jax.random.PRNGKey(0), cfg)  # fresh model: the score is exactly zero
    cloud = box_cloud([0.02, 0.02, 0.07])
    rot, _ = top_down()
    target = guidance.GraspTarget(jnp.zeros(3), rot)
    run = jax.jit(sampling.make_grasp_sampler(cfg, sampler.SamplerConfig(), 16, collision=True))  # paper schedule
    key = jax.random.PRNGKey(4)
    pens = {}
    for gamma in (0.0, 30.0):
        poses = run(params, cloud, key, sampler.default_knobs(), target, guidance.default_knobs(gamma=gamma),
                    jnp.eye(4))
        assert bool(jnp.all(jnp.isfinite(poses)))
        pens[gamma] = np.asarray(guidance.penetration(poses[:, :3, :3], poses[:, :3, 3], cloud))
        vals = guidance.constraint_values(poses, target)
        # still the demonstrated orientation (tau_direct 0.35 rad); leaving the box, the collision
        # term tilts a chain past it now and then (0.46-0.51 rad in 1 of 16 chains on some keys)
        assert float(jnp.median(vals["angle"])) < 0.4
        assert float(jnp.max(vals["angle"])) < (0.5 if gamma == 0.0 else 0.6)
        assert float(jnp.median(vals["region_distance"])) < 0.04  # and near the demonstrated point
    assert np.median(pens[0.0]) > 0.015  # the palm 2.3 cm deep in the top face
    assert np.median(pens[30.0]) < 0.1 * np.median(pens[0.0])


def test_without_the_collision_switch_gamma_is_ignored():
    cfg = model.small_config()
    params = model.init(jax.random.PRNGKey(0), cfg)
    cloud = box_cloud([0.02, 0.02, 0.07], n=256)
    rot, _ = top_down()
    target = guidance.GraspTarget(jnp.zeros(3), rot)
    run = jax.jit(sampling.make_grasp_sampler(cfg, sampler.small_sampler_config(), 4))  # the paper's guidance
    a = run(params, cloud, jax.random.PRNGKey(1), sampler.default_knobs(), target, guidance.default_knobs(), jnp.eye(4))
    b = run(params, cloud, jax.random.PRNGKey(1), sampler.default_knobs(), target,
            guidance.default_knobs(gamma=30.0), jnp.eye(4))
    np.testing.assert_array_equal(a, b)
