"""The HGDiffuser noise-conditional score network s_theta(H, sigma, X_o).

Inputs, all in *network units* (object frame, cloud mean subtracted, metres x
``trans_scale``; see :mod:`hgd_jax.diffusion.score_matching`):
- the object cloud (N, 3), encoded once per object by the Vector-Neuron PointNet;
- grasps as rotation (B, 3, 3) and translation (B, 3); each grasp is mapped to the g
  fixed gripper points (:func:`hgd_jax.gripper.gripper_points`), one token per point;
- the noise level, as the diffusion time t in [0, 1], by a sinusoidal embedding.

Output: (B, 6) = (translation, rotation) in the Lie algebra, world-frame (left)
perturbation coordinates.  The network predicts ``-eps`` (unit scale); the score is that
divided by sigma (done in :mod:`hgd_jax.diffusion.score_matching`).

Backbones (``ModelConfig.backbone``):
- ``"dit"``: D Diffusion-Transformer blocks with adaLN-Zero; the condition is
  ``c = f_object + f_noise``.  Modulation and output layers start at exactly zero, so a
  fresh block is the identity and a fresh model outputs exactly zero.
- ``"mlp"``: the "w/o DiT" ablation (SE(3)-DiffusionFields style): flattened gripper
  points concatenated with c, through an MLP.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import gripper
from hgd_jax.nn import layers
from hgd_jax.nn import vn_pointnet

Params = dict


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    backbone: str = "dit"  # "dit" | "mlp"
    width: int = 128  # token / condition width d
    depth: int = 4  # DiT blocks
    num_heads: int = 8
    mlp_ratio: int = 4
    num_points: int = 30  # gripper points g (tokens)
    mlp_hidden: int = 512  # MLP backbone width
    mlp_layers: int = 6  # MLP backbone hidden layers
    time_freq_dim: int = 256  # sinusoidal embedding size before its MLP
    trans_scale: float = 8.0  # metres -> network units
    compute_dtype: str = "float32"  # "bfloat16": token path in bf16 (params cast once)
    kernel: str = "xla"  # "pallas": DiT forward as one fused kernel (hgd_jax.nn.fused_dit; small batches on GPU)
    vn: vn_pointnet.VNConfig = vn_pointnet.VNConfig()

    def __post_init__(self):
        if self.backbone not in ("dit", "mlp"):
            raise ValueError(f"backbone must be 'dit' or 'mlp', got {self.backbone!r}")
        if self.kernel not in ("xla", "pallas"):
            raise ValueError(f"kernel must be 'xla' or 'pallas', got {self.kernel!r}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} not divisible by num_heads {self.num_heads}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d["vn"] = vn_pointnet.VNConfig(**d.get("vn", {}))
        return cls(**d)


def small_config(**overrides) -> ModelConfig:
    """A small model for CPU tests and smoke runs."""
    base = dict(width=32, depth=2, num_heads=4, num_points=12, mlp_hidden=64, mlp_layers=3,
                time_freq_dim=32, vn=vn_pointnet.VNConfig(hidden=16, latent=12, knn=8))
    base.update(overrides)
    return ModelConfig(**base)


def _dit_block_init(key, d, mlp_ratio):
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "ada": layers.dense_init(k1, d, 6 * d, zero=True),  # adaLN-Zero modulation
        "attn": layers.attention_init(k2, d),
        "mlp": layers.mlp_init(k3, [d, mlp_ratio * d, d]),
    }


def _modulate(x, shift, scale):
    return x * (1.0 + scale[..., None, :]) + shift[..., None, :]


def dit_block_modulated(p: Params, x: jax.Array, mod: jax.Array, num_heads: int) -> jax.Array:
    """One adaLN-Zero block given its modulation ``mod`` (B, 6D) or (6D,). x: (B, G, D)."""
    sh1, sc1, g1, sh2, sc2, g2 = jnp.split(mod, 6, axis=-1)  # 6 x (B, D)
    h = _modulate(layers.layer_norm(None, x), sh1, sc1)  # (B, G, D)
    x = x + g1[..., None, :] * layers.attention(p["attn"], h, num_heads)  # (B, G, D)
    h = _modulate(layers.layer_norm(None, x), sh2, sc2)  # (B, G, D)
    x = x + g2[..., None, :] * layers.mlp(p["mlp"], h, act=lambda z: jax.nn.gelu(z, approximate=True))
    return x  # (B, G, D)


def dit_block(p: Params, x: jax.Array, c: jax.Array, num_heads: int) -> jax.Array:
    """One adaLN-Zero block. x: (B, G, D) tokens, c: (B, D) or (D,) condition."""
    return dit_block_modulated(p, x, layers.dense(p["ada"], jax.nn.silu(c)), num_heads)


def init(key: jax.Array, cfg: ModelConfig) -> Params:
    d = cfg.width
    ks = jax.random.split(key, 8 + cfg.depth)
    lat = cfg.vn.latent
    p = {
        "encoder": vn_pointnet.init(ks[0], cfg.vn),
        "obj_proj": layers.mlp_init(ks[1], [lat * 3 * 2, d, d]),
        "time": layers.mlp_init(ks[2], [cfg.time_freq_dim, d, d]),
    }
    if cfg.backbone == "dit":
        p["token"] = layers.mlp_init(ks[3], [3, d, d])
        p["pos"] = 0.02 * jax.random.normal(ks[4], (cfg.num_points, d), jnp.float32)
        p["blocks"] = {f"b{i}": _dit_block_init(ks[8 + i], d, cfg.mlp_ratio) for i in range(cfg.depth)}
        p["final"] = {
            "ada": layers.dense_init(ks[5], d, 2 * d, zero=True),
            "out": layers.dense_init(ks[6], d, 6, zero=True),
        }
    else:
        sizes = [cfg.num_points * 3 + d] + [cfg.mlp_hidden] * cfg.mlp_layers + [6]
        p["mlp"] = layers.mlp_init(ks[3], sizes, zero_last=True)
    return p


def encode_object(p: Params, cloud: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Object feature f_o (D,) from a centred cloud (N, 3) in network units."""
    f = vn_pointnet.apply(p["encoder"], cloud, cfg.vn)
    x = jnp.concatenate([f["equivariant"].reshape(-1), f["invariant"]])  # (2 * 3L,)
    return layers.mlp(p["obj_proj"], x, act=jax.nn.silu)  # (D,)


def embed_time(p: Params, t: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Noise-level feature f_t (..., D) of diffusion time t in [0, 1]."""
    e = layers.sinusoidal_embedding(1000.0 * t, cfg.time_freq_dim)  # (..., F)
    return layers.mlp(p["time"], e, act=jax.nn.silu)  # (..., D)


def condition(p: Params, obj_feat: jax.Array, t: jax.Array, cfg: ModelConfig) -> dict:
    """Everything that depends only on (object, noise level): c = f_o + f_t and, for the
    DiT, every block's adaLN modulation.  Leaves have t's leading shape.  The sampler
    computes this once per noise level, outside its loop."""
    c = obj_feat + embed_time(p, t, cfg)  # (..., D)
    if cfg.backbone == "mlp":
        return {"c": c}
    sc = jax.nn.silu(c)
    return {"mods": {f"b{i}": layers.dense(p["blocks"][f"b{i}"]["ada"], sc) for i in range(cfg.depth)},  # (..., 6D)
            "final": layers.dense(p["final"]["ada"], sc)}  # (..., 2D)


def apply_conditioned(p: Params, cond: dict, rot: jax.Array, trans: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Raw output (B, 6) from precomputed :func:`condition` (leaves (B, .) or unbatched)."""
    if cfg.backbone == "dit" and cfg.kernel == "pallas":
        from hgd_jax.nn import fused_dit  # Pallas is imported only when asked for
        return fused_dit.fused_apply_conditioned(p, cond, rot, trans, cfg)
    dt = jnp.dtype(cfg.compute_dtype)
    pts = jnp.asarray(gripper.gripper_points(cfg.num_points) * cfg.trans_scale, rot.dtype)  # (G, 3)
    xg = jnp.einsum("bij,gj->bgi", rot, pts) + trans[:, None, :]  # (B, G, 3) gripper points
    if cfg.backbone == "mlp":
        c = jnp.broadcast_to(cond["c"], (xg.shape[0], cond["c"].shape[-1]))  # (B, D)
        x = jnp.concatenate([xg.reshape(xg.shape[0], -1), c], -1).astype(dt)  # (B, 3G + D)
        return layers.mlp(p["mlp"], x, act=jax.nn.silu).astype(jnp.float32)  # (B, 6)
    x = layers.mlp(p["token"], xg.astype(dt), act=jax.nn.silu) + p["pos"]  # (B, G, D)
    for i in range(cfg.depth):
        x = dit_block_modulated(p["blocks"][f"b{i}"], x, cond["mods"][f"b{i}"].astype(dt), cfg.num_heads)
    sh, sc = jnp.split(cond["final"].astype(dt), 2, -1)  # (B, D) x2
    x = _modulate(layers.layer_norm(None, x), sh, sc)  # (B, G, D)
    return layers.dense(p["final"]["out"], jnp.mean(x, axis=-2)).astype(jnp.float32)  # (B, 6)


def cast_params(p: Params, cfg: ModelConfig) -> Params:
    """Parameters in the compute dtype (do it once, outside loops)."""
    dt = jnp.dtype(cfg.compute_dtype)
    return p if dt == jnp.float32 else jax.tree_util.tree_map(lambda a: a.astype(dt), p)


def apply(p: Params, obj_feat: jax.Array, rot: jax.Array, trans: jax.Array, t: jax.Array,
          cfg: ModelConfig) -> jax.Array:
    """Raw network output (B, 6) for B grasps of one object.

    obj_feat (D,) from :func:`encode_object`; rot (B, 3, 3); trans (B, 3) network units;
    t (B,) or () diffusion time.
    """
    cond = condition(p, obj_feat, jnp.broadcast_to(t, trans.shape[:1]), cfg)
    return apply_conditioned(cast_params(p, cfg), cond, rot, trans, cfg)


def num_params(p: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(p)))
