"""The denoising trajectory: the grasps of the annealed Langevin sampler at every k-th step.

The same sampler as :mod:`hgd_jax.diffusion.grasp_sampler` with a
:class:`~hgd_jax.diffusion.langevin.SamplerConfig` (the paper's schedule), step for step
and key for key, except that it also returns the chains' states along the way:

* step 0 is the start (the prior sample, or the hand-derived pose with ``init="pose"``);
* step ``s`` is the state after ``s`` Langevin updates: the annealed steps come first
  (``num_levels * steps_per_level`` of them, ``steps_per_level`` per noise level), then the
  ``refine_steps`` noise-free steps at t_min;
* the last recorded step is always ``num_steps``: its grasps are the sampler's output.

:func:`recorded_steps` lists the step indices of the recorded frames (every
``record_every``-th step, plus the last).  :func:`make_trajectory_sampler` is the pure
function (jit it, vmap it over objects); :func:`sample_trajectory` is the
demonstration-to-trajectory counterpart of :func:`hgd_jax.api.sample` (MANO forward ->
target -> trajectory), jitted and cached.

Units and frames: metres, object frame; poses (F, B, 4, 4) map gripper-frame points to
object-frame points, F frames of B chains.  Memory: the sampler keeps every step's
(B, 3, 3) and (B, 3) state (about 48 bytes per grasp and step: 0.9 MB for 100 grasps
and the paper's 190 steps) and returns the recorded ones.

The probability-flow schedule (:mod:`hgd_jax.diffusion.probability_flow`) has no
trajectory here: a :class:`FlowConfig` raises ValueError.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3, validation
from hgd_jax.diffusion import guidance
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.nn import score_network as model_lib


def _check_schedule(sampler_cfg) -> sampler_lib.SamplerConfig:
    if not isinstance(sampler_cfg, sampler_lib.SamplerConfig):
        raise ValueError("trajectories are recorded for the annealed Langevin schedule only (a SamplerConfig), "
                         f"got {type(sampler_cfg).__name__}")
    return sampler_cfg


def recorded_steps(sampler_cfg: sampler_lib.SamplerConfig, record_every: int = 1) -> np.ndarray:
    """Step indices (F,) int32 of the recorded frames: 0, k, 2k, ... and always ``num_steps``.

    ``record_every`` (k) >= 1.  Step s = the state after s Langevin updates (annealed
    steps first, then the refine steps)."""
    cfg = _check_schedule(sampler_cfg)
    k = int(record_every)
    if k < 1:
        raise ValueError(f"record_every must be >= 1, got {record_every}")
    steps = np.arange(0, cfg.num_steps + 1, k)
    if steps[-1] != cfg.num_steps:
        steps = np.append(steps, cfg.num_steps)
    return steps.astype(np.int32)


def make_langevin_trajectory(cfg: sampler_lib.SamplerConfig):
    """Factory: ``run(score_fn, rot0, trans0, key, knobs) -> (rots (S+1, B, 3, 3), trans (S+1, B, 3))``.

    The states of :func:`hgd_jax.diffusion.langevin.make_langevin_sampler`'s ``run`` after
    every step, the start first (S = ``cfg.num_steps``; translations in network units):
    the same updates, the same key splits, the same loop structure (a scan over levels of
    ``steps_per_level`` unrolled steps, then a scan over the refine steps), so the last
    state is that sampler's output."""
    _check_schedule(cfg)
    times = sampler_lib.level_times(cfg)  # (K + 1,) NumPy
    sig_min = diffusion.sigma_static(cfg.t_min)

    def run(score_fn, rot0, trans0, key, knobs: sampler_lib.SamplerKnobs):
        def step(state: sampler_lib.LangevinState, level: diffusion.NoiseLevel, noise):
            key, sub = jax.random.split(state.key)
            c = knobs.step_size * jnp.square(diffusion.sigma(level.t) / sig_min)
            s = score_fn(state.rot, state.trans, level)  # (B, 6)
            z = jax.random.normal(sub, s.shape, s.dtype)  # (B, 6)
            v = 0.5 * c * s + noise * knobs.noise_scale * jnp.sqrt(c) * z  # (B, 6)
            return sampler_lib.LangevinState(se3.so3_exp(v[:, 3:]) @ state.rot, state.trans + v[:, :3], key)

        def recorded(state):
            return state, (state.rot, state.trans)

        def level(state, xs):
            lv = diffusion.NoiseLevel(*xs)
            return jax.lax.scan(lambda s, _: recorded(step(s, lv, 1.0)), state, None,
                                length=cfg.steps_per_level, unroll=True)

        state = sampler_lib.LangevinState(rot0, trans0, key)
        idx = jnp.arange(cfg.num_levels, dtype=jnp.int32)
        state, (rots, trans) = jax.lax.scan(level, state, (times[:-1], idx), unroll=cfg.unroll)
        b = rot0.shape[0]
        rots = [rot0[None], rots.reshape(-1, b, 3, 3)]
        trans = [trans0[None], trans.reshape(-1, b, 3)]
        if cfg.refine_steps:
            last = diffusion.NoiseLevel(times[-1], jnp.int32(cfg.num_levels))
            state, (r_ref, t_ref) = jax.lax.scan(lambda s, _: recorded(step(s, last, 0.0)), state, None,
                                                 length=cfg.refine_steps, unroll=cfg.unroll)
            rots.append(r_ref)
            trans.append(t_ref)
        return jnp.concatenate(rots), jnp.concatenate(trans)

    return run


def make_trajectory_sampler(model_cfg: model_lib.ModelConfig, sampler_cfg: sampler_lib.SamplerConfig,
                            num_grasps: int, *, guided: bool = True, init: str = "prior",
                            prior_trans_std: float = 1.0, collision: bool = False, pads: bool = False,
                            record_every: int = 1):
    """Build ``fn(params, cloud, key, knobs, target, gknobs, init_pose) -> poses (F, num_grasps, 4, 4)``.

    Arguments and options as :func:`hgd_jax.diffusion.grasp_sampler.make_grasp_sampler`
    (cloud (N, 3) metres, object frame; knobs :class:`SamplerKnobs`; target
    :class:`GraspTarget`; gknobs :class:`GuidanceKnobs`; init_pose (4, 4) metres, used when
    ``init == "pose"``); frame f holds the grasps after ``recorded_steps(sampler_cfg,
    record_every)[f]`` steps, every rotation re-orthonormalised as the sampler's output is,
    so the last frame is that sampler's output for the same inputs.
    """
    if init not in ("prior", "pose"):
        raise ValueError(f"init must be 'prior' or 'pose', got {init!r}")
    if int(num_grasps) < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    num_grasps = int(num_grasps)
    frames = recorded_steps(sampler_cfg, record_every)  # NumPy constant
    run = make_langevin_trajectory(sampler_cfg)
    times = sampler_lib.level_times(sampler_cfg)

    def fn(params, cloud, key, knobs, target, gknobs, init_pose):
        norm = diffusion.normalize_cloud(cloud, model_cfg.trans_scale)
        feat = model_lib.encode_object(params, norm.cloud, model_cfg)  # (D,)
        score = diffusion.make_score_fn(params, feat, model_cfg, times)
        if guided:
            def loss(rot, trans_n):
                trans = diffusion.from_network(trans_n, norm)
                return guidance.guidance_loss(rot, trans, target, cloud, gknobs, collision=collision, pads=pads)
            score = sampler_lib.guided_score(score, loss, sampler_lib.guidance_schedule(sampler_cfg, knobs))
        key, k_init = jax.random.split(key)
        rot0, trans0 = sampler_lib.initial_grasps(k_init, num_grasps, init, init_pose, norm, prior_trans_std)
        rots, trans_n = run(score, rot0, trans0, key, knobs)  # (S + 1, B, ...)
        rots, trans_n = rots[frames], trans_n[frames]
        rots = se3.quat_to_matrix(se3.matrix_to_quat(rots))
        return se3.make_pose(rots, diffusion.from_network(trans_n, norm))  # (F, B, 4, 4)

    return fn


class TrajectoryResult(NamedTuple):
    """What :func:`sample_trajectory` returns.

    poses (F, G, 4, 4): gripper -> object frame [m], frame f after ``steps[f]`` sampler steps;
      ``poses[-1]`` are the sampled grasps (``hgd_jax.sample(...).grasps`` with
      ``select="none"``, same inputs).
    steps (F,) int32: step index of each frame (0 = the start, last = num_steps).
    target: :class:`hgd_jax.diffusion.guidance.GraspTarget` (P_region [m], D_direct (3, 3)).
    """

    poses: jax.Array
    steps: np.ndarray
    target: guidance.GraspTarget


def _make_demo_trajectory_fn(config, num_grasps: int, record_every: int):
    from hgd_jax import api
    from hgd_jax.hand import mano as mano_lib
    from hgd_jax.hand.targets import demo_to_target

    init = "pose" if config.init == "hand" else "prior"
    traj = make_trajectory_sampler(config.model, config.sampler_config, num_grasps, guided=config.guided, init=init,
                                   prior_trans_std=config.prior_trans_std, collision=config.collision,
                                   pads=config.pads, record_every=record_every)

    def fn(params, cloud, mano, key, knobs, hand):
        demo = demo_to_target(mano_lib.forward(hand, mano), cloud, knobs.contact)
        touched = demo.contact_mask.astype(cloud.dtype) if config.pads else None
        target = guidance.GraspTarget(demo.point, demo.rot, touched)
        poses = traj(params, cloud, key, knobs.sampler, target, knobs.guidance, api.hand_pose(target))
        return poses, guidance.GraspTarget(demo.point, demo.rot)

    return fn


@functools.lru_cache(maxsize=16)
def _jitted(config, num_grasps: int, record_every: int):
    return jax.jit(_make_demo_trajectory_fn(config, num_grasps, record_every))


def sample_trajectory(params, cloud, mano, key=None, *, num_grasps: int = 1, config=None, knobs=None, hand=None,
                      record_every: int = 1) -> TrajectoryResult:
    """The denoising trajectory of :func:`hgd_jax.api.sample` for one object and one demonstration.

    Arguments as :func:`hgd_jax.api.sample` (params, cloud (N, 3) m, mano
    :class:`ManoParams` or OakInk's dict, key, num_grasps, config :class:`SampleConfig`
    whose schedule is ``"paper"``, knobs, hand); ``record_every``: keep every k-th step
    (the last step is always kept).  ``config.select`` is ignored: chains stay in sampling
    order.  Jitted and cached per (config, num_grasps, record_every).

    Raises ValueError on bad inputs and for a flow schedule.
    """
    from hgd_jax import api
    from hgd_jax.hand import mano as mano_lib

    config = api.SampleConfig() if config is None else config
    if not isinstance(config, api.SampleConfig):
        raise ValueError(f"config must be a SampleConfig, got {type(config).__name__}")
    steps = recorded_steps(config.sampler_config, record_every)
    validation.check_cloud(cloud)
    if isinstance(mano, mano_lib.ManoParams):
        mano = mano_lib.mano_params(pose=mano.pose, shape=mano.shape, trans=mano.trans)
    else:
        mano = mano_lib.mano_params(mano)
    mano = mano_lib.check_params(mano)
    key = jax.random.PRNGKey(api.DEFAULT_SEED) if key is None else key
    if knobs is None:
        knobs = api.default_knobs()
    elif not isinstance(knobs, api.Knobs):
        raise ValueError(f"knobs must be hgd_jax.api.Knobs (see default_knobs), got {type(knobs).__name__}")
    knobs = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), knobs)
    hand = api.resolve_hand(config) if hand is None else hand
    if int(num_grasps) < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    poses, target = _jitted(config, int(num_grasps), int(record_every))(
        params, jnp.asarray(cloud, jnp.float32), mano, key, knobs, hand)
    return TrajectoryResult(poses, steps, target)
