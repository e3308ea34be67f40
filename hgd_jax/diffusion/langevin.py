"""Annealed Langevin dynamics on SE(3), built from a score function (score_sde style).

A *score function* is ``score(rot (B,3,3), trans (B,3), level) -> (B, 6)``, with
``level`` a :class:`hgd_jax.diffusion.score_matching.NoiseLevel` (time t and its row in
:func:`level_times`, so a network can precompute its per-level conditioning): translation
part first (network units), rotation part last, both world-frame (left) tangent
coordinates.  Guidance composes with it: :func:`guided_score` returns
``score - alpha * grad L`` where the gradient of a per-grasp loss is taken by
``jax.grad`` in the same tangent coordinates.

The schedule (authors' code): ``num_levels`` diffusion times evenly spaced from t_max
to t_min, ``steps_per_level`` Langevin steps each, then ``refine_steps`` noise-free
steps at t_min.  At level k the step is ``c_k = step_size * (sigma_k / sigma_min)^2``
and

    v = c_k / 2 * s(H, t_k) + noise_scale * sqrt(c_k) * z,   z ~ N(0, I_6)
    t' <- t' + v_trans,   R <- Exp(v_rot) R        (updates stay on SE(3))

Static sizes live in :class:`SamplerConfig`; step size, noise scale and guidance scale
are traced (:class:`SamplerKnobs`), so changing them does not recompile.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3
from hgd_jax.diffusion import score_matching as diffusion

ScoreFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    num_levels: int = 70
    steps_per_level: int = 2
    refine_steps: int = 50
    t_max: float = 1.0
    t_min: float = diffusion.T_MIN_SAMPLE
    unroll: int = 1  # lax.scan unroll of the level loop (fewer loop iterations on GPU)

    def __post_init__(self):
        if self.num_levels < 1 or self.steps_per_level < 1 or self.refine_steps < 0:
            raise ValueError(f"bad sampler sizes: {self}")
        if not 0 < self.t_min < self.t_max <= 1.0:
            raise ValueError(f"need 0 < t_min < t_max <= 1, got {self.t_min}, {self.t_max}")

    @property
    def num_steps(self) -> int:
        return self.num_levels * self.steps_per_level + self.refine_steps


def level_times(cfg: SamplerConfig) -> np.ndarray:
    """Diffusion times of the levels, then t_min for the refinement steps: (num_levels + 1,) float32.

    A NumPy constant (a function of the static config only), so factories can build it at
    any time, inside a trace or not, and close over it without capturing a tracer."""
    return np.concatenate([np.linspace(cfg.t_max, cfg.t_min, cfg.num_levels), [cfg.t_min]]).astype(np.float32)


def small_sampler_config() -> SamplerConfig:
    """A short schedule (20 levels x 2 steps + 10 refine steps = 50 steps) for CPU tests and smoke runs."""
    return SamplerConfig(num_levels=20, steps_per_level=2, refine_steps=10)


class SamplerKnobs(NamedTuple):
    step_size: jax.Array  # c at sigma_min (authors: 1e-3)
    noise_scale: jax.Array  # multiplies sqrt(c) z (authors: 0.5)
    guidance_scale: jax.Array  # alpha (authors' code: 20)
    refine_guidance: jax.Array  # alpha's multiplier in the noise-free refine steps (paper: 1)


def default_knobs(step_size: float = 1e-3, noise_scale: float = 0.5, guidance_scale: float = 20.0,
                  refine_guidance: float = 1.0) -> SamplerKnobs:
    return SamplerKnobs(jnp.float32(step_size), jnp.float32(noise_scale), jnp.float32(guidance_scale),
                        jnp.float32(refine_guidance))


def guidance_schedule(cfg: SamplerConfig, knobs: SamplerKnobs):
    """``scale(level) -> ()``: alpha on the annealed levels, ``alpha * refine_guidance`` in the
    refine steps (level index ``cfg.num_levels``), for :func:`guided_score`."""
    def scale(level):
        return knobs.guidance_scale * jnp.where(level.index >= cfg.num_levels, knobs.refine_guidance, 1.0)
    return scale


def tangent_grad(loss_fn: Callable[[jax.Array, jax.Array], jax.Array]):
    """Gradient of a per-grasp loss(rot (3,3), trans (3,)) in left tangent coordinates.

    Returns ``g(rot (B,3,3), trans (B,3)) -> (B, 6)`` = d/dxi loss(Exp(xi_rot) R, t + xi_trans) at xi = 0.
    Since d/dxi_k Exp(xi) R = hat(e_k) R at 0, the rotation part is <dL/dR, hat(e_k) R> =
    2 vee(dL/dR R^T)_k: one ``jax.grad`` of the loss in (R, t), no exponential map differentiated.
    """
    grad = jax.grad(loss_fn, argnums=(0, 1))

    def one(rot, trans):
        g_rot, g_trans = grad(rot, trans)  # (3, 3), (3,)
        return jnp.concatenate([g_trans, 2.0 * se3.vee(g_rot @ rot.T)])  # (6,)

    return jax.vmap(one)


def guided_score(score_fn: ScoreFn, loss_fn, guidance_scale) -> ScoreFn:
    """Compose a score with guidance: s(H, t) - alpha * grad L(H).

    ``guidance_scale``: alpha, a scalar or a function of the :class:`NoiseLevel`
    (e.g. :func:`guidance_schedule`)."""
    g = tangent_grad(loss_fn)
    alpha = guidance_scale if callable(guidance_scale) else (lambda level: guidance_scale)

    def score(rot, trans, level):
        return score_fn(rot, trans, level) - alpha(level) * g(rot, trans)

    return score


def zero_score(rot, trans, level):
    """The score of a flat prior: lets guidance act alone (tests, ablations)."""
    return jnp.zeros(trans.shape[:-1] + (6,), trans.dtype)


class LangevinState(NamedTuple):
    rot: jax.Array  # (B, 3, 3)
    trans: jax.Array  # (B, 3) network units
    key: jax.Array


def langevin_move(score_fn: ScoreFn, rot, trans, level: diffusion.NoiseLevel, c, noise, key):
    """One Langevin step on SE(3): ``v = c/2 s(H, level) + noise sqrt(c) z``, z ~ N(0, I_6) drawn
    with ``key``; the rotation moves by Exp(v_rot) from the left, the translation by v_trans
    (network units).  Returns (rot (B, 3, 3), trans (B, 3))."""
    s = score_fn(rot, trans, level)  # (B, 6)
    z = jax.random.normal(key, s.shape, s.dtype)  # (B, 6)
    v = 0.5 * c * s + noise * jnp.sqrt(c) * z  # (B, 6)
    return se3.so3_exp(v[:, 3:]) @ rot, trans + v[:, :3]


def make_langevin_sampler(cfg: SamplerConfig):
    """Factory: returns ``run(score_fn, rot0, trans0, key, knobs) -> (rot, trans)``.

    The factory does no array work (its constants are NumPy / Python floats), so it may be
    called inside a trace and its result cached and reused by later traces."""
    times = level_times(cfg)  # (K + 1,) NumPy
    sig_min = diffusion.sigma_static(cfg.t_min)  # Python float

    def run(score_fn: ScoreFn, rot0, trans0, key, knobs: SamplerKnobs):
        def step(state: LangevinState, level: diffusion.NoiseLevel, noise):
            key, sub = jax.random.split(state.key)
            c = knobs.step_size * jnp.square(diffusion.sigma(level.t) / sig_min)
            return LangevinState(*langevin_move(score_fn, state.rot, state.trans, level, c, noise * knobs.noise_scale,
                                                sub), key)

        def level(state, xs):
            lv = diffusion.NoiseLevel(*xs)
            state = jax.lax.fori_loop(0, cfg.steps_per_level, lambda _, s: step(s, lv, 1.0), state,
                                      unroll=True)
            return state, None

        state = LangevinState(rot0, trans0, key)
        idx = jnp.arange(cfg.num_levels, dtype=jnp.int32)
        state, _ = jax.lax.scan(level, state, (times[:-1], idx), unroll=cfg.unroll)
        if cfg.refine_steps:
            last = diffusion.NoiseLevel(times[-1], jnp.int32(cfg.num_levels))

            def refine(s, _):
                return step(s, last, 0.0), None
            state, _ = jax.lax.scan(refine, state, None, length=cfg.refine_steps, unroll=cfg.unroll)
        return state.rot, state.trans

    return run


def prior_init(key: jax.Array, num: int, trans_std: float = 1.0):
    """Initial grasps from the noise prior: uniform rotations, Gaussian translations
    (std ``trans_std`` network units, i.e. trans_std / 8 m around the cloud mean)."""
    kr, kt = jax.random.split(key)
    return se3.random_rotation(kr, (num,)), trans_std * jax.random.normal(kt, (num, 3))


def initial_grasps(key: jax.Array, num: int, init: str, init_pose: jax.Array, norm, trans_std: float = 1.0):
    """The chains' starting grasps ``(rot (num, 3, 3), trans (num, 3) network units)``: drawn
    from the noise prior (``init="prior"``, see :func:`prior_init`), or else every chain at
    ``init_pose`` ((4, 4), object frame, metres; its translation taken to network units with
    the cloud's ``norm``)."""
    if init == "prior":
        return prior_init(key, num, trans_std)
    rot0 = jnp.broadcast_to(se3.pose_rot(init_pose), (num, 3, 3))
    return rot0, jnp.broadcast_to(diffusion.to_network(se3.pose_trans(init_pose), norm), (num, 3))
