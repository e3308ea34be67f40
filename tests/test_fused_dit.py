"""The fused Pallas DiT kernel (hgd_jax.nn.fused_dit), in interpret mode on the CPU, equals
model.apply_conditioned; it also lowers to one Triton kernel for CUDA (no GPU needed)."""
import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.nn import fused_dit
from hgd_jax.nn import score_network as model

CONFIGS = {
    "paper": model.ModelConfig(),  # width 128, 8 heads (hd 16), 30 tokens -> 32
    "small": model.small_config(num_heads=2),  # width 32, hd 16, 12 tokens -> 16
}


def _xla(cfg):
    """The config with the plain-XLA forward (model.py may dispatch on cfg.kernel)."""
    return dataclasses.replace(cfg, kernel="xla") if hasattr(cfg, "kernel") else cfg


@functools.lru_cache(maxsize=None)
def _random_params(cfg, seed, scale=0.1):
    """model.init's tree with every leaf random (a fresh adaLN-Zero model outputs exactly 0)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: model.init(k, cfg), jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(scale * rng.standard_normal(a.shape), a.dtype), shapes)


@functools.lru_cache(maxsize=None)
def _condition(cfg):
    return jax.jit(lambda p, f, t: model.condition(p, f, t, cfg))


def _inputs(cfg, p, b, batched, seed):
    rng = np.random.default_rng(seed)
    obj_feat = jnp.asarray(rng.standard_normal(cfg.width), jnp.float32)  # (D,) as model.encode_object
    t = jnp.asarray(rng.uniform(size=b) if batched else 0.4, jnp.float32)  # (B,) or ()
    cond = _condition(cfg)(p, obj_feat, t)  # leaves (B, .) or (.,)
    rot = jax.vmap(se3.so3_exp)(jnp.asarray(rng.standard_normal((b, 3)), jnp.float32))  # (B, 3, 3)
    trans = jnp.asarray(rng.standard_normal((b, 3)), jnp.float32)  # (B, 3)
    return cond, rot, trans


@functools.lru_cache(maxsize=None)
def _ref(cfg):
    c = _xla(cfg)
    return jax.jit(lambda p, cond, r, t: model.apply_conditioned(p, cond, r, t, c))


@functools.lru_cache(maxsize=None)
def _fused(cfg):
    return jax.jit(lambda p, cond, r, t: fused_dit.fused_apply_conditioned(p, cond, r, t, cfg, interpret=True))


def _close(out, ref):
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5 * float(np.abs(ref).max()))


@pytest.mark.parametrize("name,b,batched", [("paper", 1, False), ("paper", 3, True),
                                            ("small", 5, False), ("small", 5, True)])
def test_matches_apply_conditioned(name, b, batched):
    cfg = CONFIGS[name]
    p = _random_params(cfg, 1)
    cond, rot, trans = _inputs(cfg, p, b, batched, 2)
    ref = _ref(cfg)(p, cond, rot, trans)
    out = _fused(cfg)(p, cond, rot, trans)
    chex.assert_shape(out, (b, 6))
    chex.assert_type(out, jnp.float32)
    chex.assert_tree_all_finite(out)
    assert float(np.abs(ref).max()) > 0.1  # the random model is far from the zero init
    _close(out, ref)


def test_vmap_over_objects_equals_loop():
    cfg, b = CONFIGS["small"], 3
    p = _random_params(cfg, 3)
    per_obj = [_inputs(cfg, p, b, False, 10 + i) for i in range(2)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *per_obj)
    f = lambda cond, r, t: fused_dit.fused_apply_conditioned(p, cond, r, t, cfg, interpret=True)
    out = jax.jit(jax.vmap(f))(*stacked)  # (2, B, 6)
    chex.assert_shape(out, (2, b, 6))
    for i, args in enumerate(per_obj):
        _close(out[i], jax.jit(f)(*args))
        _close(out[i], _ref(cfg)(p, *args))


def test_far_grasps_finite_and_zero_output_layer_gives_zero():
    cfg = CONFIGS["paper"]
    p = _random_params(cfg, 4)
    cond, rot, trans = _inputs(cfg, p, 2, True, 4)
    out = _fused(cfg)(p, cond, rot, trans * 100.0)  # far-off grasps: big tokens, padded rows
    chex.assert_tree_all_finite(out)
    _close(out, _ref(cfg)(p, cond, rot, trans * 100.0))
    zero_out = {**p, "final": {**p["final"], "out": jax.tree_util.tree_map(jnp.zeros_like, p["final"]["out"])}}
    np.testing.assert_array_equal(_fused(cfg)(zero_out, cond, rot, trans), np.zeros((2, 6), np.float32))


def test_supported():
    assert fused_dit.supported(CONFIGS["paper"])
    assert fused_dit.supported(CONFIGS["small"])
    assert not fused_dit.supported(model.small_config())  # 4 heads of width 32: hd 8 < 16
    assert not fused_dit.supported(model.ModelConfig(backbone="mlp"))
    assert not fused_dit.supported(model.ModelConfig(compute_dtype="bfloat16"))
    assert not fused_dit.supported(model.ModelConfig(width=96, num_heads=6))  # width not 2^k
    with pytest.raises(ValueError):
        fused_dit.fused_apply_conditioned({}, {}, jnp.eye(3)[None], jnp.zeros((1, 3)),
                                          model.ModelConfig(backbone="mlp"), interpret=True)


def test_model_dispatches_to_the_kernel():
    cfg = dataclasses.replace(CONFIGS["small"], kernel="pallas")
    p = _random_params(cfg, 5)
    cond, rot, trans = _inputs(cfg, p, 2, False, 6)
    out = jax.jit(lambda p, c, r, t: model.apply_conditioned(p, c, r, t, cfg))(p, cond, rot, trans)
    _close(out, _ref(cfg)(p, cond, rot, trans))


@pytest.mark.parametrize("vmapped", [False, True])
def test_lowers_to_one_triton_kernel_for_cuda(vmapped):
    """Pallas -> Triton IR lowering (no GPU needed; Triton's own compile is not run here)."""
    cfg, b = CONFIGS["paper"], 2
    p = _random_params(cfg, 0)
    cond, rot, trans = _inputs(cfg, p, b, False, 7)
    f = lambda cond, r, t: fused_dit.fused_apply_conditioned(p, cond, r, t, cfg, interpret=False)
    args = (cond, rot, trans)
    if vmapped:
        f = jax.vmap(f)
        args = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), args)
    try:
        lowered = jax.jit(f).trace(*args).lower(lowering_platforms=("cuda",))
    except TypeError as e:  # an API without cross-platform lowering
        pytest.skip(f"no cross-platform lowering: {e}")
    txt = lowered.as_text()
    assert txt.count("__gpu$xla.gpu.triton") == 1
    assert "num_warps = %d" % fused_dit.NUM_WARPS in txt
