"""Grasp discriminator: the logit that a Franka grasp on an object holds (GraspGen-style).

Inputs (object frame, metres):
- the object cloud (N, 3), encoded once per object: the Vector-Neuron PointNet
  (:mod:`hgd_jax.nn.vn_pointnet`) of the centred cloud in network units (metres x
  ``trans_scale``) gives the object feature f_o (D,);
- K grasps (K, 4, 4), gripper -> object frame.  Each grasp is seen three ways:
  its gripper points (:func:`hgd_jax.gripper.gripper_points`, g points in the object frame,
  centred and scaled like the cloud, one MLP over the flattened (g, 3)); the cloud in the
  gripper frame (points within ``local_radius`` of the grasp centre through a pointwise MLP,
  then max and mean pooled: the local geometry the fingers close on); and three
  geometric numbers of the open hand against the cloud: the depth of the deepest cloud
  point inside the open hand (:func:`hgd_jax.diffusion.guidance.penetration`), the
  fraction of the window's points between the pads, and the log of the window's count.

Output: (K,) logits; ``sigmoid(logit)`` is the probability that the simulated check
(:mod:`hgd_jax.sim`) calls the grasp a success.  :func:`encode_object` runs once per
object and :func:`grasp_logits` once per batch of grasps, so scoring 100 candidates costs
one encoder pass and one small per-grasp network.  Parameters are a plain dict pytree;
init / apply pairs as in :mod:`hgd_jax.nn.score_network`.  Training:
:mod:`hgd_jax.train.discriminator`.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import gripper, se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import layers
from hgd_jax.nn import vn_pointnet
from hgd_jax.validation import shape_of

Params = dict

# Between the open pads (gripper frame, metres): |x| < 0.04, the pad's y and z extent.
PAD_GAP = np.array([[0.0, 0.0, 0.10365], [0.04, 0.00875, 0.00825]])  # (centre, half extents)


@dataclasses.dataclass(frozen=True)
class DiscriminatorConfig:
    """Sizes of the discriminator (static).

    width: object-feature, gripper-feature and head width D.  local_widths: the pointwise
    MLP over gripper-frame cloud points (3 -> local_widths).  head_layers: hidden layers of
    the head.  num_points: gripper points g.  cloud_points: the encoders see an evenly
    strided subset of at most this many cloud points.  local_radius: metres; cloud points
    farther than this from the grasp centre are left out of the local pooling.
    trans_scale: metres -> network units.  vn: the object encoder's sizes.
    """

    width: int = 64
    local_widths: tuple[int, ...] = (32, 64)
    head_layers: int = 2
    num_points: int = 16
    cloud_points: int = 512
    local_radius: float = 0.08
    trans_scale: float = 8.0
    vn: vn_pointnet.VNConfig = vn_pointnet.VNConfig(hidden=16, latent=12, knn=8)

    def __post_init__(self):
        if min(self.width, self.num_points, self.cloud_points, self.head_layers) < 1:
            raise ValueError("width, num_points, cloud_points and head_layers must be >= 1")
        if not self.local_widths or min(self.local_widths) < 1:
            raise ValueError(f"local_widths must be non-empty positive sizes, got {self.local_widths}")
        if not (self.local_radius > 0 and self.trans_scale > 0):
            raise ValueError("local_radius and trans_scale must be > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DiscriminatorConfig":
        d = dict(d)
        d["vn"] = vn_pointnet.VNConfig(**d.get("vn", {}))
        d["local_widths"] = tuple(d.get("local_widths", cls.local_widths))
        return cls(**d)


def default_config(**overrides) -> DiscriminatorConfig:
    """The default discriminator (about 40k parameters), with field overrides."""
    return DiscriminatorConfig(**overrides)


def small_config(**overrides) -> DiscriminatorConfig:
    """A smaller discriminator for CPU tests."""
    base = dict(width=32, local_widths=(16, 32), num_points=8, cloud_points=256,
                vn=vn_pointnet.VNConfig(hidden=8, latent=8, knn=6))
    base.update(overrides)
    return DiscriminatorConfig(**base)


NUM_GEOMETRIC = 3  # penetration, fraction between the pads, log count in the window


def init(key: jax.Array, cfg: DiscriminatorConfig = DiscriminatorConfig()) -> Params:
    d, lw = cfg.width, cfg.local_widths
    ks = jax.random.split(key, 5)
    head_in = 2 * d + 2 * lw[-1] + NUM_GEOMETRIC
    return {
        "encoder": vn_pointnet.init(ks[0], cfg.vn),
        "obj_proj": layers.mlp_init(ks[1], [cfg.vn.latent * 3 * 2, d, d]),
        "grip": layers.mlp_init(ks[2], [3 * cfg.num_points, d, d]),
        "local": layers.mlp_init(ks[3], [3, *lw]),
        "head": layers.mlp_init(ks[4], [head_in] + [d] * cfg.head_layers + [1]),
    }


class ObjectEncoding(NamedTuple):
    """What :func:`grasp_logits` needs of one object: feature (D,); centre (3,) m, the mean
    of the cloud subset; cloud (M, 3) m, object frame, the subset the encoders saw."""

    feature: jax.Array
    centre: jax.Array
    cloud: jax.Array


def _subset(cloud: jax.Array, m: int) -> jax.Array:
    n = cloud.shape[0]
    if n <= m:
        return cloud
    return cloud[np.round(np.linspace(0, n - 1, m)).astype(np.int32)]


def encode_object(p: Params, cloud: jax.Array, cfg: DiscriminatorConfig = DiscriminatorConfig()) -> ObjectEncoding:
    """One object's encoding from its cloud (N, 3), metres, object frame (N >= 2)."""
    s = shape_of(cloud)
    if len(s) != 2 or s[1] != 3 or s[0] < 2:
        raise ValueError(f"cloud must be (N, 3) with N >= 2, got {s}")
    sub = _subset(jnp.asarray(cloud, jnp.float32), cfg.cloud_points)  # (M, 3)
    centre = jnp.mean(sub, 0)
    f = vn_pointnet.apply(p["encoder"], (sub - centre) * cfg.trans_scale, cfg.vn)
    x = jnp.concatenate([f["equivariant"].reshape(-1), f["invariant"]])
    return ObjectEncoding(layers.mlp(p["obj_proj"], x, act=jax.nn.silu), centre, sub)


def geometric_features(poses: jax.Array, cloud: jax.Array, radius) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(local (K, M, 3) m, cloud in each gripper frame; window (K, M) bool, within ``radius``
    [m] of the grasp centre; numbers (K, 3): penetration [m] x 100, fraction of the window's
    points between the open pads, log(1 + window count)) for poses (K, 4, 4), cloud (M, 3)."""
    rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
    local = jnp.einsum("kji,kmj->kmi", rot, cloud[None] - trans[:, None, :])  # (K, M, 3) R^T (x - t)
    centre = jnp.asarray(gripper.GRASP_CENTER, local.dtype)
    window = jnp.sum(jnp.square(local - centre), -1) < radius ** 2  # (K, M)
    gap = jnp.asarray(PAD_GAP, local.dtype)
    between = jnp.all(jnp.abs(local - gap[0]) < gap[1], -1)  # (K, M)
    count = jnp.sum(window, -1).astype(local.dtype)
    frac = jnp.sum(between & window, -1) / jnp.maximum(count, 1.0)
    pen = guidance.penetration(rot, trans, cloud)  # (K,) m
    return local, window, jnp.stack([100.0 * pen, frac, jnp.log1p(count)], -1)


def grasp_logits(p: Params, enc: ObjectEncoding, poses: jax.Array,
                 cfg: DiscriminatorConfig = DiscriminatorConfig()) -> jax.Array:
    """Logits (...) that grasps (..., 4, 4) [gripper -> object frame, m] hold, for one object's
    :func:`encode_object` encoding."""
    s = shape_of(poses)
    if len(s) < 3 or s[-2:] != (4, 4):
        raise ValueError(f"poses must be (..., 4, 4), got {s}")
    lead = s[:-2]
    poses = jnp.asarray(poses, jnp.float32).reshape(-1, 4, 4)  # (K, 4, 4)
    k = poses.shape[0]
    pts = jnp.asarray(gripper.gripper_points(cfg.num_points), jnp.float32)  # (g, 3)
    xg = (gripper.grasp_points(poses, pts) - enc.centre) * cfg.trans_scale  # (K, g, 3)
    f_grip = layers.mlp(p["grip"], xg.reshape(k, -1), act=jax.nn.silu)  # (K, D)
    local, window, geo = geometric_features(poses, enc.cloud, cfg.local_radius)
    h = jax.nn.silu(layers.mlp(p["local"], local * cfg.trans_scale, act=jax.nn.silu))  # (K, M, W)
    w = window[..., None]
    n = jnp.maximum(jnp.sum(w, 1), 1.0)  # (K, 1)
    h_max = jnp.max(jnp.where(w, h, 0.0), 1)  # (K, W)  silu >= -0.28, so 0 marks "no point"
    h_mean = jnp.sum(jnp.where(w, h, 0.0), 1) / n  # (K, W)
    f_obj = jnp.broadcast_to(enc.feature, (k, enc.feature.shape[-1]))
    x = jnp.concatenate([f_obj, f_grip, h_max, h_mean, geo], -1)
    return layers.mlp(p["head"], x, act=jax.nn.silu)[:, 0].reshape(lead)


def apply(p: Params, cloud: jax.Array, poses: jax.Array, cfg: DiscriminatorConfig = DiscriminatorConfig()) -> jax.Array:
    """Logits (...) for grasps (..., 4, 4) on the object of ``cloud`` (N, 3); metres, object frame."""
    return grasp_logits(p, encode_object(p, cloud, cfg), poses, cfg)


def probability(p: Params, cloud: jax.Array, poses: jax.Array,
                cfg: DiscriminatorConfig = DiscriminatorConfig()) -> jax.Array:
    """sigmoid of :func:`apply`: the probability (...) that each grasp holds."""
    return jax.nn.sigmoid(apply(p, cloud, poses, cfg))


def num_params(p: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(p)))
