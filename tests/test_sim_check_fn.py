"""The pure MJX check (hgd_jax.sim.make_check_fn) inside other JAX code: jit(vmap(...)) over objects
x grasps gives GraspChecker.check's results, and the object index may be a traced value."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import sim
from tests.test_sim import BAR, BOX, SIDE, TOP_DOWN_X, TOP_DOWN_Y, grasp

# the same 8 grasps on each object: successes, misses, collisions and slips between them
POSES8 = np.stack([grasp(TOP_DOWN_X, [0, 0, 0]), grasp(TOP_DOWN_X, [0, 0.10, 0]), grasp(TOP_DOWN_X, [0, 0, -0.044]),
                   grasp(TOP_DOWN_Y, [0, 0, 0]), grasp(TOP_DOWN_Y, [0.148, 0, 0]), grasp(SIDE, [0, 0, 0.01]),
                   grasp(TOP_DOWN_X @ np.diag([-1.0, -1.0, 1.0]), [0, 0, 0]), grasp(TOP_DOWN_Y, [0.10, 0, 0])])
POSES = np.stack([POSES8, POSES8])  # (2 objects, 8 grasps, 4, 4)
IDX = np.repeat(np.arange(2)[:, None], 8, 1)  # (2, 8): row i on object i


@pytest.fixture(scope="module")
def checker():
    return sim.make_checker([BOX, BAR], sim.default_config(chunk_size=8))


@pytest.fixture(scope="module")
def host(checker):
    r = checker.check(IDX.ravel(), POSES.reshape(-1, 4, 4))
    return jax.tree_util.tree_map(lambda x: x.reshape(2, 8), r)


@pytest.fixture(scope="module")
def composed(checker):
    """One jitted function over (objects, grasps): the whole result and each row's success rate."""
    check = checker.check_fn

    def run(idx, poses):
        r = jax.vmap(check)(idx, poses)
        return r, jnp.mean(r.outcome == sim.SUCCESS, axis=1)

    return jax.jit(run)


def test_jit_vmap_equals_the_host_checker(composed, host):
    r, rate = composed(jnp.asarray(IDX), jnp.asarray(POSES, jnp.float32))
    assert isinstance(r, sim.GraspResult) and r.outcome.shape == (2, 8) and r.outcome.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(r.outcome), host.outcome)
    for name in sim.GraspResult._fields[1:]:
        # the host packs the non-colliding grasps into its own chunks, so float32 roundoff differs;
        # the shaking's contact dynamics amplify it to mm / mrad (1.7 mrad of rotation in a held
        # grasp on an AMD EPYC CPU with jaxlib 0.10.2); until the shaking the fields agree to 0.1 mm
        tol = dict(rtol=1e-2, atol=3e-3) if name.endswith("shaking") else dict(rtol=0, atol=1e-4)
        np.testing.assert_allclose(np.asarray(getattr(r, name)), getattr(host, name), err_msg=name, **tol)
    np.testing.assert_allclose(np.asarray(rate), np.mean(host.outcome == sim.SUCCESS, axis=1))
    # the grasps test something: several outcomes, and the two objects differ on some grasps
    assert len(set(host.outcome.ravel().tolist())) >= 3
    assert np.any(host.outcome[0] != host.outcome[1])


def test_traced_object_index(composed, host):
    # the same compiled function with the objects swapped: the rows swap, no new compilation
    composed(jnp.asarray(IDX), jnp.asarray(POSES, jnp.float32))
    n = composed._cache_size()
    r, rate = composed(jnp.asarray(IDX[::-1]), jnp.asarray(POSES, jnp.float32))
    assert composed._cache_size() == n
    np.testing.assert_array_equal(np.asarray(r.outcome), host.outcome[::-1])
    np.testing.assert_allclose(np.asarray(r.penetration), host.penetration[::-1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(rate), np.mean(host.outcome == sim.SUCCESS, axis=1)[::-1])


def test_checker_fn_is_the_pure_fn(checker):
    assert checker.check_fn.n_objects == 2 and checker.check_fn.config == checker.config
    assert sim.make_check_fn([BOX], sim.default_config(chunk_size=8)).n_objects == 1


def test_bad_input_raises_at_trace_time(checker):
    check = checker.check_fn
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        check(jnp.zeros(8, jnp.int32), jnp.zeros((8, 3, 4)))
    with pytest.raises(ValueError, match="integer"):
        check(jnp.zeros(8), jnp.zeros((8, 4, 4)))
    with pytest.raises(ValueError, match="broadcast"):
        check(jnp.zeros(3, jnp.int32), jnp.zeros((8, 4, 4)))
    with pytest.raises(ValueError, match="at least one object"):
        sim.make_check_fn([])
    with pytest.raises(ValueError, match="CompoundObject"):
        sim.make_check_fn([np.zeros(3)])
    with pytest.raises(ValueError, match="SimConfig"):
        sim.make_check_fn([BOX], {"chunk_size": 8})



def _array_bytes(v) -> int:
    aval = v.aval
    return int(np.prod(aval.shape, dtype=np.int64)) * aval.dtype.itemsize if hasattr(aval, "dtype") else 0


def _largest(jaxpr) -> int:
    """Bytes of the largest array any equation of ``jaxpr`` makes, nested jaxprs included."""
    import jax.extend
    return max([_array_bytes(v) for e in jaxpr.eqns for v in e.outvars]
               + [_largest(sub) for e in jaxpr.eqns for sub in jax.extend.core.jaxprs_in_params(e.params)] + [0])


def test_large_batches_run_in_chunks_of_the_config_size(checker):
    # 32 grasps with chunk_size 8: inside the pure check a lax.map over 4 chunks of 8 runs the
    # protocol, and outside it no array is larger than the poses (traced only, not compiled)
    many = jax.make_jaxpr(checker.check_fn)(jnp.zeros(32, jnp.int32), jnp.tile(jnp.eye(4), (32, 1, 1)))
    scans = [e for e in many.jaxpr.eqns if e.primitive.name == "scan"]
    assert [e.params["length"] for e in scans] == [4]
    body = scans[0].params["jaxpr"].jaxpr
    assert body.outvars[0].aval.shape == (8,)  # one chunk's outcomes per step
    outside = max(_array_bytes(v) for e in many.jaxpr.eqns if e is not scans[0] for v in e.outvars)
    assert outside <= 32 * 4 * 4 * 4  # the float32 poses
    assert _largest(body) > 10 * outside  # the simulation state lives in the body
    assert many.out_avals[0].shape == (32,)


def test_new_small_batch_sizes_do_not_recompile(checker, host):
    # batches of 1 .. 8 grasps all run padded to one chunk of 8 (protocol.MIN_CHUNK), the prescreen
    # and the protocol alike: no compilation after the first, and the real grasps' results unchanged
    from hgd_jax.sim import protocol
    coll = np.repeat(POSES8[2:3], 5, 0)  # palm through the box: only the prescreen runs
    first = checker.check(np.zeros(2, int), coll[:2])
    sizes = protocol._start_penetration._cache_size(), protocol._chunk._cache_size()
    for n in (1, 3, 5):
        r = checker.check(np.zeros(n, int), coll[:n])
        assert r.outcome.tolist() == [sim.COLLISION] * n
        np.testing.assert_array_equal(r.penetration[:2], first.penetration[:min(n, 2)])
    r = checker.check(IDX[0, :3], POSES8[:3])  # 2 free grasps of object 0 (the host fixture compiled the chunk of 8)
    np.testing.assert_array_equal(r.outcome, host.outcome[0, :3])
    assert (protocol._start_penetration._cache_size(), protocol._chunk._cache_size()) == sizes


def test_check_grasps_validates_before_building(monkeypatch):
    # a NaN pose is refused at once, before the (slow) model build and compilation
    from hgd_jax.sim import protocol

    def no_build(*a, **k):
        raise AssertionError("the checker was built before the poses were validated")

    monkeypatch.setattr(protocol, "_Scene", no_build)
    bad = POSES8[:2].copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sim.check_grasps(BOX, bad)
    with pytest.raises(ValueError, match=r"\(B, 4, 4\)"):
        sim.check_grasps(BOX, np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="rigid"):
        sim.check_grasps(BOX, np.zeros((2, 4, 4)))


def test_the_start_state_does_not_depend_on_the_model_that_seeded_d0():
    # _Scene seeds d0 with its last model (so padded checkers share one compiled forward); the
    # first object's start state must be what it is when d0 comes from its own model
    from hgd_jax.sim import mjx_adapter, protocol

    scene = protocol._Scene([BOX, BAR], sim.default_config(chunk_size=8))
    m = mjx_adapter.put_model(scene.mj_models[0])
    own = protocol._forward(m, mjx_adapter.make_data(m))
    start = jax.jit(protocol._start_state, static_argnums=2)
    q = np.array([0.9, 0.1, 0.3, 0.3])
    pos, quat = jnp.array([0.0, 0.0, 0.1]), jnp.asarray(q / np.linalg.norm(q))
    a, pa = start(m, scene.d0, scene.index, pos, quat)
    b, pb = start(m, own, scene.index, pos, quat)
    assert not np.array_equal(np.asarray(scene.d0.qacc), np.asarray(own.qacc))  # the two seeds differ
    np.testing.assert_array_equal(pa, pb)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
