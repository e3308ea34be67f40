"""Bounded memory for large requests: hgd_jax.sample runs more grasps than
SampleConfig.grasps_per_chunk as equal chunks inside its one jitted call (lax.map), so the
compiled program's working memory is that of one chunk whatever num_grasps is; chunk i is the
unchunked sample with key split(key, C)[i]."""
import dataclasses

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import hgd_jax
from hgd_jax import api
from hgd_jax.diffusion.langevin import SamplerConfig
from hgd_jax.nn import score_network as model

TINY = model.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16, mlp_hidden=16,
                          vn=model.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))
CHUNKED = api.SampleConfig(model=TINY, sampler=SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2),
                           grasps_per_chunk=4)
WHOLE = dataclasses.replace(CHUNKED, grasps_per_chunk=api.DEFAULT_GRASPS_PER_CHUNK)


@pytest.fixture(scope="module")
def inputs():
    """(params, cloud, mano, hand, knobs); random parameters (not the zero-initialised
    output layers of model.init), so the score is nonzero and the chains move."""
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: (0.2 * rng.normal(size=s.shape)).astype(s.dtype),
                                    api._param_template(TINY))
    cloud = (rng.normal(size=(32, 3)) * 0.03).astype(np.float32)
    mano = api._as_mano({"pose": np.zeros(48, np.float32), "shape": np.zeros(10, np.float32),
                         "tsl": np.array([0.0, 0.0, 0.05], np.float32)})
    return params, jnp.asarray(cloud), mano, api.resolve_hand(CHUNKED), api.default_knobs()


def compiled(inputs, config, n, num_keep=None):
    """The compiled program of :func:`hgd_jax.api.make_sample_fn` (what hgd_jax.sample runs)."""
    params, cloud, mano, hand, knobs = inputs
    return jax.jit(api.make_sample_fn(config, n, num_keep)).lower(
        params, cloud, mano, jax.random.PRNGKey(0), knobs, hand).compile()


@pytest.fixture(scope="module")
def one_chunk(inputs):
    return compiled(inputs, WHOLE, 4)


@pytest.fixture(scope="module")
def chunked(inputs):
    """512 grasps in 128 chunks of 4, all kept, sorted by loss over all chunks."""
    return compiled(inputs, CHUNKED, 512, num_keep=512)


def test_chunking_rule():
    assert api.chunking(8, 4) == (2, 4)
    assert api.chunking(10000, 1024) == (10, 1000)  # equal chunks, none over the limit
    assert api.chunking(9, 4) == (3, 3) and api.chunking(3, 4) == (1, 3)
    with pytest.raises(ValueError, match="grasps_per_chunk"):
        api.SampleConfig(grasps_per_chunk=0)
    with pytest.raises(ValueError, match="grasps_per_chunk"):
        api.SampleConfig(grasps_per_chunk=2.5)


def test_chunked_equals_the_unchunked_samples_of_its_keys(inputs, one_chunk, chunked):
    params, cloud, mano, hand, knobs = inputs
    key = jax.random.PRNGKey(1)
    big = chunked(params, cloud, mano, key, knobs, hand)
    parts = [one_chunk(params, cloud, mano, k, knobs, hand) for k in jax.random.split(key, 128)]
    assert big.grasps.shape == (512, 4, 4)
    loss = np.concatenate([np.asarray(p.loss) for p in parts])
    np.testing.assert_array_equal(np.asarray(big.index), np.argsort(loss, kind="stable"))
    for name in ("grasps", "region_distance", "angle", "loss", "penetration"):
        want = np.concatenate([np.asarray(getattr(p, name)) for p in parts])[np.asarray(big.index)]
        np.testing.assert_array_equal(np.asarray(getattr(big, name)), want, err_msg=name)
    assert len({np.asarray(g).tobytes() for g in big.grasps}) == 512  # the chunks drew different chains
    assert np.all(np.isfinite(np.asarray(big.grasps)))


def _scans(jaxpr):
    """(length, leading dims of the body's outputs) of every scan in a jaxpr, nested ones included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            out.append((eqn.params["length"], eqn.params["jaxpr"]))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            out.extend(_scans(sub))
    return out


def test_the_jitted_call_maps_over_chunks_of_the_fixed_size(inputs):
    params, cloud, mano, hand, knobs = inputs
    jaxpr = jax.make_jaxpr(api.make_sample_fn(CHUNKED, 64))(params, jnp.asarray(cloud), mano,
                                                             jax.random.PRNGKey(0), knobs, hand).jaxpr
    outer = [(n, body) for n, body in _scans(jaxpr) if n == 16]  # 64 grasps = 16 chunks of 4
    assert outer, [n for n, _ in _scans(jaxpr)]
    assert outer[0][1].jaxpr.outvars[0].aval.shape == (4, 4, 4)  # one chunk's grasps per iteration


def test_memory_is_that_of_one_chunk(inputs, one_chunk, chunked):
    """XLA's own memory analysis of the compiled programs: the working memory (temp buffers) of
    512 grasps in chunks of 4 is that of one chunk's program; one batch of 512 needs more."""
    temp = lambda c: c.memory_analysis().temp_size_in_bytes  # noqa: E731
    chunk, many, whole = temp(one_chunk), temp(chunked), temp(compiled(inputs, WHOLE, 512, num_keep=512))
    assert many <= 1.2 * chunk, (chunk, many)
    assert whole > 1.5 * many, (many, whole)
