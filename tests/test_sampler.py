"""Langevin sampler: guidance alone reaches the target, determinism, no retrace, vmap, init modes."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model
from hgd_jax.diffusion import langevin as sampler
from hgd_jax.diffusion import grasp_sampler as sampling

CFG = model.small_config()
FULL = sampler.SamplerConfig()  # the paper's 70 x 2 + 50 schedule


def _cloud(seed=0, n=64):
    x = jax.random.exponential(jax.random.PRNGKey(seed), (n, 3)) * 0.03
    return x - x.mean(0) + jnp.array([0.1, -0.05, 0.02])


def _target(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(100 + seed))
    return guidance.GraspTarget(_cloud()[0] + 0.01 * jax.random.normal(k1, (3,)),
                                se3.random_rotation(k2))


def _guided_zero_score(cfg, num, init="prior"):
    """Guidance alone: the learned score replaced by the flat prior's zero score."""
    langevin = sampler.make_langevin_sampler(cfg)

    def fn(cloud, key, knobs, target, gknobs, init_pose=None):
        norm = diffusion.normalize_cloud(cloud, 8.0)
        loss = lambda r, t: guidance.constraint_loss(r, diffusion.from_network(t, norm), target, gknobs)
        score = sampler.guided_score(sampler.zero_score, loss, knobs.guidance_scale)
        key, k0 = jax.random.split(key)
        rot0, tr0 = sampler.prior_init(k0, num)
        rot, tr = langevin(score, rot0, tr0, key, knobs)
        return se3.make_pose(rot, diffusion.from_network(tr, norm))

    return jax.jit(fn)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_guidance_alone_pulls_grasps_into_region_and_orientation(seed):
    target, gk = _target(seed), guidance.default_knobs()
    run = _guided_zero_score(FULL, 32)
    poses = run(_cloud(), jax.random.PRNGKey(seed), sampler.default_knobs(), target, gk)
    chex.assert_shape(poses, (32, 4, 4))
    chex.assert_tree_all_finite(poses)
    v = guidance.constraint_values(poses, target)
    # from random starts (tens of cm and up to pi away) into the tolerance band
    assert float(v["region_distance"].max()) < float(gk.tau_region) + 2e-3
    assert float(v["angle"].max()) < float(gk.tau_direct) + 0.02
    # and without guidance the same chains stay spread out
    free = run(_cloud(), jax.random.PRNGKey(seed), sampler.default_knobs(guidance_scale=0.0), target, gk)
    vf = guidance.constraint_values(free, target)
    assert float(jnp.median(vf["region_distance"])) > 0.05
    assert float(jnp.median(vf["angle"])) > 1.0


def test_guidance_uses_the_grasp_centre_not_the_hand_base():
    target = _target(0)
    run = _guided_zero_score(FULL, 8)
    gk = guidance.default_knobs(tau_region=0.0)
    poses = run(_cloud(), jax.random.PRNGKey(3), sampler.default_knobs(), target, gk)
    centre = poses[:, :3, 3] + 0.1034 * poses[:, :3, 2]
    assert float(jnp.max(jnp.linalg.norm(centre - target.point, axis=-1))) < 3e-3
    assert float(jnp.min(jnp.linalg.norm(poses[:, :3, 3] - target.point, axis=-1))) > 0.09


def test_symmetric_angle_ignores_the_half_turn():
    r = se3.random_rotation(jax.random.PRNGKey(0), (10,))
    d = se3.random_rotation(jax.random.PRNGKey(1), (10,))
    flip = jnp.diag(jnp.array([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(guidance.symmetric_angle(r @ flip, d), guidance.symmetric_angle(r, d), atol=1e-5)
    assert bool(jnp.all(guidance.symmetric_angle(r, d) <= se3.geodesic_distance(r, d) + 1e-6))
    np.testing.assert_allclose(guidance.symmetric_angle(d @ flip, d), 0.0, atol=1e-3)


def test_same_key_same_result_and_keys_matter():
    p = model.init(jax.random.PRNGKey(0), CFG)
    sc = sampler.small_sampler_config()
    kw = dict(model_cfg=CFG, sampler_cfg=sc, num_grasps=4, target=_target(0))
    a = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(5), **kw)
    b = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(5), **kw)
    c = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(6), **kw)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.max(jnp.abs(a - c))) > 1e-3
    # the chains of one call are independent draws, not copies
    assert float(jnp.max(jnp.abs(a[0] - a[1]))) > 1e-3


def test_changing_traced_knobs_does_not_recompile():
    p = model.init(jax.random.PRNGKey(0), CFG)
    sc = sampler.SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2)
    fn = sampling._jitted(CFG, sc, 2, True, "prior")
    kw = dict(model_cfg=CFG, sampler_cfg=sc, num_grasps=2, target=_target(0))
    sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(0), **kw)
    n0 = fn._cache_size()
    for i, (step, alpha, beta) in enumerate([(2e-3, 5.0, 3.0), (5e-4, 50.0, 20.0)]):
        sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(i), knobs=sampler.default_knobs(step, 0.3, alpha),
                               guidance_knobs=guidance.default_knobs(beta, 0.02, 0.5), **kw)
    sampling.sample_grasps(p, _cloud(seed=3), jax.random.PRNGKey(0), target=_target(2), model_cfg=CFG,
                           sampler_cfg=sc, num_grasps=2)
    assert fn._cache_size() == n0 == 1


def test_vmap_over_objects_matches_loop():
    p = model.init(jax.random.PRNGKey(0), CFG)
    # a generic (non-zero) network so the score matters
    leaves, tree = jax.tree_util.tree_flatten(p)
    ks = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    p = jax.tree_util.tree_unflatten(tree, [l + 0.02 * jax.random.normal(k, l.shape) for l, k in zip(leaves, ks)])
    sc = sampler.SamplerConfig(num_levels=5, steps_per_level=2, refine_steps=3)
    fn = sampling.make_grasp_sampler(CFG, sc, 3)
    clouds = jnp.stack([_cloud(i) for i in range(3)])
    targets = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[_target(i) for i in range(3)])
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    kn, gk = sampler.default_knobs(), guidance.default_knobs()
    batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, 0, None, None)))(p, clouds, keys, kn, targets, gk, jnp.eye(4))
    chex.assert_shape(batched, (3, 3, 4, 4))
    for i in range(3):
        one = jax.jit(fn)(p, clouds[i], keys[i], kn, jax.tree_util.tree_map(lambda x: x[i], targets), gk, jnp.eye(4))
        np.testing.assert_allclose(batched[i], one, atol=2e-4)


def test_pose_initialisation_starts_at_the_given_pose():
    p = model.init(jax.random.PRNGKey(0), CFG)
    start = se3.make_pose(se3.so3_exp(jnp.array([0.3, -0.2, 1.0])), jnp.array([0.05, 0.0, -0.1]))
    sc = sampler.SamplerConfig(num_levels=1, steps_per_level=1, refine_steps=0, t_max=0.002)
    out = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(0), model_cfg=CFG, sampler_cfg=sc,
                                 num_grasps=4, init_pose=start, knobs=sampler.default_knobs(noise_scale=0.0))
    np.testing.assert_allclose(out, jnp.broadcast_to(start, (4, 4, 4)), atol=1e-5)
    prior = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(0), model_cfg=CFG, sampler_cfg=sc,
                                   num_grasps=4, knobs=sampler.default_knobs(noise_scale=0.0))
    assert float(jnp.min(jnp.linalg.norm(prior[:, :3, 3] - start[:3, 3], axis=-1))) > 1e-3
    assert bool(jnp.all(se3.is_rigid(out)))


@pytest.mark.parametrize("bad, match", [
    (jnp.zeros((0, 3)), "empty"),
    (jnp.zeros((10, 3)), "at least"),
    (jnp.zeros((64, 2)), r"\(N, 3\)"),
    (jnp.full((64, 3), jnp.nan), "NaN"),
    (jnp.ones((64, 3)), "degenerate"),
    (jnp.arange(64 * 3).reshape(64, 3), "floating"),
])
def test_bad_clouds_raise(bad, match):
    p = model.init(jax.random.PRNGKey(0), CFG)
    with pytest.raises(ValueError, match=match):
        sampling.sample_grasps(p, bad, jax.random.PRNGKey(0), model_cfg=CFG)


def test_bad_init_pose_and_sizes_raise():
    p = model.init(jax.random.PRNGKey(0), CFG)
    with pytest.raises(ValueError, match="rigid"):
        sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(0), model_cfg=CFG, init_pose=2 * jnp.eye(4))
    with pytest.raises(ValueError, match="num_grasps"):
        sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(0), model_cfg=CFG, num_grasps=0)
    with pytest.raises(ValueError):
        sampler.SamplerConfig(num_levels=0)


@pytest.mark.parametrize("refine_guidance", [0.0, 1.0])
def test_refine_guidance_scales_guidance_in_the_refine_steps_only(refine_guidance):
    """With the zero score and no noise in refine, refine_guidance=0 makes the refine steps
    the identity (same grasps as no refine at all); 1 (the paper) keeps pulling."""
    target, gk = _target(0), guidance.default_knobs(tau_region=0.0, tau_direct=0.0)
    cfg = sampler.SamplerConfig(num_levels=6, steps_per_level=2, refine_steps=20)

    def make(c):
        langevin = sampler.make_langevin_sampler(c)

        def fn(key, knobs):
            norm = diffusion.normalize_cloud(_cloud(), 8.0)
            loss = lambda r, t: guidance.constraint_loss(r, diffusion.from_network(t, norm), target, gk)
            score = sampler.guided_score(sampler.zero_score, loss, sampler.guidance_schedule(c, knobs))
            rot0, tr0 = sampler.prior_init(jax.random.PRNGKey(9), 8)
            return langevin(score, rot0, tr0, key, knobs)
        return jax.jit(fn)

    knobs = sampler.default_knobs(refine_guidance=refine_guidance)
    rot, tr = make(cfg)(jax.random.PRNGKey(1), knobs)
    rot_n, tr_n = make(dataclasses.replace(cfg, refine_steps=0))(jax.random.PRNGKey(1), knobs)
    chex.assert_tree_all_finite((rot, tr))
    moved = float(jnp.max(jnp.abs(tr - tr_n))) + float(jnp.max(jnp.abs(rot - rot_n)))
    if refine_guidance == 0.0:
        assert moved < 1e-6
    else:
        assert moved > 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_approach_only_direct_loss_ignores_the_roll_about_the_approach(seed):
    """approach_only = 1 (the authors' code): L_direct sees only the approach axis, so a roll
    about it changes nothing; 0 (the paper): the whole rotation counts."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    target = guidance.GraspTarget(jnp.zeros(3), se3.random_rotation(k1))
    rot = se3.random_rotation(k2)
    roll = se3.so3_exp(jnp.array([0.0, 0.0, 1.1]))  # 63 deg about the gripper's own z
    trans = jax.random.normal(k3, (3,)) * 0.05
    ao = guidance.default_knobs(tau_direct=0.0, approach_only=1.0)
    paper = guidance.default_knobs(tau_direct=0.0)
    loss = jax.jit(guidance.constraint_loss)
    assert abs(float(loss(rot, trans, target, ao) - loss(rot @ roll, trans, target, ao))) < 1e-5
    assert abs(float(loss(rot, trans, target, paper) - loss(rot @ roll, trans, target, paper))) > 1e-3
    # the approach angle is the angle between the z axes, and its gradient is finite when aligned
    a = guidance.approach_angle(rot, target.rot)
    np.testing.assert_allclose(a, np.arccos(np.clip(np.dot(rot[:, 2], target.rot[:, 2]), -1, 1)), atol=1e-5)
    g = jax.grad(lambda r: guidance.approach_angle(r, target.rot))(target.rot @ roll)
    chex.assert_tree_all_finite(g)


def test_tangent_grad_is_the_derivative_along_the_exponential_map():
    """g(R, t)_k = d/dxi_k L(Exp(xi_rot) R, t + xi_trans) at 0, checked by central differences on a
    smooth loss that couples rotation and translation (a sign or axis error is off by O(1))."""
    from hgd_jax import se3
    a = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3)), jnp.float32)
    b = jnp.asarray([0.3, -0.2, 0.5])

    def loss(rot, trans):  # no symmetry that could hide a sign or axis error
        return jnp.sum(a * (rot @ rot @ a.T)) + jnp.sum(jnp.sin(rot @ trans + b)) + jnp.sum(trans ** 3)

    rot = se3.random_rotation(jax.random.PRNGKey(3), (5,))
    trans = jnp.asarray(np.random.default_rng(1).normal(size=(5, 3)), jnp.float32)
    g = np.asarray(sampler.tangent_grad(loss)(rot, trans))  # (5, 6)
    eps = 1e-3
    for k in range(6):
        xi = np.zeros(6, np.float32)
        xi[k] = eps

        def moved(sign):
            step = jnp.asarray(sign * xi)
            return jax.vmap(lambda r, t: loss(se3.so3_exp(step[3:]) @ r, t + step[:3]))(rot, trans)
        fd = (np.asarray(moved(1.0), np.float64) - np.asarray(moved(-1.0), np.float64)) / (2 * eps)
        np.testing.assert_allclose(g[:, k], fd, rtol=2e-3, atol=2e-3)
