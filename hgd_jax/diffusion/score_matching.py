"""Noise on SE(3), network units and the denoising-score-matching loss.

Network units: the object cloud is centred on its mean and every length is multiplied
by ``trans_scale`` (8, as the authors' code), so 0.1 m becomes 0.8.  Grasps are given to
the network as (R, t') with t' = trans_scale * (t - cloud_mean).

Noise (SE(3)-DiffusionFields): at diffusion time t in (0, 1] the noise level is
``sigma(t) = sqrt((0.5^(2t) - 1) / (2 ln 0.5))`` (sigma(1) = 0.736, sigma(1e-3) = 0.0316).
A clean grasp (R, t') is perturbed by a 6-vector eps ~ N(0, I) in the Lie algebra:
``R~ = Exp(sigma * eps_rot) R`` (rotation applied on the left, world frame) and
``t~' = t' + sigma * eps_trans`` (network units).  The score of that kernel with respect
to a left perturbation of the noisy grasp is -eps / sigma; the network is trained to
predict -eps (so score = output / sigma):

    L_dsm = E_t,eps || net(H~, t) + eps ||^2 .
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.nn import score_network as model_lib
from hgd_jax import se3

T_MIN_TRAIN = 1e-5
T_MIN_SAMPLE = 1e-3


def _sigma(t, xp):
    return xp.sqrt((xp.power(0.5, 2.0 * t) - 1.0) / (2.0 * math.log(0.5)))


def sigma(t: jax.Array) -> jax.Array:
    """Noise level of diffusion time t in (0, 1]; dimensionless (rad and network units)."""
    return _sigma(jnp.asarray(t, jnp.float32), jnp)


def sigma_static(t: float) -> float:
    """:func:`sigma` of a static (Python) time as a Python float (float64 NumPy), for
    constants built outside any trace."""
    return float(_sigma(np.float64(t), np))


class Normalized(NamedTuple):
    cloud: jax.Array  # (N, 3) network units, centred
    center: jax.Array  # (3,) metres, object frame
    scale: float


def normalize_cloud(cloud: jax.Array, scale: float) -> Normalized:
    """Object-frame cloud (N, 3) metres -> centred cloud in network units."""
    center = jnp.mean(cloud, 0)
    return Normalized((cloud - center) * scale, center, scale)


def to_network(trans_m: jax.Array, norm: Normalized) -> jax.Array:
    return (trans_m - norm.center) * norm.scale


def from_network(trans_n: jax.Array, norm: Normalized) -> jax.Array:
    return trans_n / norm.scale + norm.center


def perturb(rot: jax.Array, trans: jax.Array, eps: jax.Array, sig: jax.Array):
    """Apply Lie-algebra noise. rot (..., 3, 3), trans (..., 3), eps (..., 6), sig (...)."""
    d = sig[..., None] * eps  # (..., 6)
    return se3.so3_exp(d[..., 3:]) @ rot, trans + d[..., :3]


class NoiseLevel(NamedTuple):
    """A noise level as the sampler passes it: time t and its row in a precomputed table."""

    t: jax.Array  # () diffusion time
    index: jax.Array  # () int32 row of ``t_table`` (ignored without a table)


def make_score_fn(params, obj_feat, cfg: model_lib.ModelConfig, t_table=None):
    """Score ``s(rot, trans, level: NoiseLevel) -> (B, 6)`` for one encoded object.

    With ``t_table`` (K,) the conditioning (time embedding, adaLN modulations) is computed
    for every listed time once, here, and looked up by ``level.index`` in the loop.
    """
    p_c = model_lib.cast_params(params, cfg)
    table = None if t_table is None else model_lib.condition(params, obj_feat, t_table, cfg)

    def score(rot, trans, level: NoiseLevel):
        if table is None:
            cond = model_lib.condition(params, obj_feat, level.t, cfg)
        else:
            cond = jax.tree_util.tree_map(lambda a: a[level.index], table)
        out = model_lib.apply_conditioned(p_c, cond, rot, trans, cfg)  # (B, 6)
        return out / sigma(level.t)

    return score


def dsm_loss(params, batch: dict, key: jax.Array, cfg: model_lib.ModelConfig):
    """Denoising score matching over noise levels t ~ U(T_MIN_TRAIN, 1).

    batch: 'cloud' (O, N, 3) metres, object frame; 'grasps' (O, K, 4, 4) metres, object
    frame (successful grasps); optional 'mask' (O, K) bool for padded grasps.
    Returns (loss, metrics).
    """
    cloud, grasps = batch["cloud"], batch["grasps"]
    o, k = grasps.shape[:2]
    mask = batch.get("mask", jnp.ones((o, k), bool)).astype(bool)
    # padded slots may hold anything (even NaN): replace them before they reach the network
    grasps = jnp.where(mask[..., None, None], grasps, jnp.eye(4, dtype=grasps.dtype))
    kt, ke = jax.random.split(key)
    t = jax.random.uniform(kt, (o, k), minval=T_MIN_TRAIN, maxval=1.0)  # (O, K)
    eps = jax.random.normal(ke, (o, k, 6))  # (O, K, 6)

    def per_object(cl, g, t_o, eps_o):
        norm = normalize_cloud(cl, cfg.trans_scale)
        feat = model_lib.encode_object(params, norm.cloud, cfg)  # (D,)
        rot, trans = se3.pose_rot(g), to_network(se3.pose_trans(g), norm)  # (K, 3, 3), (K, 3)
        rot_n, trans_n = perturb(rot, trans, eps_o, sigma(t_o))
        out = model_lib.apply(params, feat, rot_n, trans_n, t_o, cfg)  # (K, 6)
        return jnp.sum(jnp.square(out + eps_o), -1)  # (K,)

    err = jax.vmap(per_object)(cloud, grasps, t, eps)  # (O, K)
    denom = jnp.maximum(jnp.sum(mask), 1)
    loss = jnp.sum(jnp.where(mask, err, 0.0)) / denom / 6.0
    return loss, {"loss": loss}
