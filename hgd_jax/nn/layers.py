"""Neural-network layers as pure ``init`` / ``apply`` pairs on plain dict pytrees.

Each layer is two functions: ``*_init(key, ...) -> params`` and
``*(params, x, ...) -> y``.  Parameters are nested dicts of arrays, so they can be
saved, averaged (EMA) and sharded like any pytree.  No state, nothing mutated.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Params = dict


def dense_init(key: jax.Array, d_in: int, d_out: int, *, zero: bool = False, bias: bool = True) -> Params:
    """Linear layer. Weights: Xavier-uniform (as DiT), or exactly zero when ``zero``."""
    if zero:
        w = jnp.zeros((d_in, d_out), jnp.float32)
    else:
        lim = math.sqrt(6.0 / (d_in + d_out))
        w = jax.random.uniform(key, (d_in, d_out), jnp.float32, -lim, lim)
    p = {"w": w}
    if bias:
        p["b"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense(p: Params, x: jax.Array) -> jax.Array:
    y = x @ p["w"]
    return y + p["b"] if "b" in p else y


def layer_norm_init(d: int) -> Params:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def layer_norm(p: Params | None, x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """LayerNorm over the last axis; ``p=None`` gives the affine-free version DiT uses."""
    mu = jnp.mean(x, -1, keepdims=True)
    var = jnp.mean(jnp.square(x - mu), -1, keepdims=True)
    y = (x - mu) * jax.lax.rsqrt(var + eps)
    if p is None:
        return y
    return y * p["scale"] + p["bias"]


def mlp_init(key: jax.Array, sizes: list[int], *, zero_last: bool = False) -> Params:
    """MLP with layer sizes ``[d_in, h1, ..., d_out]``."""
    keys = jax.random.split(key, len(sizes) - 1)
    n = len(sizes) - 1
    return {
        f"l{i}": dense_init(k, sizes[i], sizes[i + 1], zero=zero_last and i == n - 1)
        for i, k in enumerate(keys)
    }


def mlp(p: Params, x: jax.Array, act=jax.nn.gelu) -> jax.Array:
    n = len(p)
    for i in range(n):
        x = dense(p[f"l{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


def attention_init(key: jax.Array, d: int) -> Params:
    kq, ko = jax.random.split(key)
    return {"qkv": dense_init(kq, d, 3 * d), "out": dense_init(ko, d, d)}


def attention(p: Params, x: jax.Array, num_heads: int) -> jax.Array:
    """Multi-head self-attention over tokens, softmax(Q K^T / sqrt(d_head)) V per head
    (:func:`jax.nn.dot_product_attention`). x: (..., G, D) -> (..., G, D)."""
    *batch, g, d = x.shape
    hd = d // num_heads
    qkv = dense(p["qkv"], x).reshape(-1, g, 3, num_heads, hd)  # (B, G, 3, H, hd), B = prod(batch)
    y = jax.nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2])  # (B, G, H, hd)
    return dense(p["out"], y.reshape(*batch, g, d))  # (..., G, D)


def sinusoidal_embedding(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """Transformer sinusoidal embedding of a scalar (DiT's timestep embedding). (...,) -> (..., dim)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)  # (half,)
    args = jnp.asarray(t, jnp.float32)[..., None] * freqs  # (..., half)
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], -1)  # (..., 2 half)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], -1)
    return emb
