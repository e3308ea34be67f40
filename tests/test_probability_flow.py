"""Probability-flow sampler: modes of a known distribution in few steps, a Langevin corrector
step as the paper's Langevin step, the drift gain, guidance
alone, determinism, no retrace, network-call count, and the paper schedule left as it is."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import api, se3
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.diffusion import guidance
from hgd_jax.diffusion import langevin as sampler
from hgd_jax.diffusion import probability_flow as pf
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.nn import score_network as model

CFG = model.small_config()
FLOW = pf.default_config()

# three known grasps (network units), the toy data distribution
MODE_ROT = se3.so3_exp(jnp.array([[0.0, 0.0, 0.0], [1.2, -0.4, 0.3], [-0.5, 2.0, -1.0]]))
MODE_TRANS = jnp.array([[0.3, 0.0, -0.2], [-0.4, 0.5, 0.1], [0.1, -0.6, 0.4]])


def mixture_score(rot, trans, level):
    """Exact score of the three poses noised as in training (N(0, sigma^2) in the Lie
    algebra, exponential coordinates): responsibilities x (-delta / sigma^2)."""
    sig = diffusion.sigma(level.t)
    omega = se3.so3_log(rot[:, None] @ jnp.swapaxes(MODE_ROT, -1, -2)[None])  # (B, K, 3) Log(R R_k^T)
    dt = trans[:, None] - MODE_TRANS[None]  # (B, K, 3)
    delta = jnp.concatenate([dt, omega], -1)  # (B, K, 6)
    w = jax.nn.softmax(-jnp.sum(jnp.square(delta), -1) / (2 * sig ** 2), -1)  # (B, K)
    return -jnp.einsum("bk,bki->bi", w, delta) / sig ** 2


def _nearest_mode(rot, trans):
    ang = se3.geodesic_distance(rot[:, None], MODE_ROT[None])  # (B, K)
    dist = jnp.linalg.norm(trans[:, None] - MODE_TRANS[None], axis=-1)
    k = jnp.argmin(ang + dist, -1)
    return k, jnp.take_along_axis(ang, k[:, None], 1)[:, 0], jnp.take_along_axis(dist, k[:, None], 1)[:, 0]


@pytest.fixture(scope="module")
def toy_samples():
    run = jax.jit(lambda key, knobs: pf.make_flow_sampler(FLOW)(
        mixture_score, *sampler.prior_init(key, 96, 0.5), key, knobs))
    return run(jax.random.PRNGKey(0), sampler.default_knobs())


def test_noise_levels_are_a_decreasing_karras_schedule_in_the_trained_range():
    sig = pf.noise_levels(FLOW)
    assert sig.shape == (FLOW.num_steps + 1,) and sig[-1] == 0.0
    np.testing.assert_allclose([sig[0], sig[-2]], [FLOW.sigma_max, FLOW.sigma_min], rtol=1e-12)
    assert np.all(np.diff(sig) < 0)
    # t(sigma) inverts sigma(t): the network is conditioned on the level it is evaluated at
    t = pf.level_times(FLOW)
    np.testing.assert_allclose(np.asarray(diffusion.sigma(t)), np.concatenate(
        [np.stack([pf.raised_levels(FLOW), np.maximum(sig[1:], FLOW.sigma_min)], -1).reshape(-1), [FLOW.sigma_min]]),
        rtol=2e-4)
    assert FLOW.num_calls <= 16
    assert pf.FlowConfig(num_steps=6, denoise=False, refine_steps=2).num_calls == 14


def test_few_steps_land_on_the_known_poses(toy_samples):
    rot, trans = toy_samples
    k, ang, dist = _nearest_mode(rot, trans)
    # from uniform rotations / wide translations to within 0.02 rad and 0.01 units of a mode
    assert float(ang.max()) < 0.02 and float(dist.max()) < 0.01, (float(ang.max()), float(dist.max()))
    assert set(np.asarray(k).tolist()) == {0, 1, 2}  # every mode is reached, not one collapse
    assert np.allclose(np.asarray(rot @ jnp.swapaxes(rot, -1, -2)), np.eye(3), atol=1e-4)


def test_multistep_follows_the_exact_flow_of_a_gaussian_closer_than_euler_and_heun():
    """A Gaussian N(mu, w^2) in the translation: the probability flow maps x(sigma_max) to
    mu + (x - mu) sqrt((w^2 + sigma^2) / (w^2 + sigma_max^2)) at sigma.  DPM-Solver++(2M) is
    second order with one call per step; Euler is first order."""
    w, mu = 0.05, jnp.array([0.3, -0.2, 0.1])

    def score(rot, trans, level):
        st = -(trans - mu) / (w ** 2 + diffusion.sigma(level.t) ** 2)
        return jnp.concatenate([st, jnp.zeros_like(st)], -1)
    rot0, _ = sampler.prior_init(jax.random.PRNGKey(0), 32, 0.5)
    errors = {}
    for solver, n in (("euler", 8), ("multistep", 8), ("heun", 8), ("multistep", 4), ("multistep", 16)):
        cfg = pf.FlowConfig(num_steps=n, solver=solver, denoise=False)
        sig = pf.noise_levels(cfg)
        x0 = mu + sig[0] * jax.random.normal(jax.random.PRNGKey(1), (32, 3))
        exact = mu + (x0 - mu) * np.sqrt((w ** 2 + sig[-1] ** 2) / (w ** 2 + sig[0] ** 2))
        rot, trans = pf.make_flow_sampler(cfg)(score, rot0, x0, jax.random.PRNGKey(2), sampler.default_knobs())
        errors[solver, n] = float(jnp.abs(trans - exact).max())
        np.testing.assert_allclose(np.asarray(rot), np.asarray(rot0), atol=1e-6)  # no rotation score: no turn
    assert errors["multistep", 8] < errors["euler", 8] / 4, errors  # same calls, a quarter of the error
    assert errors["multistep", 8] < errors["heun", 8] / 2, errors  # half the error with half the calls
    # second order: halving the step size divides the error by about 4 (Euler's: by about 2)
    assert errors["multistep", 16] < errors["multistep", 8] / 2.5 < errors["multistep", 4] / 2.5 ** 2, errors
    assert pf.FlowConfig(num_steps=8, solver="multistep").num_calls == 8


def test_multistep_reaches_the_known_poses_and_its_first_step_is_euler():
    """On the toy mixture (rotations too) the multistep flow lands on the modes; with one
    solver step (and the denoising step) it is Euler's step exactly."""
    cfg = dataclasses.replace(FLOW, solver="multistep", num_steps=10)
    rot, trans = jax.jit(lambda key: pf.make_flow_sampler(cfg)(
        mixture_score, *sampler.prior_init(key, 96, 0.5), key, sampler.default_knobs()))(jax.random.PRNGKey(0))
    k, ang, dist = _nearest_mode(rot, trans)
    assert float(ang.max()) < 0.02 and float(dist.max()) < 0.01, (float(ang.max()), float(dist.max()))
    assert set(np.asarray(k).tolist()) == {0, 1, 2}
    init = sampler.prior_init(jax.random.PRNGKey(3), 8, 0.5)
    one = [pf.make_flow_sampler(dataclasses.replace(cfg, num_steps=2, solver=s))(
        mixture_score, *init, jax.random.PRNGKey(4), sampler.default_knobs()) for s in ("euler", "multistep")]
    chex.assert_trees_all_close(one[0], one[1], atol=1e-6)


def test_counted_network_calls_match_num_calls():
    calls = []
    for cfg in (FLOW, pf.FlowConfig(num_steps=4, denoise=False, refine_steps=3), pf.FlowConfig(num_steps=1),
                pf.FlowConfig(num_steps=4, solver="euler", corrector_steps=2, corrector_from=1, corrector_to=3,
                              refine_steps=1), pf.FlowConfig(num_steps=5, solver="multistep", refine_steps=1)):
        n = [0]

        def counting(rot, trans, level):
            jax.debug.callback(lambda: n.__setitem__(0, n[0] + 1))
            return mixture_score(rot, trans, level)
        out = pf.make_flow_sampler(cfg)(counting, *sampler.prior_init(jax.random.PRNGKey(1), 4), jax.random.PRNGKey(2),
                                        sampler.default_knobs())
        jax.block_until_ready(out)
        calls.append((n[0], cfg.num_calls))
    assert all(a == b for a, b in calls), calls


def test_a_corrector_step_is_the_paper_langevin_step_at_its_level():
    """One corrector (gain 1) at sigma_max then the denoising step equals the paper's annealed
    step at t = 1 (same key use, same noise) followed by the Tweedie move H + sigma^2 s."""
    rot0, trans0 = sampler.prior_init(jax.random.PRNGKey(3), 4, 0.5)
    key, knobs = jax.random.PRNGKey(4), sampler.default_knobs()
    cfg = pf.FlowConfig(num_steps=1, corrector_steps=1)
    assert cfg.num_calls == 2
    paper = sampler.make_langevin_sampler(sampler.SamplerConfig(num_levels=1, steps_per_level=1, refine_steps=0))

    @jax.jit
    def both():
        rot_p, trans_p = paper(mixture_score, rot0, trans0, key, knobs)
        s = mixture_score(rot_p, trans_p, diffusion.NoiseLevel(jnp.float32(1.0), jnp.int32(0))) * FLOW.sigma_max ** 2
        return pf.make_flow_sampler(cfg)(mixture_score, rot0, trans0, key, knobs), rot_p, trans_p, s
    (rot, trans), rot_p, trans_p, s = both()
    np.testing.assert_allclose(np.asarray(trans), np.asarray(trans_p + s[:, :3]), atol=2e-4)
    np.testing.assert_allclose(np.asarray(rot), np.asarray(se3.so3_exp(s[:, 3:]) @ rot_p), atol=2e-4)
    with pytest.raises(ValueError, match="solver"):
        pf.FlowConfig(solver="rk4")
    with pytest.raises(ValueError, match="corrector_gain"):
        pf.FlowConfig(corrector_gain=0.0)


def test_drift_gain_scales_the_flow_move():
    """One denoising step moves H by lambda sigma^2 s: lambda times the probability-flow move."""
    rot0, trans0 = sampler.prior_init(jax.random.PRNGKey(5), 4, 0.5)
    key, knobs = jax.random.PRNGKey(6), sampler.default_knobs()
    one, hot = jax.jit(lambda: [pf.make_flow_sampler(pf.FlowConfig(num_steps=1, drift_gain=g))(
        mixture_score, rot0, trans0, key, knobs)[1] for g in (1.0, 1.5)])()
    np.testing.assert_allclose(np.asarray(hot - trans0), 1.5 * np.asarray(one - trans0), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(one - trans0))) > 0.1
    with pytest.raises(ValueError, match="drift_gain"):
        pf.FlowConfig(drift_gain=0.0)


def _guided_zero_score(cfg, num):
    run_flow = pf.make_flow_sampler(cfg)

    def fn(cloud, key, knobs, target, gknobs):
        norm = diffusion.normalize_cloud(cloud, 8.0)
        loss = lambda r, t: guidance.constraint_loss(r, diffusion.from_network(t, norm), target, gknobs)
        score = sampler.guided_score(sampler.zero_score, loss, pf.guidance_schedule(cfg, knobs))
        key, k0 = jax.random.split(key)
        guide = {"guide": sampler.tangent_grad(loss)} if cfg.guidance_substeps else {}
        rot, tr = run_flow(score, *sampler.prior_init(k0, num), key, knobs, **guide)
        return se3.make_pose(rot, diffusion.from_network(tr, norm))
    return jax.jit(fn)


def _cloud(seed=0, n=64):
    x = jax.random.exponential(jax.random.PRNGKey(seed), (n, 3)) * 0.03
    return x - x.mean(0) + jnp.array([0.1, -0.05, 0.02])


def _target(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(100 + seed))
    return guidance.GraspTarget(_cloud()[0] + 0.01 * jax.random.normal(k1, (3,)), se3.random_rotation(k2))


# the guidance in the drift needs refine steps to land: a Heun schedule with 4 of them
DRIFT_GUIDED = pf.FlowConfig(num_steps=6, churn=1.0, churn_noise=0.2, refine_steps=4, guidance_substeps=0)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("mode", ["substeps", "drift"])
def test_guidance_alone_pulls_grasps_towards_region_and_orientation(seed, mode):
    """Half the grasps or more end inside the region band and near the orientation band
    (in 15 calls the rotation of the rest is not yet there: a few-step limit), with the
    default schedule (guidance sub-steps) and with the guidance in the drift; without
    guidance the same chains stay spread out."""
    target, gk = _target(seed), guidance.default_knobs()
    run = _guided_zero_score(FLOW if mode == "substeps" else DRIFT_GUIDED, 32)
    poses = run(_cloud(), jax.random.PRNGKey(seed), sampler.default_knobs(refine_guidance=10.0), target, gk)
    chex.assert_tree_all_finite(poses)
    v = guidance.constraint_values(poses, target)
    assert float(jnp.median(v["region_distance"])) < float(gk.tau_region)
    assert float(jnp.median(v["angle"])) < float(gk.tau_direct) + 0.15
    free = run(_cloud(), jax.random.PRNGKey(seed), sampler.default_knobs(guidance_scale=0.0), target, gk)
    vf = guidance.constraint_values(free, target)
    assert float(jnp.median(vf["region_distance"])) > 0.05 and float(jnp.median(vf["angle"])) > 1.0


def test_guidance_pushes_split_the_paper_guidance_over_the_flow_bands():
    """Every paper annealed step lands in exactly one band and group: the table sums to the
    paper's total push; more sub-steps only split the same bands finer; the pushes of a
    band fall with the noise level (the paper anneals its step c_k with sigma_k^2)."""
    paper = sampler.SamplerConfig()
    sig = np.array([float(diffusion.sigma_static(float(t))) for t in sampler.level_times(paper)[:-1]])
    annealed = paper.steps_per_level * 0.5 * np.sum(np.square(sig / diffusion.sigma_static(paper.t_min)))
    refine = 0.5 * paper.refine_steps
    base = dataclasses.replace(FLOW, refine_steps=4)  # the default has none: their push joins the last step
    n, r = base.num_steps, base.refine_steps
    tables = {m: pf.guidance_pushes(dataclasses.replace(base, guidance_substeps=m)) for m in (1, 3, 8)}
    for m, t in tables.items():
        assert t.shape == (n + r, m) and np.all(t >= 0)
        np.testing.assert_allclose([t[:n].sum(), t[n:].sum()], [annealed, refine], rtol=1e-9)
        np.testing.assert_allclose(t.sum(1), tables[1][:, 0], rtol=1e-9)  # same bands
    band = tables[1][:n, 0]
    assert np.all(np.diff(band[band > 0]) < 0)  # later (lower-noise) bands push less
    no_refine = pf.guidance_pushes(dataclasses.replace(base, guidance_substeps=2, refine_steps=0))
    np.testing.assert_allclose(no_refine.sum(), annealed + refine, rtol=1e-9)
    with pytest.raises(ValueError, match="guidance_substeps"):
        pf.guidance_pushes(dataclasses.replace(FLOW, guidance_substeps=0))
    with pytest.raises(ValueError):
        pf.FlowConfig(guidance_substeps=-1)


def test_guidance_substeps_alone_pull_grasps_into_the_region_with_no_extra_network_calls():
    cfg = dataclasses.replace(FLOW, guidance_substeps=4)
    assert cfg.num_calls == dataclasses.replace(FLOW, guidance_substeps=0).num_calls
    target, gk = _target(0), guidance.default_knobs()
    run = _guided_zero_score(cfg, 32)
    poses = run(_cloud(), jax.random.PRNGKey(0), sampler.default_knobs(), target, gk)
    chex.assert_tree_all_finite(poses)
    v = guidance.constraint_values(poses, target)
    assert float(jnp.median(v["region_distance"])) < float(gk.tau_region)
    # with no score to hold them, the rotations come only part of the way in the paper's
    # guidance push (0.6 rad median here), but far closer than unguided chains
    assert float(jnp.median(v["angle"])) < 0.8
    # the sub-steps are what pulls: alpha = 0 leaves the chains spread out
    free = run(_cloud(), jax.random.PRNGKey(0), sampler.default_knobs(guidance_scale=0.0), target, gk)
    vf = guidance.constraint_values(free, target)
    assert float(jnp.median(vf["region_distance"])) > 0.05 and float(jnp.median(vf["angle"])) > 1.0
    # unrolling the step and sub-step loops (FlowConfig.unroll, substep_unroll) is the same arithmetic
    short = dataclasses.replace(cfg, num_steps=3)
    rolled, unrolled = (_guided_zero_score(c, 8)(_cloud(), jax.random.PRNGKey(0), sampler.default_knobs(), target, gk)
                        for c in (short, dataclasses.replace(short, unroll=3, substep_unroll=4)))
    np.testing.assert_allclose(np.asarray(unrolled), np.asarray(rolled), atol=1e-5)


def test_same_key_same_result_keys_matter_and_knobs_do_not_recompile():
    p = model.init(jax.random.PRNGKey(0), CFG)
    cfg = dataclasses.replace(FLOW, num_steps=3, churn=0.5, refine_steps=1)  # churn: the key matters
    kw = dict(model_cfg=CFG, sampler_cfg=cfg, num_grasps=4, target=_target(0))
    a = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(5), **kw)
    b = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(5), **kw)
    c = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(6), **kw)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.max(jnp.abs(a - c))) > 1e-3
    fn = sampling._jitted(CFG, cfg, 4, True, "prior")
    n0 = fn._cache_size()
    for i, (step, noise, alpha, beta) in enumerate([(2e-3, 1.0, 5.0, 3.0), (5e-4, 0.2, 50.0, 20.0)]):
        out = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(5), knobs=sampler.default_knobs(step, noise, alpha),
                                     guidance_knobs=guidance.default_knobs(beta, 0.02, 0.5), **kw)
        assert float(jnp.max(jnp.abs(out - a))) > 1e-4  # the knobs act
    assert fn._cache_size() == n0 == 1


def test_vmap_over_objects_matches_loop():
    p = model.init(jax.random.PRNGKey(0), CFG)
    fn = sampling.make_grasp_sampler(CFG, dataclasses.replace(FLOW, num_steps=3), 3)
    clouds = jnp.stack([_cloud(i) for i in range(2)])
    targets = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[_target(i) for i in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    kn, gk = sampler.default_knobs(), guidance.default_knobs()
    batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, 0, None, None)))(p, clouds, keys, kn, targets, gk, jnp.eye(4))
    for i in range(2):
        one = jax.jit(fn)(p, clouds[i], keys[i], kn, jax.tree_util.tree_map(lambda x: x[i], targets), gk, jnp.eye(4))
        np.testing.assert_allclose(batched[i], one, atol=2e-4)


def _langevin_grasp_sampler(model_cfg, sampler_cfg, num_grasps):
    """The guided prior-init Langevin grasp sampler composed from hgd_jax.diffusion.langevin
    directly, as grasp_sampler.make_grasp_sampler composes it for a SamplerConfig."""
    langevin = sampler.make_langevin_sampler(sampler_cfg)

    def fn(params, cloud, key, knobs, target, gknobs, init_pose):
        norm = diffusion.normalize_cloud(cloud, model_cfg.trans_scale)
        feat = model.encode_object(params, norm.cloud, model_cfg)
        score = diffusion.make_score_fn(params, feat, model_cfg, sampler.level_times(sampler_cfg))

        def loss(rot, trans_n):
            trans = diffusion.from_network(trans_n, norm)
            return guidance.guidance_loss(rot, trans, target, cloud, gknobs, collision=False, pads=False)
        score = sampler.guided_score(score, loss, sampler.guidance_schedule(sampler_cfg, knobs))
        key, k_init = jax.random.split(key)
        rot0, trans0 = sampler.prior_init(k_init, num_grasps, 1.0)
        rot, trans_n = langevin(score, rot0, trans0, key, knobs)
        rot = se3.quat_to_matrix(se3.matrix_to_quat(rot))
        return se3.make_pose(rot, diffusion.from_network(trans_n, norm))
    return fn


def test_paper_schedule_is_the_langevin_sampler_unchanged():
    """A SamplerConfig gives the same program (jaxpr) and the same grasps, bit for bit, as
    annealed Langevin composed by hand; a FlowConfig gives another sampler."""
    p = model.init(jax.random.PRNGKey(0), CFG)
    sc = sampler.SamplerConfig(num_levels=4, steps_per_level=2, refine_steps=3)
    args = (p, _cloud(), jax.random.PRNGKey(7), sampler.default_knobs(), _target(1), guidance.default_knobs(), jnp.eye(4))
    want_fn, got_fn = _langevin_grasp_sampler(CFG, sc, 4), sampling.make_grasp_sampler(CFG, sc, 4)
    assert str(jax.make_jaxpr(want_fn)(*args)) == str(jax.make_jaxpr(got_fn)(*args))
    got = jax.jit(got_fn)(*args)
    assert np.array_equal(np.asarray(jax.jit(want_fn)(*args)), np.asarray(got))
    flow = jax.jit(sampling.make_grasp_sampler(CFG, dataclasses.replace(FLOW, num_steps=2), 4))(*args)
    assert float(jnp.max(jnp.abs(flow - got))) > 1e-3


def test_sample_config_schedule_names():
    assert api.SampleConfig().schedule == "paper"
    assert api.SampleConfig().sampler_config == sampler.SamplerConfig()
    assert api.SampleConfig(schedule="flow").sampler_config == pf.default_config()
    custom = pf.FlowConfig(num_steps=5)
    assert api.SampleConfig(schedule=custom).sampler_config == custom
    with pytest.raises(ValueError, match="schedule"):
        api.SampleConfig(schedule="fast")


@pytest.mark.parametrize("kw", [dict(num_steps=0), dict(sigma_min=1e-4), dict(sigma_max=0.9), dict(rho=0.0),
                                dict(churn=-0.1), dict(sigma_min=0.5, sigma_max=0.4), dict(num_steps=1, denoise=False),
                                dict(corrector_steps=-1), dict(num_steps=4, corrector_from=4),
                                dict(num_steps=4, corrector_from=2, corrector_to=2), dict(num_steps=4, corrector_to=5), dict(substep_unroll=0)])
def test_bad_flow_configs_raise(kw):
    with pytest.raises(ValueError):
        pf.FlowConfig(**kw)


def test_refine_step_gain_scales_the_refine_score_move_like_the_step_size_knob():
    """Unguided, refine_step_gain g with step_size c is the same sampler as step_size g c."""
    p = model.init(jax.random.PRNGKey(0), CFG)
    leaves, tree = jax.tree_util.tree_flatten(p)  # off the zero-initialised output: a score that moves
    keys = jax.random.split(jax.random.PRNGKey(9), len(leaves))
    p = jax.tree_util.tree_unflatten(tree, [x + 0.05 * jax.random.normal(k, x.shape, x.dtype)
                                            for x, k in zip(leaves, keys)])
    base = dataclasses.replace(FLOW, num_steps=2, refine_steps=2, churn=0.0)
    kw = dict(model_cfg=CFG, num_grasps=3)  # no target: unguided
    a = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(1), sampler_cfg=dataclasses.replace(base, refine_step_gain=4.0),
                               knobs=sampler.default_knobs(step_size=1e-3), **kw)
    b = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(1), sampler_cfg=base,
                               knobs=sampler.default_knobs(step_size=4e-3), **kw)
    c = sampling.sample_grasps(p, _cloud(), jax.random.PRNGKey(1), sampler_cfg=base,
                               knobs=sampler.default_knobs(step_size=1e-3), **kw)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    assert float(jnp.max(jnp.abs(a - c))) > 1e-5
    with pytest.raises(ValueError, match="refine_step_gain"):
        pf.FlowConfig(refine_step_gain=0.0)
