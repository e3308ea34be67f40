"""Vector-Neuron PointNet object encoder (Deng et al. 2021), SO(3)-equivariant.

Features are lists of 3-vectors: shape (..., C, 3).  Every layer commutes with a
rotation R of the input cloud (features rotate as ``F @ R.T``), the invariant read-out
does not change at all.  The cloud is expected centred (its mean subtracted) and in
network units (metres x 8, see :mod:`hgd_jax.diffusion.score_matching`).

Layers:
- VN-linear: mixes channels, ``(C_in, 3) -> (C_out, 3)`` with a (C_out, C_in) matrix.
- VN-LeakyReLU: a learned direction k per channel; the part of q pointing against k is
  removed (scaled by the negative slope).
- VN pooling: mean over points (equivariant).
- Local features: for each point its k nearest neighbours give the edge vectors
  ``[x_j - x_i, x_i, x_j x x_i]`` (VN-DGCNN style), averaged after a VN layer; with
  ``knn = 0`` the point alone gives ``[x, |x| x, |x|^2 x]``.
- Invariant read-out: ``E @ F.T`` with F = VN-linear(E) a learned 3-vector frame.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

Params = dict


@dataclasses.dataclass(frozen=True)
class VNConfig:
    hidden: int = 64  # vector channels in the point layers
    latent: int = 44  # vector channels of the object latent (44 x 3 = 132, the authors' size)
    knn: int = 16  # neighbours for the local edge features (0: per-point features only)
    negative_slope: float = 0.2


def _vn_linear_init(key, c_in, c_out):
    # He-style scale: keeps vector norms O(1) through the stack (VN-ReLU halves the energy)
    return {"w": math.sqrt(2.0 / c_in) * jax.random.normal(key, (c_out, c_in), jnp.float32)}


def vn_linear(p: Params, x: jax.Array) -> jax.Array:
    """(..., C_in, 3) -> (..., C_out, 3)."""
    return jnp.einsum("oc,...cd->...od", p["w"], x)


def _vn_block_init(key, c_in, c_out):
    k1, k2 = jax.random.split(key)
    return {"lin": _vn_linear_init(k1, c_in, c_out), "dir": _vn_linear_init(k2, c_in, c_out)}


def vn_block(p: Params, x: jax.Array, negative_slope: float) -> jax.Array:
    """VN-linear followed by VN-LeakyReLU. (..., C_in, 3) -> (..., C_out, 3)."""
    q = vn_linear(p["lin"], x)  # (..., C_out, 3)
    k = vn_linear(p["dir"], x)  # (..., C_out, 3)
    dot = jnp.sum(q * k, -1, keepdims=True)  # (..., C_out, 1)
    k2 = jnp.sum(k * k, -1, keepdims=True)  # (..., C_out, 1)
    neg = jnp.where(dot < 0, dot / (k2 + 1e-6), 0.0)
    return q - (1.0 - negative_slope) * neg * k  # (..., C_out, 3)


def _knn_edges(x: jax.Array, k: int) -> jax.Array:
    """Edge features of each point and its k nearest neighbours. x: (N, 3) -> (N, k, 3, 3)."""
    d2 = jnp.sum(jnp.square(x[:, None, :] - x[None, :, :]), -1)  # (N, N)
    _, idx = jax.lax.top_k(-d2, k + 1)  # (N, k+1), first is the point itself
    nb = x[idx[:, 1:]]  # (N, k, 3)
    xi = jnp.broadcast_to(x[:, None, :], nb.shape)  # (N, k, 3)
    return jnp.stack([nb - xi, xi, jnp.cross(nb, xi)], -2)  # (N, k, 3, 3)


def init(key: jax.Array, cfg: VNConfig = VNConfig()) -> Params:
    ks = jax.random.split(key, 5)
    c_in = 3
    return {
        "edge": _vn_block_init(ks[0], c_in, cfg.hidden),
        "point": _vn_block_init(ks[1], cfg.hidden, cfg.hidden),
        "global": _vn_block_init(ks[2], 2 * cfg.hidden, cfg.hidden),
        "latent": _vn_linear_init(ks[3], cfg.hidden, cfg.latent),
        "frame": _vn_linear_init(ks[4], cfg.latent, 3),
    }


def apply(p: Params, cloud: jax.Array, cfg: VNConfig = VNConfig()) -> dict[str, jax.Array]:
    """Encode one centred cloud (N, 3) [network units].

    Returns ``equivariant`` (latent, 3) vectors that rotate with the cloud, and
    ``invariant`` (latent * 3,) features that do not change under rotation.
    """
    s = cfg.negative_slope
    if cfg.knn > 0:
        k = min(cfg.knn, cloud.shape[0] - 1)
        e = _knn_edges(cloud, k)  # (N, k, 3, 3)
        h = jnp.mean(vn_block(p["edge"], e, s), axis=1)  # (N, H, 3)
    else:
        # no neighbours: radial powers keep the first layer non-linear in x (a purely
        # linear first layer would average to zero over a centred cloud)
        r = jnp.linalg.norm(cloud, axis=-1, keepdims=True)  # (N, 1)
        e = jnp.stack([cloud, r * cloud, r * r * cloud], -2)  # (N, 3, 3)
        h = vn_block(p["edge"], e, s)  # (N, H, 3)
    h = vn_block(p["point"], h, s)  # (N, H, 3)
    g = jnp.broadcast_to(jnp.mean(h, 0, keepdims=True), h.shape)  # (N, H, 3)
    h = vn_block(p["global"], jnp.concatenate([h, g], -2), s)  # (N, H, 3)
    lat = jnp.mean(vn_linear(p["latent"], h), 0)  # (L, 3)  VN mean pooling
    frame = vn_linear(p["frame"], lat)  # (3, 3) rows rotate with the cloud
    inv = lat @ frame.T  # (L, 3)  rotation-invariant
    return {"equivariant": lat, "invariant": inv.reshape(-1)}
