"""Public API: one human demonstration + an object cloud -> Franka grasps.

    result = hgd_jax.sample(params, cloud, mano)             # default config and key, 1 grasp
    result = hgd_jax.sample(params, cloud, mano, key, num_grasps=16, config=config)

``sample`` composes with JAX: call it eagerly or inside ``jax.jit`` / ``jax.vmap`` /
``jax.grad`` of other code, first call included; what is differentiable is listed in its
docstring and in docs/composing.md.

Units and frames: metres, object frame, everywhere.  ``cloud`` (N, 3) is the object's
point cloud; ``mano`` the demonstrating hand in the same frame (:class:`ManoParams` or
OakInk's dict ``{"pose": (48,), "shape": (10,), "tsl": (3,)}``); grasps are (4, 4) poses
mapping gripper-frame points to object-frame points.

Pipeline (one jit): MANO forward -> hand-object contacts -> target (P_region, D_direct)
(:func:`hgd_jax.hand.demo_to_target`) -> cloud encoding -> (guided) annealed Langevin on
SE(3) (:mod:`hgd_jax.diffusion.grasp_sampler`) -> per-grasp constraint values -> optional sort by loss.

How things are passed
---------------------
* ``params``: the score network's parameter dict (``model.init`` / ``checkpoint.load_params``).
* ``config``: :class:`SampleConfig`, frozen and hashable -- everything static (model
  config, sampler schedule, init mode, guided on/off, hand model path, selection).  A
  new config compiles once; it is cached.  From a parameter file::

      params, model_cfg, _ = checkpoint.load_params(path)
      config = SampleConfig(model=model_cfg)            # or: params, config = api.load(path)

* ``knobs``: :class:`Knobs` (a pytree of float32 scalars, traced) -- Langevin step size,
  noise scale, guidance scale, guidance weights/tolerances, contact thresholds.  Changing
  them never recompiles.  Build with :func:`default_knobs` (keyword overrides by name).

Batches: :func:`sample` can be ``jax.vmap``-ed over objects and hands; close over the
static arguments (``config``, ``num_grasps``; vmap maps every keyword argument)::

    run = lambda c, m, k: hgd_jax.sample(params, c, m, k, num_grasps=100, config=config)
    res = jax.vmap(run)(clouds (B, N, 3), manos (ManoParams with (B, ...) leaves or a dict), keys (B, 2))

or use the pure :func:`make_sample_fn` and vmap / jit it yourself.  Value checks (NaN,
degenerate clouds) are skipped on tracers; shape checks always run.

Caches (compiled functions, hand models, parameter templates) are keyed by static values
only, and no factory or cache does array work: constants are NumPy, hand models are built
eagerly even when first requested under a trace, so nothing traced is ever cached.
"""
from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import gripper, se3, validation
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.diffusion import probability_flow
from hgd_jax.hand.contacts import ContactParams, default_config as default_contact_params
from hgd_jax.hand import loader as hand_loader
from hgd_jax.hand import mano as mano_lib  # the module (hgd_jax.hand re-exports functions by other names)
from hgd_jax.hand.targets import SOURCE_FALLBACK, demo_to_target

INIT_MODES = ("prior", "hand")
SCHEDULES = ("paper", "flow")  # names of SampleConfig.schedule
SELECT_MODES = ("none", "best", "clear")
DEFAULT_GRASPS_PER_CHUNK = 1024  # SampleConfig.grasps_per_chunk: the most grasps sampled at once


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """Static settings of :func:`sample` (hashable; each distinct value compiles once).

    model: the score network's :class:`ModelConfig` (must match ``params``).
    sampler: the Langevin schedule (:class:`SamplerConfig`; default the paper's 70 x 2 + 50),
      used when ``schedule == "paper"``.
    schedule: the sampler: ``"paper"`` (annealed Langevin with ``sampler``, 190 network calls
      by default), ``"flow"`` (the few-step probability-flow sampler,
      :func:`hgd_jax.diffusion.probability_flow.default_config`, 15 network calls) or a
      :class:`FlowConfig` (that flow schedule).  Both read the same :class:`Knobs`.
    init: ``"prior"`` (the paper: uniform rotations, Gaussian translations around the cloud
      mean) or ``"hand"`` (every chain starts at the hand-derived pose: orientation D_direct,
      grasp centre -- 0.1034 m along the approach axis -- on P_region; the authors' code).
    guided: constraint guidance on (HGDiffuser) or off (plain unguided sampling, same call).
    collision: also guide by ``gamma * penetration`` (knob ``gamma``, :mod:`hgd_jax.diffusion.guidance`;
      not in the paper; ~6x the CPU time per step at 100 grasps) and sort by it; off: the
      paper's guidance, and ``gamma`` is ignored.
    pads: also guide by ``pad_weight * pads_off_contacts`` (knob ``pad_weight``; the fraction of cloud
      points between the closing pads that the demonstrated hand does not touch; not in the
      paper, no part labels) and sort by it; off: ``pad_weight`` is ignored.
    mano_path: MANO ``.pkl`` (or its folder); None = ``$HGD_MANO_PATH`` if set, else the
      built-in hand.  side: ``"right"`` | ``"left"`` (left needs a MANO file).
    select: ``"none"`` (sampling order), ``"best"`` (sorted by constraint loss, lowest
      first; with ``num_keep`` the lowest-loss ones only) or ``"clear"`` (sorted by the loss
      plus the open hand's clearance of the cloud, :func:`hgd_jax.selection.clearance_terms`:
      ``300 /m x penetration + 1 x [a closing pad meets no cloud point]``, the weights of
      :func:`hgd_jax.selection.default_knobs`; with ``num_keep`` the lowest ones only).
    prior_trans_std: std of the prior's translations, network units (1 unit = 1/8 m).
    grasps_per_chunk: the most grasps sampled at once.  A request of more runs inside the one
      jitted call as ``ceil(num_grasps / grasps_per_chunk)`` equal chunks, one after another
      (``lax.map``), so memory is that of one chunk whatever ``num_grasps`` is (see
      :func:`make_sample_fn` for the chunks' keys and docs/reliability.md for the bytes).
    """

    model: model_lib.ModelConfig = model_lib.ModelConfig()
    sampler: sampler_lib.SamplerConfig = sampler_lib.SamplerConfig()
    schedule: str | probability_flow.FlowConfig = "paper"
    init: str = "prior"
    guided: bool = True
    collision: bool = False
    pads: bool = False
    mano_path: str | None = None
    side: str = "right"
    select: str = "none"
    prior_trans_std: float = 1.0
    grasps_per_chunk: int = DEFAULT_GRASPS_PER_CHUNK

    def __post_init__(self):
        if not isinstance(self.model, model_lib.ModelConfig):
            raise ValueError(f"config.model must be a ModelConfig, got {type(self.model).__name__}")
        if not isinstance(self.sampler, sampler_lib.SamplerConfig):
            raise ValueError(f"config.sampler must be a SamplerConfig, got {type(self.sampler).__name__}")
        if not isinstance(self.schedule, probability_flow.FlowConfig) and self.schedule not in SCHEDULES:
            raise ValueError(f"config.schedule must be one of {SCHEDULES} or a FlowConfig, got {self.schedule!r}")
        if self.init not in INIT_MODES:
            raise ValueError(f"config.init must be one of {INIT_MODES}, got {self.init!r}")
        if self.select not in SELECT_MODES:
            raise ValueError(f"config.select must be one of {SELECT_MODES}, got {self.select!r}")
        if self.side not in ("right", "left"):
            raise ValueError(f"config.side must be 'right' or 'left', got {self.side!r}")
        if not self.prior_trans_std > 0:
            raise ValueError(f"config.prior_trans_std must be > 0, got {self.prior_trans_std}")
        if isinstance(self.grasps_per_chunk, bool) or not isinstance(self.grasps_per_chunk, (int, np.integer)) \
                or self.grasps_per_chunk < 1:
            raise ValueError(f"config.grasps_per_chunk must be an int >= 1, got {self.grasps_per_chunk!r}")

    @property
    def sampler_config(self) -> sampler_lib.SamplerConfig | probability_flow.FlowConfig:
        """What ``schedule`` names: ``sampler`` for "paper", else the flow sampler's FlowConfig."""
        if self.schedule == "paper":
            return self.sampler
        return probability_flow.default_config() if self.schedule == "flow" else self.schedule


class Knobs(NamedTuple):
    """Traced runtime knobs (float32 scalars): changing them does not recompile."""

    sampler: sampler_lib.SamplerKnobs  # step_size, noise_scale, guidance_scale
    guidance: guidance.GuidanceKnobs  # beta, gamma [1/m], tau_region, collision_margin [m], tau_direct [rad]
    contact: ContactParams  # contact_dist [m], max_angle [rad], touch_dist [m]


def default_knobs(**overrides) -> Knobs:
    """Defaults of every knob (see the sub-modules); override any by its field name, e.g.
    ``default_knobs(guidance_scale=10.0, tau_region=0.02, contact_dist=0.01)``."""
    groups = {"sampler": sampler_lib.default_knobs()._asdict(),
              "guidance": guidance.default_knobs()._asdict(),
              "contact": default_contact_params()._asdict()}
    for name, value in overrides.items():
        for g in groups.values():
            if name in g:
                g[name] = value
                break
        else:
            known = sorted(k for g in groups.values() for k in g)
            raise ValueError(f"unknown knob {name!r}; known: {known}")
    return _as_knobs(Knobs(sampler_lib.SamplerKnobs(**groups["sampler"]),
                           guidance.GuidanceKnobs(**groups["guidance"]),
                           ContactParams(**groups["contact"])))


def _as_knobs(knobs) -> Knobs:
    """Knobs with float32 scalar leaves (same dtypes always -> no retrace on value changes)."""
    if not isinstance(knobs, Knobs):
        raise ValueError(f"knobs must be hgd_jax.api.Knobs (see default_knobs), got {type(knobs).__name__}")
    knobs = Knobs(sampler_lib.SamplerKnobs(*knobs.sampler), guidance.GuidanceKnobs(*knobs.guidance),
                  ContactParams(*knobs.contact))
    for name, x in zip(("sampler", "guidance", "contact"), knobs):
        for field, v in x._asdict().items():
            if np.shape(v) != ():
                raise ValueError(f"knob {name}.{field} must be a scalar, got shape {np.shape(v)}")
            if not isinstance(v, jax.core.Tracer) and not np.isfinite(np.asarray(v, np.float64)):
                raise ValueError(f"knob {name}.{field} is not finite: {v}")
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), knobs)


class SampleResult(NamedTuple):
    """What :func:`sample` returns (K = num_keep or num_grasps; leading batch axes under vmap).

    grasps (K, 4, 4): gripper -> object frame, metres.
    region_distance (K,): grasp centre to P_region [m]; angle (K,): symmetric geodesic angle
      to D_direct [rad]; loss (K,): beta * ReLU(d - tau_region) + ReLU(angle - tau_direct)
      (+ gamma * penetration with ``config.collision``, + pad_weight * pads_off_contacts with
      ``config.pads``): the guidance loss.
    index (K,) int32: each grasp's chain index among the num_grasps samples.
    target: :class:`hgd_jax.diffusion.guidance.GraspTarget` (point P_region (3,) m, rot D_direct (3, 3)).
    source int32: 0 = P_region from contacts, 1 = fallback (object point nearest the palm
      centre); num_contacts int32.
    penetration (K,): depth [m] of the deepest cloud point inside the open hand's boxes
      (:func:`hgd_jax.diffusion.guidance.penetration`); 0 = the open hand touches no cloud point.
    finite (K,) bool: the grasp pose and its loss are finite (no NaN / inf).  False marks
      garbage (e.g. NaN parameters); :func:`sample` raises on it outside ``jit`` unless
      ``on_nonfinite`` says otherwise.
    fallback bool: the hand touches no cloud point (``source == 1``), so P_region is only the
      cloud point nearest the palm centre and the guidance follows the hand's orientation
      alone -- usually cloud and hand in different frames or units; :func:`sample` warns
      outside ``jit`` (``on_fallback``).
    hand_distance float32: the hand's palm centre to the nearest cloud point [m]; a
      demonstration touches the object at ~0.01 m, a hand in another frame is metres away.
    """

    grasps: jax.Array
    region_distance: jax.Array
    angle: jax.Array
    loss: jax.Array
    index: jax.Array
    target: guidance.GraspTarget
    source: jax.Array
    num_contacts: jax.Array
    penetration: jax.Array
    finite: jax.Array
    fallback: jax.Array
    hand_distance: jax.Array

    @property
    def ok(self) -> jax.Array:
        """(K,) bool: finite grasps guided by real contacts (``finite & ~fallback``)."""
        return self.finite & ~self.fallback[..., None]


def hand_pose(target: guidance.GraspTarget) -> jax.Array:
    """The hand-derived grasp (4, 4): orientation D_direct, grasp centre on P_region."""
    rot = jnp.asarray(target.rot)
    return se3.make_pose(rot, target.point - gripper.GRASP_CENTER[2] * rot[:, 2])


def chunking(num_grasps: int, grasps_per_chunk: int) -> tuple[int, int]:
    """(number of chunks, grasps per chunk) that sample ``num_grasps`` grasps: the fewest
    equal chunks of at most ``grasps_per_chunk`` (the last is padded, its extra grasps dropped)."""
    chunks = -(-int(num_grasps) // int(grasps_per_chunk))
    return chunks, -(-int(num_grasps) // chunks)


def _order_none(loss: jax.Array) -> jax.Array:
    """Sampling order."""
    return jnp.arange(loss.shape[0], dtype=jnp.int32)


def _order_best(loss: jax.Array) -> jax.Array:
    """Lowest constraint loss first (stable: ties keep sampling order)."""
    return jnp.argsort(loss, stable=True).astype(jnp.int32)


def clearance_score(poses: jax.Array, cloud: jax.Array, loss: jax.Array) -> jax.Array:
    """(B,) the ``select="clear"`` score of poses (B, 4, 4) on cloud (N, 3): ``loss`` plus
    ``clear_weight * penetration + empty_weight * empty`` (:mod:`hgd_jax.selection`, its
    default weights), lower is better."""
    from hgd_jax import selection  # the selection module loads the discriminator's layers
    return loss + selection.clearance_score(poses, cloud)


# SampleConfig.select -> fn(loss (B,)) -> order (B,) int32 of the num_grasps grasps; num_keep keeps the first
# ("clear" orders _order_best by clearance_score instead of the loss)
_ORDERS = {"none": _order_none, "best": _order_best, "clear": _order_best}


def make_sample_fn(config: SampleConfig, num_grasps: int, num_keep: int | None = None):
    """Pure ``fn(params, cloud, mano, key, knobs, hand) -> SampleResult`` (jit / vmap it).

    cloud (N, 3) m; mano :class:`ManoParams` (1-d leaves); key a PRNG key; knobs
    :class:`Knobs`; hand the :class:`HandModel` (see :func:`resolve_hand`).  No input
    value checks here -- :func:`sample` does them.

    Chunks: with ``num_grasps <= config.grasps_per_chunk`` all grasps are one batch drawn
    from ``key``.  A larger request runs as C = ``ceil(num_grasps / grasps_per_chunk)``
    chunks of ``ceil(num_grasps / C)`` grasps each, one after another inside the jitted
    call (``lax.map``; memory of one chunk); chunk ``i`` is the unchunked sample of that many
    grasps with key ``jax.random.split(key, C)[i]``, and the grasps are concatenated in
    chunk order (the padding grasps of the last chunk dropped) before ``select`` /
    ``num_keep``.  So the same request is deterministic, and a chunked request draws other
    random numbers than one batch of all the grasps would.
    """
    num_grasps = _count(num_grasps, "num_grasps")
    if num_keep is not None:
        num_keep = _count(num_keep, "num_keep")
        if num_keep > num_grasps:
            raise ValueError(f"num_keep must be in [1, num_grasps={num_grasps}], got {num_keep}")
    init = "pose" if config.init == "hand" else "prior"
    chunks, per_chunk = chunking(num_grasps, config.grasps_per_chunk)
    grasp_fn = sampling.make_grasp_sampler(config.model, config.sampler_config, per_chunk, guided=config.guided,
                                           init=init, prior_trans_std=config.prior_trans_std,
                                           collision=config.collision, pads=config.pads)
    order = _ORDERS[config.select] if num_keep is None else _order_best

    def one_chunk(params, cloud, key, knobs: Knobs, target, init_pose):
        """Grasps (c, 4, 4) and their per-grasp values for one chunk of ``per_chunk`` chains."""
        poses = grasp_fn(params, cloud, key, knobs.sampler, target, knobs.guidance, init_pose)
        rot, trans = se3.pose_rot(poses), se3.pose_trans(poses)
        pen = guidance.penetration(rot, trans, cloud, knobs.guidance.collision_margin)  # (c,) m
        loss = guidance.guidance_loss(rot, trans, target, cloud, knobs.guidance,
                                      collision=False, pads=config.pads)  # (c,)
        if config.collision:  # the same term as guidance_loss's, from the penetration already at hand
            loss = loss + knobs.guidance.gamma * pen
        vals = guidance.constraint_values(poses, target)
        return poses, vals["region_distance"], vals["angle"], loss, pen

    def fn(params, cloud, mano, key, knobs: Knobs, hand):
        out = mano_lib.forward(hand, mano)
        demo = demo_to_target(out, cloud, knobs.contact)
        touched = demo.contact_mask.astype(cloud.dtype) if config.pads else None  # (N,)
        target = guidance.GraspTarget(demo.point, demo.rot, touched)
        init_pose = hand_pose(target)
        if chunks == 1:
            per_grasp = one_chunk(params, cloud, key, knobs, target, init_pose)
        else:
            stacked = jax.lax.map(lambda k: one_chunk(params, cloud, k, knobs, target, init_pose),
                                  jax.random.split(key, chunks))  # leaves (C, c, ...)
            per_grasp = jax.tree_util.tree_map(lambda x: x.reshape(-1, *x.shape[2:])[:num_grasps], stacked)
        poses, dist, angle, loss, pen = per_grasp
        index = order(clearance_score(poses, cloud, loss) if config.select == "clear" else loss)
        if num_keep is not None:
            index = index[:num_keep]
        finite = jnp.all(jnp.isfinite(poses), axis=(-2, -1)) & jnp.isfinite(loss)
        hand_distance = jnp.min(jnp.linalg.norm(cloud - out.palm_centre, axis=-1))
        return SampleResult(poses[index], dist[index], angle[index], loss[index], index, target, demo.source,
                            demo.num_contacts, pen[index], finite[index], demo.source == SOURCE_FALLBACK,
                            hand_distance)

    return fn


def _count(n, name: str) -> int:
    """``n`` as an int >= 1: a Python or NumPy integer (a float such as 2.7, or a bool, is refused)."""
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise ValueError(f"{name} must be an int >= 1, got {n!r} ({type(n).__name__})")
    if n < 1:
        raise ValueError(f"{name} must be >= 1, got {n}")
    return int(n)


@functools.lru_cache(maxsize=64)
def _jitted(config: SampleConfig, num_grasps: int, num_keep: int | None):
    return jax.jit(make_sample_fn(config, num_grasps, num_keep))


@functools.lru_cache(maxsize=8)
def _load_hand(path: str | None, side: str) -> mano_lib.HandModel:
    return hand_loader.hand_model(path, side)


def resolve_hand(config: SampleConfig) -> mano_lib.HandModel:
    """The hand model of ``config`` (MANO file from config.mano_path / $HGD_MANO_PATH, else
    the built-in hand); loaded once per resolved path."""
    p = mano_lib.resolve_mano_path(config.mano_path, config.side)
    return _load_hand(None if p is None else str(p), config.side)


@functools.lru_cache(maxsize=16)
def _param_template(model_cfg):
    return jax.eval_shape(lambda: model_lib.init(jax.random.PRNGKey(0), model_cfg))


def _check_params(params, model_cfg):
    want = _param_template(model_cfg)
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(want):
        raise ValueError("params do not match config.model (different parameter tree); pass the "
                         "ModelConfig the params were made with, e.g. SampleConfig(model=load_params(p)[1])")
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(want)):
        if tuple(np.shape(a)) != tuple(b.shape):
            raise ValueError(f"params do not match config.model: a leaf has shape {np.shape(a)}, "
                             f"the model expects {b.shape}")


def _as_mano(mano) -> mano_lib.ManoParams:
    if isinstance(mano, mano_lib.ManoParams):
        mano = mano_lib.mano_params(pose=mano.pose, shape=mano.shape, trans=mano.trans)
    elif isinstance(mano, Mapping):
        mano = mano_lib.mano_params(mano)
    else:
        raise ValueError(f"mano must be ManoParams or a dict with keys pose, shape, tsl; got {type(mano).__name__}")
    return mano_lib.check_params(mano)


def _check_key(key):
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"key must be a single PRNG key, got shape {key.shape}")
        return key
    s = tuple(np.shape(key))
    dtype = getattr(key, "dtype", None)
    dtype = np.asarray(key).dtype if dtype is None else np.dtype(dtype)
    if s != (2,) or dtype != np.uint32:
        raise ValueError(f"key must be a jax.random.PRNGKey(seed) (shape (2,) uint32) or jax.random.key(seed), "
                         f"got shape {s} dtype {dtype}")
    return key


DEFAULT_SEED = 0  # key=None in sample() means jax.random.PRNGKey(DEFAULT_SEED)


def sample(params, cloud, mano, key=None, *, num_grasps: int = 1, num_keep: int | None = None,
           config: SampleConfig | None = None, knobs: Knobs | None = None,
           hand: mano_lib.HandModel | None = None, on_nonfinite: str = "error",
           on_fallback: str = "warn") -> SampleResult:
    """Sample grasps for one object from one human demonstration (jitted, cached).

    Composes with JAX: callable eagerly or inside ``jax.jit`` / ``jax.vmap`` / ``jax.grad``
    (the first call may be inside a trace; nothing traced is cached).  Static arguments
    (``num_grasps``, ``num_keep``, ``config``, ``hand`` choice) select a compiled function;
    array arguments (``params``, ``cloud``, ``mano``, ``key``, ``knobs``) may be tracers.
    Repeated calls on one call path give identical grasps; an eager call and one nested in
    another ``jit`` compile different XLA programs, and the guided sampler amplifies their
    float32 rounding differences, so their grasps differ (same target, same distribution).

    Args:
      params: score-network parameters (a pytree of arrays) for ``config.model``.
      cloud: (N, 3) object point cloud, metres, object frame; N >= 16, finite.
      mano: the demonstrating hand in the object frame: :class:`ManoParams` or OakInk's
        dict (pose (48,) axis-angle [rad], shape (10,), tsl (3,) [m]).
      key: PRNG key (``jax.random.PRNGKey`` or ``jax.random.key``); None means the fixed
        key ``jax.random.PRNGKey(DEFAULT_SEED)`` (DEFAULT_SEED = 0), so the three-argument
        call ``sample(params, cloud, mano)`` is deterministic.  May be passed positionally.
      num_grasps: number of Langevin chains (static).  More than ``config.grasps_per_chunk``
        (1024 by default) run as equal chunks one after another inside the call, so memory
        stays that of one chunk (:func:`make_sample_fn` says which keys the chunks use).
      num_keep: keep only the ``num_keep`` lowest-loss grasps (implies sorting; static).
      config: :class:`SampleConfig` (static; default: paper schedule, guided, prior init,
        default ModelConfig).
      knobs: :class:`Knobs` (traced; default :func:`default_knobs`).
      hand: a :class:`HandModel` overriding ``config.mano_path`` (default: the model of
        :func:`resolve_hand`, built once, eagerly).
      on_nonfinite: what an eager call does when a returned grasp is not finite
        (``result.finite`` False): ``"error"`` (default) raises :class:`SampleError`,
        ``"warn"`` warns (:class:`NonFiniteGraspsWarning`), ``"ignore"`` returns it flagged.
      on_fallback: what an eager call does when the hand touches no cloud point
        (``result.fallback``, ``source == 1``): ``"warn"`` (default,
        :class:`FallbackTargetWarning`), ``"error"`` (:class:`SampleError`) or ``"ignore"``.
        Both messages say what to check.  Inside ``jit`` / ``vmap`` / ``grad`` nothing can
        raise on values: read ``result.finite``, ``result.fallback`` (or ``result.ok``).

    Returns:
      :class:`SampleResult`: grasps (K, 4, 4) gripper -> object frame [m] with K =
      num_keep or num_grasps, per-grasp region_distance [m], angle [rad], loss,
      penetration [m], chain index, the target (P_region [m], D_direct), its source and
      the number of contact points.

    Differentiability (``jax.grad`` through ``sample``; the sampler is a deterministic
    function of its inputs for a fixed key):
      * w.r.t. ``cloud``, ``params`` and the continuous knobs (step_size, noise_scale,
        guidance_scale, refine_guidance, beta, tau_region, tau_direct; gamma and
        collision_margin with ``config.collision``, pad_weight and pad_softness with
        ``config.pads``): finite gradients.  Through the *guided* chain they are the
        derivatives of a chaotic map and grow with the number of noisy levels (norm ~1e3
        after 10 levels x 2 steps, ~1e7 after 20, ~1e24 with the paper's 70 x 2 + 50),
        useless for optimisation; unguided ones stay O(1-100).
        See docs/composing.md for the measurements and what to differentiate instead.
      * w.r.t. the hand's global rotation ``mano.pose[:3]``: nonzero through D_direct
        (``R_root @ HAND_TO_GRIPPER``), which steers the guided grasps and is returned.
      * w.r.t. the hand's translation ``mano.trans``, finger pose ``mano.pose[3:]``,
        shape ``mano.shape`` and the contact knobs (contact_dist, max_angle,
        touch_dist): exactly 0, and that is the true derivative: these enter only through
        the contact selection, a discrete mask of cloud points (P_region is the mean of
        the selected cloud points, or the cloud point nearest the palm centre when none
        is selected), so the target is piecewise constant in them -- it jumps when a
        point enters or leaves the contact set and does not move in between.
      * integer outputs (``index``, ``source``, ``num_contacts``) and the ``select``
        order carry no gradient.

    Raises:
      ValueError on bad inputs (value checks are skipped for tracers; shape checks always run).
      :class:`SampleError` (a ValueError) from an eager call whose grasps are not finite, or
      whose target is a fallback with ``on_fallback="error"``.
    """
    config = SampleConfig() if config is None else config
    if not isinstance(config, SampleConfig):
        raise ValueError(f"config must be a SampleConfig, got {type(config).__name__}")
    validation.check_cloud(cloud)
    mano = _as_mano(mano)
    key = jax.random.PRNGKey(DEFAULT_SEED) if key is None else _check_key(key)
    _check_params(params, config.model)
    knobs = default_knobs() if knobs is None else _as_knobs(knobs)
    if hand is None:
        hand = resolve_hand(config)
    elif not isinstance(hand, mano_lib.HandModel):
        raise ValueError(f"hand must be a HandModel, got {type(hand).__name__}")
    _check_policy(on_nonfinite, "on_nonfinite")
    _check_policy(on_fallback, "on_fallback")
    num_grasps = _count(num_grasps, "num_grasps")
    num_keep = None if num_keep is None else _count(num_keep, "num_keep")
    fn = _jitted(config, num_grasps, num_keep)
    result = fn(params, jnp.asarray(cloud, jnp.float32), mano, key, knobs, hand)
    if validation.concrete(result.grasps):  # eager: the values exist, so they can be checked here
        _report(result, params, cloud, mano, knobs, on_nonfinite, on_fallback)
    return result


POLICIES = ("error", "warn", "ignore")  # values of sample's on_nonfinite / on_fallback


class SampleError(ValueError):
    """:func:`sample` returned no usable grasps (non-finite, or a fallback target with
    ``on_fallback="error"``); ``.result`` holds the :class:`SampleResult` for inspection."""

    def __init__(self, message: str, result: SampleResult):
        super().__init__(message)
        self.result = result


class NonFiniteGraspsWarning(UserWarning):
    """Some grasps :func:`sample` returned are NaN / inf (``on_nonfinite="warn"``)."""


class FallbackTargetWarning(UserWarning):
    """The demonstrated hand touches no cloud point: the target is a fallback (``source == 1``)."""


def _check_policy(value, name: str) -> None:
    if value not in POLICIES:
        raise ValueError(f"{name} must be one of {POLICIES}, got {value!r}")


def _nonfinite_leaves(tree) -> list[str]:
    """Paths of the leaves of ``tree`` that hold NaN or inf."""
    return [jax.tree_util.keystr(path) for path, x in jax.tree_util.tree_leaves_with_path(tree)
            if not np.all(np.isfinite(np.asarray(x, np.float64)))]


def _nonfinite_message(result: SampleResult, params) -> str:
    finite = np.asarray(result.finite)
    bad = np.flatnonzero(~finite)
    msg = (f"{len(bad)} of {len(finite)} sampled grasps are not finite (NaN or inf; grasps "
           f"{bad[:10].tolist()}{' ...' if len(bad) > 10 else ''})")
    leaves = _nonfinite_leaves(params)
    if leaves:
        return (f"{msg}: params hold NaN or inf in {len(leaves)} leaves (e.g. {leaves[0]}); load a parameter "
                f"file that hgd_jax.train.checkpoint.load_params accepts")
    return (f"{msg}; params and inputs are finite, so check the knobs (step_size, noise_scale, guidance_scale "
            f"too large?) and the cloud's scale (metres)")


def _fallback_message(result: SampleResult, cloud, mano: mano_lib.ManoParams, knobs: Knobs) -> str:
    c = np.asarray(cloud, np.float64)
    centre, extent = (c.min(0) + c.max(0)) / 2, float(np.ptp(c, axis=0).max())
    tsl = np.asarray(mano.trans, np.float64)
    fmt = lambda v: "[" + ", ".join(f"{x:.3g}" for x in v) + "]"  # noqa: E731
    return (f"the demonstrated hand touches none of the {len(c)} cloud points (no point within contact_dist = "
            f"{float(knobs.contact.contact_dist):.3g} m of its palm side; its palm centre is "
            f"{float(result.hand_distance):.3g} m from the nearest one), so P_region fell back to the cloud point "
            f"nearest the palm (result.source == 1, result.fallback): the grasps follow the hand's orientation "
            f"only.  Check that cloud and hand are in the same frame (the object frame) and in metres: the cloud's "
            f"centre is {fmt(centre)} m, its extent {extent:.3g} m; the hand's translation (tsl) is {fmt(tsl)} m")


def _report(result: SampleResult, params, cloud, mano, knobs: Knobs, on_nonfinite: str, on_fallback: str) -> None:
    """Raise or warn (outside jit) on non-finite grasps and on a fallback target, as the policies say."""
    if on_nonfinite != "ignore" and not bool(np.all(np.asarray(result.finite))):
        msg = _nonfinite_message(result, params)
        if on_nonfinite == "error":
            raise SampleError(msg, result)
        warnings.warn(msg, NonFiniteGraspsWarning, stacklevel=3)
    if on_fallback != "ignore" and bool(np.any(np.asarray(result.fallback))):
        msg = _fallback_message(result, cloud, mano, knobs)
        if on_fallback == "error":
            raise SampleError(msg, result)
        warnings.warn(msg, FallbackTargetWarning, stacklevel=3)


def load(path: str, **overrides) -> tuple[dict, SampleConfig]:
    """Parameter file -> (params, SampleConfig(model=<the file's ModelConfig>, **overrides))."""
    from hgd_jax.train import checkpoint
    params, model_cfg, _ = checkpoint.load_params(path)
    return params, SampleConfig(model=model_cfg, **overrides)
