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

Local geometry (``ModelConfig.local_k = k > 0``, DiT only; not in the paper, whose network
sees the object only through the one vector f_o): each gripper point's token also gets an
MLP of its k nearest cloud points, as offsets from the gripper point (object frame, network
units) and their lengths, so a token knows where the surface is next to it, as the SDF at the
gripper points of SE(3)-DiffusionFields does.  The MLP's last layer starts at zero, so a model
with it starts as the same model without it (``init_from``: fine-tune a ``local_k = 0``
checkpoint).  :func:`encode_object` then returns ``{"feat": f_o, "cloud": (N, 3)}``.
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
    local_k: int = 0  # nearest cloud points fed to each gripper token (0: the paper's network)
    vn: vn_pointnet.VNConfig = vn_pointnet.VNConfig()

    def __post_init__(self):
        if self.backbone not in ("dit", "mlp"):
            raise ValueError(f"backbone must be 'dit' or 'mlp', got {self.backbone!r}")
        if self.kernel not in ("xla", "pallas"):
            raise ValueError(f"kernel must be 'xla' or 'pallas', got {self.kernel!r}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} not divisible by num_heads {self.num_heads}")
        if self.local_k < 0:
            raise ValueError(f"local_k must be >= 0, got {self.local_k}")
        if self.local_k and self.backbone != "dit":
            raise ValueError("local_k (local cloud geometry per token) needs backbone='dit'")
        if self.local_k and self.kernel == "pallas":
            raise ValueError("local_k is not in the fused Pallas kernel: use kernel='xla'")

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
        if cfg.local_k:
            p["local"] = layers.mlp_init(ks[7], [4 * cfg.local_k, d, d], zero_last=True)
        p["blocks"] = {f"b{i}": _dit_block_init(ks[8 + i], d, cfg.mlp_ratio) for i in range(cfg.depth)}
        p["final"] = {
            "ada": layers.dense_init(ks[5], d, 2 * d, zero=True),
            "out": layers.dense_init(ks[6], d, 6, zero=True),
        }
    else:
        sizes = [cfg.num_points * 3 + d] + [cfg.mlp_hidden] * cfg.mlp_layers + [6]
        p["mlp"] = layers.mlp_init(ks[3], sizes, zero_last=True)
    return p


def encode_object(p: Params, cloud: jax.Array, cfg: ModelConfig):
    """Object feature f_o (D,) from a centred cloud (N, 3) in network units; with
    ``cfg.local_k`` the dict ``{"feat": f_o, "cloud": cloud}`` (the tokens read the cloud)."""
    f = vn_pointnet.apply(p["encoder"], cloud, cfg.vn)
    x = jnp.concatenate([f["equivariant"].reshape(-1), f["invariant"]])  # (2 * 3L,)
    feat = layers.mlp(p["obj_proj"], x, act=jax.nn.silu)  # (D,)
    return {"feat": feat, "cloud": cloud} if cfg.local_k else feat


def local_geometry(cloud: jax.Array, xg: jax.Array, k: int) -> jax.Array:
    """Per gripper point, its k nearest cloud points: offsets (3k) then distances (k), nearest
    first -> (B, G, 4k).  cloud (N, 3) or (B, N, 3), xg (B, G, 3), network units."""
    cloud = cloud if cloud.ndim == 3 else cloud[None]  # (B or 1, N, 3)
    d2 = (jnp.sum(xg * xg, -1)[..., None] - 2.0 * jnp.matmul(xg, jnp.swapaxes(cloud, -1, -2))
          + jnp.sum(cloud * cloud, -1)[:, None, :])  # (B, G, N)
    _, idx = jax.lax.top_k(-d2, k)  # (B, G, k)
    near = jax.vmap(lambda c, i: c[i])(jnp.broadcast_to(cloud, (xg.shape[0],) + cloud.shape[1:]), idx)  # (B, G, k, 3)
    rel = near - xg[..., None, :]  # (B, G, k, 3)
    dist = jnp.sqrt(jnp.sum(rel * rel, -1) + 1e-12)  # (B, G, k)
    return jnp.concatenate([rel.reshape(rel.shape[:2] + (3 * k,)), dist], -1)  # (B, G, 4k)


def embed_time(p: Params, t: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Noise-level feature f_t (..., D) of diffusion time t in [0, 1]."""
    e = layers.sinusoidal_embedding(1000.0 * t, cfg.time_freq_dim)  # (..., F)
    return layers.mlp(p["time"], e, act=jax.nn.silu)  # (..., D)


def condition(p: Params, obj_feat: jax.Array, t: jax.Array, cfg: ModelConfig) -> dict:
    """Everything that depends only on (object, noise level): c = f_o + f_t and, for the
    DiT, every block's adaLN modulation.  Leaves have t's leading shape.  The sampler
    computes this once per noise level, outside its loop."""
    feat, cloud = (obj_feat["feat"], obj_feat["cloud"]) if isinstance(obj_feat, dict) else (obj_feat, None)
    c = feat + embed_time(p, t, cfg)  # (..., D)
    if cfg.backbone == "mlp":
        return {"c": c}
    sc = jax.nn.silu(c)
    out = {"mods": {f"b{i}": layers.dense(p["blocks"][f"b{i}"]["ada"], sc) for i in range(cfg.depth)},  # (..., 6D)
           "final": layers.dense(p["final"]["ada"], sc)}  # (..., 2D)
    if cfg.local_k:
        out["cloud"] = jnp.broadcast_to(cloud, jnp.shape(t) + cloud.shape)  # (..., N, 3)
    return out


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
    if cfg.local_k:
        loc = local_geometry(cond["cloud"].astype(xg.dtype), xg, cfg.local_k)  # (B, G, 4k)
        x = x + layers.mlp(p["local"], loc.astype(dt), act=jax.nn.silu)  # (B, G, D)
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


def init_from(key: jax.Array, base: Params, cfg: ModelConfig) -> Params:
    """Parameters of ``cfg`` from those of the same model without local geometry (``base``,
    ``local_k = 0``): ``base`` with fresh local layers, whose zero last layer makes the new
    model compute exactly what ``base`` computes until training moves it."""
    fresh = init(key, cfg)
    if set(base) != set(fresh) - {"local"}:
        raise ValueError(f"init_from: base parameters {sorted(base)} are not those of {cfg} less 'local'")
    return {**base, "local": fresh["local"]} if cfg.local_k else dict(base)


def num_params(p: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(p)))
