"""Property-based fuzzing of the public entry points (hypothesis; profile ``ci`` small, ``long``
for a long run): hgd_jax.sample (cloud shapes, dtypes, NaN / inf, scale, offsets, hand
parameters, keys, counts, knobs, policies, configs), make_sample_fn under jit(vmap), and the
simulator check's input validation.  Property: finite, well-formed output, or the documented
error type (ValueError; hgd_jax.api.SampleError for non-finite grasps) with a message naming the
argument that is wrong; inside jit, the result's flags say what is wrong instead.  One tiny
model and one cloud size, so the examples reuse two compiled programs."""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import event, given, strategies as st
from scipy.spatial.transform import Rotation

import hgd_jax
from hgd_jax import api, se3
from hgd_jax.diffusion.langevin import SamplerConfig
from hgd_jax.hand import builtin, mano as mano_lib
from hgd_jax.nn import score_network as model
from hgd_jax.sim import config as sim_config, protocol

TINY = model.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16, mlp_hidden=16,
                          vn=model.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))
CFG = api.SampleConfig(model=TINY, sampler=SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2))
N, K = 32, 4  # the one cloud size and grasp count of the compiled programs


@pytest.fixture(scope="module")
def demo():
    """(params, cloud (N, 3), pose (48,), trans (3,)): a cloud on the palm side of the built-in hand."""
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: (0.2 * rng.normal(size=s.shape)).astype(s.dtype),
                                    api._param_template(TINY))
    pose = np.zeros(48, np.float32)
    pose[:3] = Rotation.from_euler("x", 0.3).as_rotvec()
    trans = np.array([0.01, -0.02, 0.03], np.float32)
    out = mano_lib.forward(builtin.builtin_hand(), mano_lib.mano_params(pose=pose, trans=trans))
    palm = np.flatnonzero(np.asarray(out.palm_mask))[:: 7][:N]
    cloud = np.asarray(out.vertices)[palm] + 0.003 * np.asarray(out.normals)[palm]
    return params, cloud.astype(np.float32), pose, trans


# --- hgd_jax.sample ----------------------------------------------------------------------------------

SPECIALS = st.sampled_from([None] * 4 + [np.nan, np.inf, -np.inf])
SCALES = st.sampled_from([1.0] * 4 + [1e-4, 1e-2, 0.5, 3.0, 1e3])
# one defect per example (or none), each naming the argument its refusal must name
DEFECTS = {"cloud (N, 2)": "cloud", "cloud (3, N)": "cloud", "cloud (5, 3)": "cloud", "cloud (0, 3)": "cloud",
           "cloud 1-d": "cloud", "cloud batched": "cloud", "cloud int": "cloud", "cloud bool": "cloud",
           "cloud NaN": "cloud", "cloud inf": "cloud", "cloud 30 m away": "cloud", "cloud in mm": "cloud",
           "pose 45": "pose", "pose 49": "pose", "pose NaN": "pose", "shape 16": "shape", "tsl inf": "trans",
           "key int64": "key", "key (3,)": "key", "key int": "key", "num_grasps 0": "num_grasps",
           "num_grasps 2.7": "num_grasps", "num_grasps True": "num_grasps", "knob NaN": "knob", "knob inf": "knob"}


@st.composite
def sample_case(draw):
    """Keyword arguments of one call: valid variations (dtype, scale, offset up to 0.5 m, hand shape,
    key, knob extremes, policies) and at most one defect."""
    return dict(
        defect=draw(st.sampled_from([None] * 12 + sorted(DEFECTS))),
        dtype=draw(st.sampled_from([np.float32, np.float32, np.float64, np.float16])),
        scale=draw(st.sampled_from([1.0, 1.0, 0.01, 0.5, 3.0])),
        offset=np.array(draw(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3))) * draw(
            st.sampled_from([0.0, 0.0, 0.02, 1.0])),
        shape_values=draw(st.floats(-3, 3)), key_kind=draw(st.sampled_from(["prng", "prng", "none"])),
        knob=draw(st.sampled_from([None, None, "step_size", "noise_scale", "guidance_scale", "tau_region", "beta"])),
        knob_value=draw(st.sampled_from([0.0, 1e-6, 1.0, 1e3, 1e8, -1.0])),
        policy=draw(st.sampled_from(["error", "warn", "ignore"])), seed=draw(st.integers(0, 2 ** 31 - 1)))


def _build(demo, c):
    """(params, cloud, mano, key, knobs, num_grasps) of a case."""
    params, cloud0, pose0, trans0 = demo
    d = c["defect"]
    centre = cloud0.mean(0)
    cloud = ((cloud0 - centre) * c["scale"] + centre + c["offset"]).astype(np.float64)
    cloud = {"cloud (N, 2)": cloud[:, :2], "cloud (3, N)": cloud.T, "cloud (5, 3)": cloud[:5],
             "cloud (0, 3)": cloud[:0], "cloud 1-d": cloud[:, 0], "cloud batched": cloud[None],
             "cloud 30 m away": cloud + 30.0, "cloud in mm": cloud * 1000.0}.get(d, cloud)
    if d in ("cloud NaN", "cloud inf"):
        cloud = cloud.copy()
        cloud[c["seed"] % N, c["seed"] % 3] = np.nan if d == "cloud NaN" else np.inf
    dtype = {"cloud int": np.int32, "cloud bool": np.bool_}.get(d, c["dtype"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # casts of NaN / inf to ints
        cloud = cloud.astype(dtype)
    pose = {"pose 45": pose0[:45], "pose 49": np.append(pose0, 0.0)}.get(d, pose0).astype(np.float32)
    if d == "pose NaN":
        pose = pose.copy()
        pose[c["seed"] % 48] = np.nan
    shape = np.full(16 if d == "shape 16" else 10, c["shape_values"], np.float32)
    tsl = trans0 + np.float32([0, np.inf, 0]) if d == "tsl inf" else trans0
    key = {"key int64": np.array([0, c["seed"]], np.int64), "key (3,)": np.zeros(3, np.uint32),
           "key int": c["seed"]}.get(d, None if c["key_kind"] == "none" else jax.random.PRNGKey(c["seed"]))
    knobs = None
    if d in ("knob NaN", "knob inf"):
        knobs = api.default_knobs(step_size=np.nan if d == "knob NaN" else np.inf)
    elif c["knob"] is not None:
        knobs = api.default_knobs(**{c["knob"]: c["knob_value"]})
    num_grasps = {"num_grasps 0": 0, "num_grasps 2.7": 2.7, "num_grasps True": True}.get(d, K)
    return params, cloud, {"pose": pose, "shape": shape, "tsl": tsl}, key, knobs, num_grasps


@given(case=sample_case())
def test_sample_returns_finite_grasps_or_names_the_problem(demo, case):
    c = case
    try:
        params, cloud, mano, key, knobs, num_grasps = _build(demo, c)  # default_knobs checks its values
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            r = hgd_jax.sample(params, cloud, mano, key, num_grasps=num_grasps, config=CFG, knobs=knobs,
                               on_nonfinite=c["policy"], on_fallback=c["policy"])
    except api.SampleError as e:  # the documented error for unusable results: a policy said "error"
        event("SampleError")
        assert c["policy"] == "error" and c["defect"] is None, str(e)
        assert "not finite" in str(e) or "same frame" in str(e), str(e)
        return
    except ValueError as e:
        event("refused")
        assert c["defect"] is not None, f"a correct call was refused: {e}"
        assert DEFECTS[c["defect"]] in str(e), (c["defect"], str(e))
        return
    assert c["defect"] is None, f"{c['defect']} was accepted"
    event("sampled" + ("" if bool(np.all(np.asarray(r.ok))) else " (flagged)"))
    assert r.grasps.shape == (K, 4, 4) and r.loss.shape == (K,) and r.finite.shape == (K,)
    finite = np.asarray(r.finite)
    np.testing.assert_array_equal(finite, np.all(np.isfinite(np.asarray(r.grasps)), axis=(1, 2))
                                  & np.isfinite(np.asarray(r.loss)))
    if c["policy"] == "error":
        assert finite.all()
    if finite.all():
        assert bool(jnp.all(se3.is_rigid(r.grasps, atol=1e-3)))
    assert bool(r.fallback) == (int(r.source) == 1)
    if c["policy"] == "error":
        assert not bool(r.fallback)


def test_a_good_call_is_good(demo):
    params, cloud, pose, trans = demo
    r = hgd_jax.sample(params, cloud, {"pose": pose, "shape": np.zeros(10), "tsl": trans}, jax.random.PRNGKey(0),
                       num_grasps=K, config=CFG)
    assert np.all(np.asarray(r.ok)) and int(r.num_contacts) > 0


# --- make_sample_fn under jit(vmap) ------------------------------------------------------------------------

B = 2


@pytest.fixture(scope="module")
def batched():
    return jax.jit(jax.vmap(api.make_sample_fn(CFG, K), in_axes=(None, 0, 0, 0, None, None)))


@given(scale=st.lists(SCALES, min_size=B, max_size=B), special=st.lists(SPECIALS, min_size=B, max_size=B),
       shift=st.lists(st.floats(-3, 3), min_size=B, max_size=B), step=st.sampled_from([1e-3, 0.1, 1e4]))
def test_jit_vmap_flags_what_it_cannot_raise(demo, batched, scale, special, shift, step):
    # inside jit nothing can raise on values: every non-finite grasp is flagged (finite False) and
    # every hand that touches nothing is flagged (fallback)
    params, cloud0, pose, trans = demo
    clouds = np.stack([cloud0 * s + np.float32(d) for s, d in zip(scale, shift)]).astype(np.float32)
    for b, v in enumerate(special):
        if v is not None:
            clouds[b, b % N, 1] = v
    manos = mano_lib.ManoParams(jnp.asarray(np.stack([pose] * B)), jnp.zeros((B, 10)), jnp.asarray(np.stack([trans] * B)))
    r = batched(params, jnp.asarray(clouds), manos, jax.random.split(jax.random.PRNGKey(0), B),
                api.default_knobs(step_size=step), api.resolve_hand(CFG))
    g, loss, finite = np.asarray(r.grasps), np.asarray(r.loss), np.asarray(r.finite)
    np.testing.assert_array_equal(finite, np.all(np.isfinite(g), axis=(2, 3)) & np.isfinite(loss))
    for b, v in enumerate(special):
        if v is not None:
            assert not finite[b].any()  # a NaN / inf point reaches every grasp: all flagged
    np.testing.assert_array_equal(np.asarray(r.fallback), np.asarray(r.source) == 1)
    assert g.shape == (B, K, 4, 4)


# --- the simulator check's input validation -----------------------------------------------------------------

@st.composite
def poses_case(draw):
    n = draw(st.integers(0, 6))
    shape = draw(st.sampled_from([(n, 4, 4)] * 4 + [(4, 4), (n, 3, 4), (n, 4), (n, 4, 4, 1)]))
    rots = Rotation.random(max(n, 1), random_state=draw(st.integers(0, 1000))).as_matrix()
    p = np.tile(np.eye(4), (max(n, 1), 1, 1))
    p[:, :3, :3] = rots
    p[:, :3, 3] = draw(st.floats(-2, 2))
    p = p[:n] if shape != (4, 4) else p[0]
    defect = draw(st.sampled_from([None] * 3 + ["nan", "inf", "scale", "mirror", "row"]))
    applied = bool(p.size and defect)
    if applied:
        q = p.reshape(-1, 4, 4) if p.ndim >= 2 and p.shape[-2:] == (4, 4) else None
        if q is not None:
            q = q.copy()
            if defect == "nan":
                q[0, 0, 3] = np.nan
            elif defect == "inf":
                q[0, 1, 1] = np.inf
            elif defect == "scale":
                q[0, :3, :3] *= 1.1
            elif defect == "mirror":
                q[0, :3, 0] *= -1
            else:
                q[0, 3, 0] = 0.5
            p = q.reshape(p.shape)
    if shape not in ((n, 4, 4), (4, 4)):
        p = np.resize(p, shape)
    return p, shape in ((n, 4, 4), (4, 4)) and not applied


@given(case=poses_case(), n_objects=st.integers(1, 3), index_kind=st.sampled_from(["ok", "ok", "neg", "big",
                                                                                       "float", "shape"]))
def test_sim_check_validates_or_names_the_problem(case, n_objects, index_kind):
    poses, good = case
    try:
        p = protocol.validate_poses(poses)
    except ValueError as e:
        assert not good and "poses" in str(e), str(e)
        return
    assert good, f"accepted bad poses of shape {np.shape(poses)}"
    assert p.ndim == 3 and p.shape[1:] == (4, 4) and p.dtype == np.float64 and np.all(np.isfinite(p))
    assert np.all(np.asarray(se3.is_rigid(jnp.asarray(p), atol=1e-3)))
    n = len(p)
    idx = {"ok": np.arange(n) % n_objects, "neg": np.full(n, -1), "big": np.full(n, n_objects),
           "float": np.zeros(n, float), "shape": np.zeros(n + 1, int)}[index_kind]
    try:
        oi = protocol.validate_obj_index(idx, n, n_objects)
    except ValueError as e:
        assert index_kind != "ok" and "obj_index" in str(e), str(e)
        return
    assert oi.shape == (n,) and np.all((oi >= 0) & (oi < n_objects))
    assert index_kind == "ok" or n == 0


def test_check_grasps_refuses_before_building(monkeypatch):
    # the host entry point validates before the (slow) model build: no scene is built for bad poses
    def no_build(*a, **k):
        raise AssertionError("built before validating")

    monkeypatch.setattr(protocol, "_Scene", no_build)
    from hgd_jax import sim
    from hgd_jax.shapes import CompoundObject, Primitive
    box = CompoundObject("box", "box", (Primitive("box", (0.02, 0.02, 0.04)),))
    with pytest.raises(ValueError, match="poses"):
        sim.check_grasps(box, np.full((2, 4, 4), np.nan))


@given(field=st.sampled_from(sorted(sim_config.SimConfig.__dataclass_fields__)),
       value=st.sampled_from(["0", "-1", "nan", "inf", "1e9", "abc", "1,2", "0.5", "true", ""]))
def test_sim_config_overrides_parse_or_name_the_field(field, value):
    try:
        k, v = sim_config.parse_override(f"{field}={value}")
        cfg = sim_config.default_config(**{k: v})
    except ValueError as e:
        assert field in str(e) or "SimConfig" in str(e), str(e)
        return
    assert getattr(cfg, field) == v  # NaN is never accepted (it equals nothing)
