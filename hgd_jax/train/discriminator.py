"""Training the grasp discriminator (:mod:`hgd_jax.nn.discriminator`) on labelled grasps.

Loss: binary cross-entropy of the logit against ``outcome == success``, every failure code
(collision, no_contact, slipped, unstable) a negative; with ``balance`` each class weighs
half of the loss whatever its share of the data.  Labelled candidates from an antipodal
sampler collide rarely (the sampler drops the candidates whose open hand overlaps the
object), while guided samples often do, so each batch also holds *perturbed copies*
(``perturbed_fraction``): labelled grasps moved by up to ``perturb_trans`` metres and
turned by up to ``perturb_angle`` radians, labelled by geometry only where geometry is
certain -- a collision when a cloud point lies deeper than ``collision_depth`` inside the
open hand (the simulator calls 1 mm a collision), no contact when no cloud point lies
within ``clear_margin`` of the space between the open pads -- and left out of the loss
(weight 0) otherwise.

Data (:class:`DiscriminatorData`, on the device): clouds (O, N, 3) and grasps grouped by
object.  A batch draws ``batch_objects`` objects uniformly and ``grasps_per_object`` grasps
of each uniformly, on the device, inside the scanned step (:func:`make_train_chunk`), so a
call runs many steps with no host work.  State: a :class:`DiscriminatorState` NamedTuple;
:func:`save_state` / :func:`load_state` write and read it with the configs and the base key
(one ``.npz``, :mod:`hgd_jax.train.checkpoint`), so a run resumes exactly: step ``s``
draws from ``fold_in(base_key, s)`` whatever the call boundaries.
Units: metres, radians, object frame.
"""
from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hgd_jax import files, gripper, se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import discriminator as disc_lib
from hgd_jax.nn.discriminator import PAD_GAP
from hgd_jax.train import checkpoint

PARAMS_FORMAT = "hgd-jax-discriminator"
STATE_FORMAT = "hgd-jax-discriminator-state"
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class DiscriminatorTrainConfig:
    """Optimiser and batch settings (static).  learning_rate, weight_decay (AdamW),
    grad_clip (global norm, 0: off); batch_objects x grasps_per_object grasps per step;
    balance: class-balanced BCE; perturbed_fraction of each object's grasps replaced by
    perturbed copies (see the module doc): perturb_trans [m], perturb_angle [rad],
    collision_depth [m], clear_margin [m]."""

    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    batch_objects: int = 8
    grasps_per_object: int = 32
    balance: bool = True
    perturbed_fraction: float = 0.25
    perturb_trans: float = 0.03
    perturb_angle: float = 0.5
    collision_depth: float = 0.003
    clear_margin: float = 0.005

    def __post_init__(self):
        if self.batch_objects < 1 or self.grasps_per_object < 1:
            raise ValueError("batch_objects and grasps_per_object must be >= 1")
        if not 0.0 <= self.perturbed_fraction < 1.0:
            raise ValueError(f"perturbed_fraction must be in [0, 1), got {self.perturbed_fraction}")
        if min(self.perturb_trans, self.perturb_angle, self.collision_depth, self.clear_margin) < 0:
            raise ValueError("perturbation sizes and geometric thresholds must be >= 0")

    @property
    def num_perturbed(self) -> int:
        """Perturbed copies per object and batch."""
        return int(round(self.perturbed_fraction * self.grasps_per_object))


def default_config(**overrides) -> DiscriminatorTrainConfig:
    return DiscriminatorTrainConfig(**overrides)


class DiscriminatorData(NamedTuple):
    """Labelled grasps on the device.  clouds (O, N, 3) m, object frame; poses (M, 4, 4)
    gripper -> object, grouped by object; labels (M,) float32 1 = success; start, count (O,)
    int32: object o's grasps are ``poses[start[o]:start[o] + count[o]]``; positive_rate ()
    the share of successes (for the balanced loss)."""

    clouds: jax.Array
    poses: jax.Array
    labels: jax.Array
    start: jax.Array
    count: jax.Array
    positive_rate: jax.Array


def make_data(clouds, grasp_object, poses, success) -> DiscriminatorData:
    """DiscriminatorData from host arrays: clouds (O, N, 3), grasp_object (M,) int in [0, O),
    poses (M, 4, 4), success (M,) bool.  Objects without grasps are dropped.  ValueError on
    inconsistent shapes, indices out of range, non-finite values or a single class."""
    clouds = np.asarray(clouds, np.float32)
    obj = np.asarray(grasp_object, np.int64)
    poses = np.asarray(poses, np.float32)
    y = np.asarray(success, bool)
    if clouds.ndim != 3 or clouds.shape[-1] != 3:
        raise ValueError(f"clouds must be (O, N, 3), got {clouds.shape}")
    if poses.shape[1:] != (4, 4) or obj.shape != (len(poses),) or y.shape != (len(poses),):
        raise ValueError(f"grasp_object (M,), poses (M, 4, 4), success (M,) must agree, got "
                         f"{obj.shape}, {poses.shape}, {y.shape}")
    if len(poses) == 0 or obj.min() < 0 or obj.max() >= len(clouds):
        raise ValueError(f"need grasps with grasp_object in [0, {len(clouds)})")
    if not (np.isfinite(clouds).all() and np.isfinite(poses).all()):
        raise ValueError("clouds and poses must be finite")
    if y.all() or not y.any():
        raise ValueError("labels hold a single class; the discriminator needs successes and failures")
    order = np.argsort(obj, kind="stable")
    obj, poses, y = obj[order], poses[order], y[order]
    counts = np.bincount(obj, minlength=len(clouds))
    keep = np.nonzero(counts)[0]
    counts = counts[keep]
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return DiscriminatorData(jnp.asarray(clouds[keep]), jnp.asarray(poses), jnp.asarray(y, jnp.float32),
                             jnp.asarray(start, jnp.int32), jnp.asarray(counts, jnp.int32),
                             jnp.float32(y.mean()))


class DiscriminatorState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    step: jax.Array


def make_optimizer(cfg: DiscriminatorTrainConfig = DiscriminatorTrainConfig()) -> optax.GradientTransformation:
    """AdamW with an optional global-norm clip."""
    parts = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip else []
    parts.append(optax.adamw(cfg.learning_rate, weight_decay=cfg.weight_decay))
    return optax.chain(*parts)


def init_state(key: jax.Array, model_cfg: disc_lib.DiscriminatorConfig, optimizer) -> DiscriminatorState:
    params = jax.jit(disc_lib.init, static_argnums=1)(key, model_cfg)  # one compile, not one per random draw
    return DiscriminatorState(params, jax.jit(optimizer.init)(params), jnp.zeros((), jnp.int32))


# --------------------------------------------------------------------------- batches


def certain_failure(poses: jax.Array, cloud: jax.Array, collision_depth, clear_margin) -> jax.Array:
    """(K,) bool: geometry alone says grasps (K, 4, 4) fail on the object of cloud (N, 3):
    a cloud point deeper than ``collision_depth`` [m] inside the open hand, or no cloud point
    within ``clear_margin`` [m] of the space between the open pads."""
    rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
    pen = guidance.penetration(rot, trans, cloud)  # (K,) m
    local = jnp.einsum("kji,knj->kni", rot, cloud[None] - trans[:, None, :])  # (K, N, 3) R^T (x - t)
    gap = jnp.asarray(PAD_GAP, local.dtype)
    near = jnp.any(jnp.all(jnp.abs(local - gap[0]) < gap[1] + clear_margin, -1), -1)  # (K,)
    return (pen > collision_depth) | ~near


def perturb(key: jax.Array, poses: jax.Array, max_trans, max_angle) -> jax.Array:
    """Poses (K, 4, 4) moved by a uniform random translation of norm <= max_trans [m] and
    turned about their grasp centre by a random axis-angle of norm <= max_angle [rad]."""
    k = poses.shape[0]
    kn, ku = jax.random.split(key)
    g = jax.random.normal(kn, (k, 2, 3))  # two isotropic directions
    u = jax.random.uniform(ku, (k, 2, 1))  # and their lengths
    g = g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-9) * u
    d, a = max_trans * g[:, 0], max_angle * g[:, 1]
    new_rot = se3.so3_exp(a) @ se3.pose_rot(poses)  # turned in the object frame
    new_trans = gripper.grasp_center(poses) - new_rot[..., :, 2] * gripper.GRASP_CENTER[2] + d
    return se3.make_pose(new_rot, new_trans)


def sample_batch(key: jax.Array, data: DiscriminatorData, cfg: DiscriminatorTrainConfig) -> dict:
    """One batch: cloud (B, N, 3), poses (B, G, 4, 4), labels (B, G) 1 = success, weights
    (B, G) (0 for perturbed copies whose outcome geometry cannot tell)."""
    b, g, q = cfg.batch_objects, cfg.grasps_per_object, cfg.num_perturbed
    ku, kp = jax.random.split(key)
    u = jax.random.uniform(ku, (b, g + 1))
    objs = jnp.minimum((u[:, 0] * data.start.shape[0]).astype(jnp.int32), data.start.shape[0] - 1)  # (B,)
    u = u[:, 1:]
    idx = data.start[objs, None] + jnp.minimum((u * data.count[objs, None]).astype(jnp.int32),
                                               data.count[objs, None] - 1)  # (B, G)
    poses, labels = data.poses[idx], data.labels[idx]
    clouds = data.clouds[objs]
    weights = jnp.ones((b, g), jnp.float32)
    if q:
        def one(k, ps, cloud):
            moved = perturb(k, ps[:q], cfg.perturb_trans, cfg.perturb_angle)
            fail = certain_failure(moved, cloud, cfg.collision_depth, cfg.clear_margin)
            return moved, fail
        moved, fail = jax.vmap(one)(jax.random.split(kp, b), poses, clouds)
        poses = poses.at[:, :q].set(moved)
        labels = labels.at[:, :q].set(0.0)
        weights = weights.at[:, :q].set(fail.astype(jnp.float32))
    return {"cloud": clouds, "poses": poses, "labels": labels, "weights": weights}


# --------------------------------------------------------------------------- loss and step


def loss_fn(params, batch: dict, positive_rate, model_cfg: disc_lib.DiscriminatorConfig,
            cfg: DiscriminatorTrainConfig) -> tuple[jax.Array, dict]:
    """Weighted binary cross-entropy of the logits; -> (loss, metrics)."""
    logits = jax.vmap(lambda c, p: disc_lib.apply(params, c, p, model_cfg))(batch["cloud"], batch["poses"])
    y, w = batch["labels"], batch["weights"]
    if cfg.balance:
        p = jnp.clip(positive_rate, 0.01, 0.99)
        w = w * jnp.where(y > 0.5, 0.5 / p, 0.5 / (1.0 - p))
    bce = optax.sigmoid_binary_cross_entropy(logits, y)
    loss = jnp.sum(w * bce) / jnp.maximum(jnp.sum(w), 1e-6)
    used = batch["weights"] > 0
    acc = jnp.sum(((logits > 0) == (y > 0.5)) * used) / jnp.maximum(jnp.sum(used), 1)
    return loss, {"loss": loss, "accuracy": acc, "used": jnp.mean(used.astype(jnp.float32))}


def make_train_step(model_cfg: disc_lib.DiscriminatorConfig, optimizer, cfg: DiscriminatorTrainConfig):
    """``step(state, batch, positive_rate) -> (state, metrics)``: one AdamW step."""

    def step(state: DiscriminatorState, batch: dict, positive_rate):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, positive_rate,
                                                                         model_cfg, cfg)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return DiscriminatorState(params, opt_state, state.step + 1), dict(metrics, grad_norm=optax.tree.norm(grads))

    return step


def make_train_chunk(model_cfg: disc_lib.DiscriminatorConfig, optimizer, cfg: DiscriminatorTrainConfig,
                     num_steps: int):
    """``run(state, data, base_key) -> (state, metrics stacked over num_steps)``: ``num_steps``
    steps in one ``lax.scan``; step s draws its batch from ``fold_in(base_key, s)``, so the
    result does not depend on how a run is cut into calls.  Jit it (data is an argument, so
    one compile serves any data of the same shapes)."""
    step = make_train_step(model_cfg, optimizer, cfg)

    def run(state: DiscriminatorState, data: DiscriminatorData, base_key: jax.Array):
        def body(state, _):
            batch = sample_batch(jax.random.fold_in(base_key, state.step), data, cfg)
            return step(state, batch, data.positive_rate)

        return jax.lax.scan(body, state, None, length=int(num_steps))

    return run


# --------------------------------------------------------------------------- files


def save_params(path: str, params, model_cfg: disc_lib.DiscriminatorConfig, meta: dict | None = None) -> None:
    """Discriminator parameters + config, one portable .npz, written atomically."""
    arrays = checkpoint.flatten(jax.device_get(params), "params")
    arrays["__format__"] = np.array(PARAMS_FORMAT)
    arrays["__version__"] = np.array(FORMAT_VERSION)
    arrays["__config__"] = np.array(json.dumps({"model": model_cfg.to_dict(), "meta": meta or {}}))
    checkpoint.save_npz(path, arrays)


def _model_cfg(record: dict, path: str, what: str) -> disc_lib.DiscriminatorConfig:
    try:
        return disc_lib.DiscriminatorConfig.from_dict(record["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(path, what, f"bad model config: {type(e).__name__}: {e}") from None


def load_params(path: str):
    """-> (params, DiscriminatorConfig, meta) of a file of :func:`save_params`; FileNotFoundError
    when missing, :class:`hgd_jax.files.FileFormatError` when damaged or foreign."""
    what = "hgd-jax discriminator file"
    arrays = checkpoint.read_npz(path, what)
    record = checkpoint.read_record(arrays, path, what, PARAMS_FORMAT, FORMAT_VERSION)
    cfg = _model_cfg(record, path, what)
    template = jax.eval_shape(lambda: disc_lib.init(jax.random.PRNGKey(0), cfg))
    return checkpoint.unflatten_like(template, arrays, "params", source=path, what=what), cfg, record.get("meta", {})


def save_state(path: str, state: DiscriminatorState, base_key: jax.Array, model_cfg: disc_lib.DiscriminatorConfig,
               cfg: DiscriminatorTrainConfig, extra: dict | None = None) -> None:
    """The full training state (params, optimiser state, step), its configs and the base key,
    one .npz written atomically."""
    arrays = checkpoint.flatten(jax.device_get(state._asdict()), "state")
    arrays["base_key"] = np.asarray(jax.random.key_data(base_key) if jnp.issubdtype(
        getattr(base_key, "dtype", np.uint32), jax.dtypes.prng_key) else base_key, np.uint32)
    arrays["__format__"] = np.array(STATE_FORMAT)
    arrays["__version__"] = np.array(FORMAT_VERSION)
    arrays["__config__"] = np.array(json.dumps({"model": model_cfg.to_dict(), "train": dataclasses.asdict(cfg),
                                                "step": int(state.step), "extra": extra or {}}))
    checkpoint.save_npz(path, arrays)


def load_state(path: str):
    """-> (state, base_key, DiscriminatorConfig, DiscriminatorTrainConfig, record) of a file of
    :func:`save_state`; :class:`hgd_jax.files.FileFormatError` when damaged or foreign."""
    what = "hgd-jax discriminator training state"
    arrays = checkpoint.read_npz(path, what)
    record = checkpoint.read_record(arrays, path, what, STATE_FORMAT, FORMAT_VERSION)
    model_cfg = _model_cfg(record, path, what)
    try:
        cfg = DiscriminatorTrainConfig(**record["train"])
        base_key = jnp.asarray(arrays["base_key"], jnp.uint32)
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(path, what, f"bad training config: {type(e).__name__}: {e}") from None
    template = jax.eval_shape(lambda: init_state(jax.random.PRNGKey(0), model_cfg, make_optimizer(cfg))._asdict())
    state = DiscriminatorState(**checkpoint.unflatten_like(template, arrays, "state", source=path, what=what))
    return state, base_key, model_cfg, cfg, record


# --------------------------------------------------------------------------- evaluation


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve (the probability that a random success scores above a random
    failure, ties counting half); NaN with a single class."""
    s, y = np.asarray(scores, np.float64).ravel(), np.asarray(labels, bool).ravel()
    npos, nneg = int(y.sum()), int((~y).sum())
    if npos == 0 or nneg == 0:
        return float("nan")
    from scipy.stats import rankdata
    r = rankdata(s)
    return float((r[y].sum() - npos * (npos + 1) / 2) / (npos * nneg))


def precision_at_top1(scores, labels, groups) -> dict:
    """Per group (object): does its top-scoring grasp succeed?  -> {"top1": %, "base": % (the
    mean success of a random pick), "oracle": % (groups with any success), "groups": count}."""
    s, y, g = np.asarray(scores, np.float64), np.asarray(labels, bool), np.asarray(groups)
    top, base, any_ = [], [], []
    for k in dict.fromkeys(g.tolist()):
        m = g == k
        top.append(bool(y[m][np.argmax(s[m])]))
        base.append(float(y[m].mean()))
        any_.append(bool(y[m].any()))
    n = len(top)
    return {"top1": 100.0 * float(np.mean(top)) if n else float("nan"),
            "base": 100.0 * float(np.mean(base)) if n else float("nan"),
            "oracle": 100.0 * float(np.mean(any_)) if n else float("nan"), "groups": n}


def make_scorer(model_cfg: disc_lib.DiscriminatorConfig, chunk: int = 128):
    """``score(params, cloud (N, 3), poses (M, 4, 4)) -> logits (M,)`` numpy, in jitted chunks of
    ``chunk`` grasps (the last padded), for evaluation on the host."""
    fn = jax.jit(lambda p, c, x: disc_lib.apply(p, c, x, model_cfg))

    def score(params, cloud, poses):
        poses = np.asarray(poses, np.float32)
        out = []
        for s in range(0, len(poses), chunk):
            part = poses[s:s + chunk]
            pad = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)]) if len(part) < chunk else part
            out.append(np.asarray(fn(params, jnp.asarray(cloud, jnp.float32), jnp.asarray(pad)))[:len(part)])
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    return score
