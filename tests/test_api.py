"""Public API hgd_jax.sample: input checks, demo -> target wiring, guidance, init modes,
OakInk dicts, vmap over objects, no recompiles on knob changes."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import hgd_jax
from hgd_jax import api, gripper, se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model
from hgd_jax.hand import builtin, mano as mano_lib
from hgd_jax.hand.targets import SOURCE_CONTACTS, SOURCE_FALLBACK, demo_to_target
from hgd_jax.diffusion.langevin import SamplerConfig

SMALL = SamplerConfig(num_levels=8, steps_per_level=1, refine_steps=4)
CFG = api.SampleConfig(model=model.small_config(), sampler=SMALL)


@pytest.fixture(scope="module")
def params():
    return model.init(jax.random.PRNGKey(0), CFG.model)  # fresh: the score is exactly zero


def demo(seed: int, n: int = 96):
    """A hand (random wrist rotation / position) and a slab-like cloud in front of its palm:
    half the points 2 mm off palm-side vertices (contacts), half 3 cm out (not)."""
    rng = np.random.default_rng(seed)
    pose = np.zeros(48, np.float32)
    pose[:3] = Rotation.random(random_state=seed).as_rotvec()
    tsl = rng.uniform(-0.05, 0.05, 3).astype(np.float32)
    p = mano_lib.mano_params(pose=pose, trans=tsl)
    out = mano_lib.forward(builtin.builtin_hand(), p)
    pm = np.flatnonzero(np.asarray(out.palm_mask))
    v, nrm = np.asarray(out.vertices), np.asarray(out.normals)
    near = rng.choice(pm, n // 2, replace=False)
    far = rng.choice(pm, n - n // 2, replace=False)
    cloud = np.concatenate([v[near] + 0.002 * nrm[near], v[far] + 0.03 * nrm[far]]).astype(np.float32)
    return cloud, p


def test_exports_and_light_import():
    assert hgd_jax.sample is api.sample and hgd_jax.SampleConfig is api.SampleConfig
    assert hgd_jax.hand.demo_to_target is demo_to_target
    assert callable(hgd_jax.baselines.two_stage) and callable(hgd_jax.baselines.demograsp)
    assert hgd_jax.__version__ and hgd_jax.se3 is se3 and hgd_jax.gripper is gripper


def _bad_inputs():
    cloud, p = demo(0)
    pose, tsl = np.asarray(p.pose), np.asarray(p.trans)
    nan_cloud = cloud.copy()
    nan_cloud[3, 1] = np.nan
    inf_pose = pose.copy()
    inf_pose[7] = np.inf
    ok = {"pose": pose, "shape": np.zeros(10), "tsl": tsl}
    return {
        "cloud (N, 2)": (cloud[:, :2], ok, "shape"),
        "cloud (3, N)": (cloud.T, ok, "shape"),
        "cloud 1-d": (cloud[:, 0], ok, "shape"),
        "cloud NaN": (nan_cloud, ok, "NaN"),
        "cloud empty": (np.zeros((0, 3), np.float32), ok, "empty"),
        "cloud tiny": (cloud[:5], ok, "points"),
        "cloud one point repeated": (np.tile(cloud[:1], (32, 1)), ok, "degenerate"),
        "cloud in millimetres": (cloud * 1000.0, ok, "metres"),
        "pose length 47": (cloud, {**ok, "pose": pose[:47]}, "length 48"),
        "pose 45 (PCA) ": (cloud, {**ok, "pose": pose[:45]}, "length 48"),
        "shape length 9": (cloud, {**ok, "shape": np.zeros(9)}, "length 10"),
        "unknown key": (cloud, {**ok, "hand_pose": pose}, "unknown"),
        "pose given twice": (cloud, {**ok, "betas": np.zeros(10)}, "twice"),
        "missing pose": (cloud, {"tsl": tsl}, "pose"),
        "inf pose": (cloud, {**ok, "pose": inf_pose}, "NaN or inf"),
        "NaN tsl": (cloud, {**ok, "tsl": np.array([0.0, np.nan, 0.0])}, "NaN or inf"),
        "NaN ManoParams": (cloud, mano_lib.ManoParams(inf_pose, np.zeros(10), tsl), "NaN or inf"),
        "batched mano": (cloud, {**ok, "pose": np.stack([pose, pose])}, "1-d"),
        "mano a list": (cloud, [pose], "ManoParams"),
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
def test_bad_inputs_raise_value_error(params, case):
    cloud, mano, match = _bad_inputs()[case]
    with pytest.raises(ValueError, match=match):
        api.sample(params, cloud, mano, key=jax.random.PRNGKey(0), num_grasps=2, config=CFG)


def test_bad_call_arguments_raise_value_error(params):
    cloud, p = demo(0)
    k = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="num_grasps"):
        api.sample(params, cloud, p, key=k, num_grasps=0, config=CFG)
    with pytest.raises(ValueError, match="num_keep"):
        api.sample(params, cloud, p, key=k, num_grasps=4, num_keep=5, config=CFG)
    with pytest.raises(ValueError, match="key"):
        api.sample(params, cloud, p, key=0, config=CFG)
    with pytest.raises(ValueError, match="config.model"):  # params of another model size
        api.sample(jax.tree_util.tree_map(lambda x: x[..., :1], params), cloud, p, key=k, config=CFG)
    with pytest.raises(ValueError, match="config.model"):  # another parameter tree
        api.sample({"encoder": params}, cloud, p, key=k, config=CFG)
    with pytest.raises(ValueError, match="unknown knob"):
        api.default_knobs(guidance_sclae=1.0)
    with pytest.raises(ValueError, match="not finite"):
        api.sample(params, cloud, p, key=k, config=CFG, knobs=api.default_knobs(tau_region=np.nan))
    with pytest.raises(ValueError, match="init"):
        api.SampleConfig(init="pose")
    with pytest.raises(ValueError, match="select"):
        api.SampleConfig(select="top")


NG = 4  # one size everywhere: every test below shares a few compiled functions
FULL = dataclasses.replace(CFG, sampler=SamplerConfig())  # the paper's 70 x 2 + 50
FULL_U = dataclasses.replace(FULL, guided=False)


def test_result_shapes_rigid_and_constraint_values_consistent(params):
    cloud, p = demo(1)
    r = api.sample(params, cloud, p, key=jax.random.PRNGKey(1), num_grasps=NG, config=CFG)
    assert r.grasps.shape == (NG, 4, 4) and r.loss.shape == r.angle.shape == r.region_distance.shape == (NG,)
    assert bool(jnp.all(jnp.isfinite(r.grasps))) and bool(jnp.all(se3.is_rigid(r.grasps)))
    np.testing.assert_array_equal(r.index, np.arange(NG))  # select="none": sampling order
    # the target is the hand package's, for this hand and cloud
    t = demo_to_target(mano_lib.forward(builtin.builtin_hand(), p), cloud)
    assert isinstance(r.target, guidance.GraspTarget)
    np.testing.assert_allclose(r.target.point, t.point, atol=1e-6)
    np.testing.assert_allclose(r.target.rot, t.rot, atol=1e-6)
    assert int(r.source) == SOURCE_CONTACTS and int(r.num_contacts) == int(t.num_contacts) >= 40
    # reported values are those of the returned grasps
    centre = gripper.grasp_center(r.grasps)
    np.testing.assert_allclose(r.region_distance, np.linalg.norm(centre - t.point, axis=-1), atol=1e-5)
    np.testing.assert_allclose(r.angle, guidance.symmetric_angle(r.grasps[:, :3, :3], t.rot), atol=1e-5)
    gk = guidance.default_knobs()
    expect = gk.beta * np.maximum(r.region_distance - gk.tau_region, 0) + np.maximum(r.angle - gk.tau_direct, 0)
    np.testing.assert_allclose(r.loss, expect, rtol=1e-5, atol=1e-6)  # gamma = 0: the paper's loss
    pen = guidance.penetration(r.grasps[:, :3, :3], r.grasps[:, :3, 3], jnp.asarray(cloud))
    np.testing.assert_allclose(r.penetration, pen, rtol=1e-5, atol=1e-7)
    # with the collision switch, gamma * penetration joins the reported (and sorted-by) loss
    rc = api.sample(params, cloud, p, key=jax.random.PRNGKey(1), num_grasps=NG,
                    config=dataclasses.replace(CFG, collision=True), knobs=api.default_knobs(gamma=30.0))
    paper = guidance.constraint_loss(rc.grasps[:, :3, :3], rc.grasps[:, :3, 3], rc.target, gk)
    np.testing.assert_allclose(rc.loss, paper + 30.0 * rc.penetration, rtol=1e-5, atol=1e-6)


def test_fallback_source_when_the_hand_is_far(params):
    cloud, p = demo(2)
    far = p._replace(trans=p.trans + 0.5)
    with pytest.warns(api.FallbackTargetWarning):
        r = api.sample(params, cloud, far, key=jax.random.PRNGKey(0), num_grasps=NG, config=CFG)
    assert int(r.source) == SOURCE_FALLBACK and int(r.num_contacts) == 0
    assert bool(r.fallback) and not np.any(np.asarray(r.ok))
    palm = mano_lib.forward(builtin.builtin_hand(), far).palm_centre
    nearest = cloud[np.argmin(np.linalg.norm(cloud - np.asarray(palm), axis=-1))]
    np.testing.assert_allclose(r.target.point, nearest, atol=1e-6)


@pytest.fixture(scope="module")
def unguided(params):
    """Demo 3, paper schedule, guidance off (fresh model: a random walk from the prior)."""
    cloud, p = demo(3)
    return cloud, p, api.sample(params, cloud, p, key=jax.random.PRNGKey(3), num_grasps=NG, config=FULL_U)


def test_guided_reaches_the_hand_target_unguided_does_not(params, unguided):
    """Fresh model => zero learned score: guidance alone must pull every chain into the
    tolerance band of the demonstration's target (paper schedule 70 x 2 + 50)."""
    cloud, p, u = unguided
    gk = guidance.default_knobs()
    g = api.sample(params, cloud, p, key=jax.random.PRNGKey(3), num_grasps=NG, config=FULL)
    assert float(g.region_distance.max()) < float(gk.tau_region) + 2e-3
    assert float(g.angle.max()) < float(gk.tau_direct) + 0.02
    assert float(g.loss.max()) < 0.05
    np.testing.assert_allclose(u.target.point, g.target.point)  # same target, guidance off
    assert float(jnp.median(u.region_distance)) > 0.05
    assert float(jnp.median(u.angle)) > 0.5
    assert float(u.loss.min()) > 0.3


def test_oakink_dict_equals_mano_params(params):
    cloud, p = demo(4)
    p = p._replace(shape=jnp.linspace(-1.0, 1.0, 10))
    k = jax.random.PRNGKey(4)
    a = api.sample(params, cloud, p, key=k, num_grasps=NG, config=CFG)
    d = {"pose": np.asarray(p.pose, np.float64), "shape": np.asarray(p.shape).tolist(), "tsl": np.asarray(p.trans)}
    b = api.sample(params, cloud, d, key=k, num_grasps=NG, config=CFG)
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_array_equal(x, y), a, b)
    c = api.sample(params, cloud, {"pose": p.pose, "betas": p.shape, "transl": p.trans}, key=k,
                   num_grasps=NG, config=CFG)
    np.testing.assert_array_equal(a.grasps, c.grasps)
    # and the shape really enters (a different hand -> a different target)
    e = api.sample(params, cloud, {**d, "shape": np.zeros(10)}, key=k, num_grasps=NG, config=CFG)
    assert not np.allclose(e.target.point, a.target.point)


def test_hand_init_starts_at_the_hand_derived_pose(params, unguided):
    """Without noise, guidance or a learned score, chains stay where they start."""
    cloud, p, _ = unguided
    still = api.default_knobs(noise_scale=0.0)
    cfg = dataclasses.replace(FULL_U, init="hand")
    k = jax.random.PRNGKey(3)
    r = api.sample(params, cloud, p, key=k, num_grasps=NG, config=cfg, knobs=still)
    t = r.target
    np.testing.assert_allclose(r.grasps[:, :3, :3], np.broadcast_to(t.rot, (NG, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(gripper.grasp_center(r.grasps), np.broadcast_to(t.point, (NG, 3)), atol=1e-5)
    np.testing.assert_allclose(r.grasps, np.broadcast_to(api.hand_pose(t), (NG, 4, 4)), atol=1e-5)
    assert float(r.loss.max()) == 0.0
    prior = api.sample(params, cloud, p, key=k, num_grasps=NG, config=FULL_U, knobs=still)
    assert float(prior.region_distance.min()) > 0.02  # prior chains start elsewhere


def test_select_best_sorts_by_loss(params, unguided):
    cloud, p, allr = unguided
    best = api.sample(params, cloud, p, key=jax.random.PRNGKey(3), num_grasps=NG,
                      config=dataclasses.replace(FULL_U, select="best"))
    order = np.argsort(np.asarray(allr.loss), kind="stable")
    assert np.all(np.diff(np.asarray(best.loss)) >= 0)
    np.testing.assert_array_equal(best.index, order)
    np.testing.assert_allclose(best.grasps, np.asarray(allr.grasps)[order], atol=1e-5)
    np.testing.assert_allclose(best.loss, np.asarray(allr.loss)[order], rtol=1e-5)


def test_vmap_over_objects_and_hands_matches_the_loop(params):
    demos = [demo(10 + i) for i in range(3)]
    clouds = jnp.stack([c for c, _ in demos])
    manos = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[p for _, p in demos])
    keys = jax.random.split(jax.random.PRNGKey(7), 3)

    def one(c, m, k):
        return hgd_jax.sample(params, c, m, key=k, num_grasps=NG, config=CFG)

    batched = jax.vmap(one)(clouds, manos, keys)
    assert batched.grasps.shape == (3, NG, 4, 4) and batched.source.shape == (3,)
    # OakInk-style dict of batched arrays works too
    dicts = jax.vmap(lambda c, m, k: hgd_jax.sample(params, c, m, key=k, num_grasps=NG, config=CFG))(
        clouds, {"pose": manos.pose, "shape": manos.shape, "tsl": manos.trans}, keys)
    np.testing.assert_allclose(dicts.grasps, batched.grasps, atol=1e-6)
    for i, (c, p) in enumerate(demos):
        r = one(c, p, keys[i])
        for b in (batched,):
            np.testing.assert_allclose(b.grasps[i], r.grasps, atol=2e-5)
            np.testing.assert_allclose(b.loss[i], r.loss, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(b.target.point[i], r.target.point, atol=1e-6)
            assert int(b.num_contacts[i]) == int(r.num_contacts) and int(b.source[i]) == int(r.source)
    # the three objects really differ
    assert not np.allclose(batched.target.point[0], batched.target.point[1])


def test_vmap_still_rejects_bad_shapes(params):
    cloud, p = demo(0)
    clouds = jnp.stack([cloud, cloud])[:, :, :2]
    with pytest.raises(ValueError, match="shape"):
        jax.vmap(lambda c: api.sample(params, c, p, key=jax.random.PRNGKey(0), config=CFG))(clouds)


def test_knob_changes_do_not_recompile(params):
    cloud, p = demo(8)
    cfg = CFG
    fn = api._jitted(cfg, NG, None)
    k = jax.random.PRNGKey(8)
    base = api.sample(params, cloud, p, key=k, num_grasps=NG, config=cfg)
    assert fn._cache_size() == 1
    changed = [
        api.default_knobs(guidance_scale=5.0),
        api.default_knobs(tau_region=0.03, tau_direct=0.1, beta=3.0),
        api.default_knobs(step_size=2e-3, noise_scale=0.1),
        api.default_knobs(contact_dist=0.0, touch_dist=0.001),
        api.Knobs(api.default_knobs().sampler._replace(guidance_scale=7), api.default_knobs().guidance,
                  api.default_knobs().contact._replace(max_angle=0.1)),  # python scalars
    ]
    outs = [api.sample(params, cloud, p, key=k, num_grasps=NG, config=cfg, knobs=kn) for kn in changed[:3]]
    with pytest.warns(api.FallbackTargetWarning):  # contact_dist = 0: the hand touches no point
        outs.append(api.sample(params, cloud, p, key=k, num_grasps=NG, config=cfg, knobs=changed[3]))
    outs += [api.sample(params, cloud, p, key=k, num_grasps=NG, config=cfg, knobs=kn) for kn in changed[4:]]
    assert fn._cache_size() == 1
    for o in outs[:3]:
        assert not np.allclose(o.grasps, base.grasps) or not np.allclose(o.loss, base.loss)
    assert int(outs[3].num_contacts) < int(base.num_contacts)  # contact thresholds are live


# --- no garbage returned: non-finite grasps and fallback targets (docs/reliability.md) ---------------


def test_nan_parameters_raise_naming_the_params(params):
    cloud, p = demo(5)
    nan = jax.tree_util.tree_map(lambda x: jnp.full_like(x, jnp.nan), params)
    k = jax.random.PRNGKey(5)
    with pytest.raises(api.SampleError, match=r"not finite.*params hold NaN or inf") as e:
        api.sample(nan, cloud, p, key=k, num_grasps=NG, config=CFG)
    assert isinstance(e.value, ValueError) and not np.any(np.asarray(e.value.result.finite))
    r = api.sample(nan, cloud, p, key=k, num_grasps=NG, config=CFG, on_nonfinite="ignore")
    assert r.finite.shape == (NG,) and not np.any(np.asarray(r.finite)) and not np.any(np.asarray(r.ok))
    with pytest.warns(api.NonFiniteGraspsWarning, match=f"{NG} of {NG} sampled grasps"):
        api.sample(nan, cloud, p, key=k, num_grasps=NG, config=CFG, on_nonfinite="warn")
    good = api.sample(params, cloud, p, key=k, num_grasps=NG, config=CFG)
    assert np.all(np.asarray(good.finite)) and np.all(np.asarray(good.ok)) and not bool(good.fallback)


@pytest.mark.parametrize("offset", [1.0, 5.0])
def test_a_cloud_offset_by_metres_warns_what_to_check(params, offset):
    # the hand in the object frame, the cloud moved by `offset` m (another frame): the target is a fallback
    cloud, p = demo(6)
    moved = cloud + np.float32(offset)
    with pytest.warns(api.FallbackTargetWarning) as rec:
        r = api.sample(params, moved, p, key=jax.random.PRNGKey(6), num_grasps=NG, config=CFG)
    msg = str(rec[0].message)
    assert "same frame" in msg and "metres" in msg and "source == 1" in msg, msg
    assert rec[0].filename == __file__  # points at the caller's line
    assert bool(r.fallback) and float(r.hand_distance) > 0.5 * offset
    assert f"{float(r.hand_distance):.3g} m from the nearest" in msg
    with pytest.raises(api.SampleError, match="same frame"):
        api.sample(params, moved, p, key=jax.random.PRNGKey(6), num_grasps=NG, config=CFG, on_fallback="error")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api.sample(params, moved, p, key=jax.random.PRNGKey(6), num_grasps=NG, config=CFG, on_fallback="ignore")
    touching = api.sample(params, cloud, p, key=jax.random.PRNGKey(6), num_grasps=NG, config=CFG)
    assert not bool(touching.fallback) and float(touching.hand_distance) < 0.05


def test_policies_are_checked(params):
    cloud, p = demo(0)
    for name in ("on_fallback", "on_nonfinite"):
        with pytest.raises(ValueError, match=name):
            api.sample(params, cloud, p, num_grasps=NG, config=CFG, **{name: "raise"})


def test_under_vmap_nothing_warns_and_the_result_flags_it(params):
    import warnings
    demos = [demo(10 + i) for i in range(3)]
    clouds = jnp.stack([c for c, _ in demos]).at[1].add(3.0)  # object 1's cloud 3 m away: a fallback
    manos = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[p for _, p in demos])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = jax.vmap(lambda c, m, k: hgd_jax.sample(params, c, m, key=k, num_grasps=NG, config=CFG))(
            clouds, manos, jax.random.split(jax.random.PRNGKey(7), 3))
    assert np.asarray(r.fallback).tolist() == [False, True, False]
    assert np.asarray(r.ok).shape == (3, NG) and np.asarray(r.ok).all(1).tolist() == [True, False, True]
    assert np.asarray(r.finite).all()


def test_counts_and_keys_are_checked_exactly(params):
    cloud, p = demo(0)
    for bad in (2.7, 3.0, True, "4"):
        with pytest.raises(ValueError, match="num_grasps must be an int"):
            api.sample(params, cloud, p, num_grasps=bad, config=CFG)
    with pytest.raises(ValueError, match="num_keep must be an int"):
        api.sample(params, cloud, p, num_grasps=4, num_keep=1.5, config=CFG)
    with pytest.raises(ValueError, match="num_grasps must be an int"):
        api.make_sample_fn(CFG, 2.7)
    key64 = np.array([0, 7], np.int64)  # the right shape, the wrong dtype
    with pytest.raises(ValueError, match=r"uint32.*got shape \(2,\) dtype int64"):
        api.sample(params, cloud, p, key=key64, num_grasps=NG, config=CFG)
    r = api.sample(params, cloud, p, key=key64.astype(np.uint32), num_grasps=np.int64(NG), config=CFG)
    assert r.grasps.shape == (NG, 4, 4)


def test_a_small_cloud_far_from_the_origin_is_told_its_offset(params):
    cloud, p = demo(0)
    with pytest.raises(ValueError, match=r"lies (9\.9|10\.)\d* m from the origin.*extent 0\.\d+ m") as e:
        api.sample(params, cloud + np.float32([10.0, 0.0, 0.0]), p, num_grasps=NG, config=CFG)
    assert "spans" not in str(e.value)
    with pytest.raises(ValueError, match=r"spans \d+(\.\d+)? m.*metres"):
        api.sample(params, cloud * 1000.0, p, num_grasps=NG, config=CFG)


def test_select_clear_sorts_by_loss_and_clearance(params, unguided):
    """select="clear" reorders the same chains by loss + the open hand's clearance of the cloud;
    with num_keep the lowest of those scores are kept."""
    cloud, p, allr = unguided
    key = jax.random.PRNGKey(3)
    clear = api.sample(params, cloud, p, key=key, num_grasps=NG, config=dataclasses.replace(FULL_U, select="clear"))
    score = np.asarray(api.clearance_score(jnp.asarray(allr.grasps), jnp.asarray(cloud), jnp.asarray(allr.loss)))
    order = np.argsort(score, kind="stable")
    np.testing.assert_array_equal(clear.index, order)
    np.testing.assert_allclose(clear.grasps, np.asarray(allr.grasps)[order], atol=1e-5)
    # the score itself: at equal loss a grasp across a box beats one in it and one in empty air
    rng = np.random.default_rng(0)
    box = rng.uniform(-1, 1, (600, 3)) * np.array([0.015, 0.015, 0.03])
    face = rng.integers(0, 3, 600)
    box[np.arange(600), face] = np.sign(box[np.arange(600), face]) * np.array([0.015, 0.015, 0.03])[face]
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = -gripper.GRASP_CENTER[2]  # centred on the box, approach +z, closing along x
    poses[1, 2, 3] += 0.03  # 3 cm deeper: the hand in the box
    poses[2, 0, 3] += 0.2  # 20 cm off: nothing between the pads
    sc = np.asarray(api.clearance_score(jnp.asarray(poses, jnp.float32), jnp.asarray(box, jnp.float32), jnp.zeros(3)))
    assert sc[0] < sc[1] and sc[0] < sc[2] and sc[0] < 1e-3
    kept = api.sample(params, cloud, p, key=key, num_grasps=NG, num_keep=2,
                      config=dataclasses.replace(FULL_U, select="clear"))
    np.testing.assert_array_equal(kept.index, order[:2])
