"""A few-step probability-flow sampler on SE(3): Heun or Euler steps over a Karras noise schedule.

The noise of :mod:`hgd_jax.diffusion.score_matching` is variance exploding in the Lie
algebra (``R~ = Exp(sigma eps_rot) R``, ``t~' = t' + sigma eps_trans``), so the
probability-flow ODE of the noisy family, written in the noise level sigma, is

    dH/dsigma = -sigma * s(H, sigma)        (6-vectors, world-frame left tangent coordinates)

with ``s`` the score (network output / sigma: the drift is minus the network's output).
A step from sigma_i to sigma_{i+1} moves the pose in the tangent space at the current pose
and maps back with the exponential (``t' <- t' + h d_trans``, ``R <- Exp(h d_rot) R``,
h = sigma_{i+1} - sigma_i < 0).  Heun's (2nd-order) step: an Euler proposal, the drift
again at the proposal, the average of both drifts applied at the start pose; both drifts
are in the same world-frame coordinates, so averaging them is exact for translations and
second-order accurate for rotations.  The last step goes to sigma = 0 with one Euler step
when ``denoise`` (the Tweedie denoiser, H + sigma^2 s, a single network call).

Noise levels (Karras et al. 2022): ``sigma_i = (smax^(1/rho) + i/(n-1) (smin^(1/rho) -
smax^(1/rho)))^rho``, i = 0..n-1, then 0 when ``denoise``.  The network is conditioned on
the diffusion time of each level, ``t(sigma) = ln(1 + 2 ln(0.5) sigma^2) / (2 ln 0.5)``,
the inverse of :func:`hgd_jax.diffusion.score_matching.sigma`.

Churn (EDM's stochastic step, optional): before the step from sigma_i, noise of std
``churn_noise * noise_scale * sqrt(sigma_hat^2 - sigma_i^2)`` (Lie algebra, as in
training) raises the level to ``sigma_hat = sigma_i (1 + churn)`` (at most sigma(t = 1));
the step then starts there.  A factor ``churn_noise * noise_scale`` = 1 is EDM's exact
raise; below 1 the step denoises more than the noise added: colder samples, as the
paper's Langevin noise at ``noise_scale`` = 0.5.

Guidance keeps the paper's meaning: the drift uses the guided score of
:func:`hgd_jax.diffusion.langevin.guided_score`, ``s - alpha grad L`` with
L = beta L_region + L_direct from ``jax.grad`` at every network call, i.e. it adds
``sigma * alpha * grad L`` to dH/dsigma.  A step of size |h| therefore moves a grasp
``alpha * guidance_gain * sigma |h| * grad L`` (about ``alpha d(sigma^2)/2``): the guidance
shrinks with the noise level exactly like the score term.  ``guidance_gain`` (static)
multiplies alpha in the flow steps: the paper's 70 x 2 Langevin steps of size
``c_k = sigma_k^2`` each add ``alpha c_k / 2 grad L``, about 85x the push of one ODE
pass at equal alpha.

Guidance sub-steps (``guidance_substeps`` = M > 0): the guidance leaves the drift of the
flow steps and acts as the paper's Langevin guidance does, in the paper's step sizes.  Each
paper annealed step k (2 per level, 70 levels, step ``c_k = step_size (sigma_k /
sigma_min)^2``) moves a grasp ``alpha c_k / 2 grad L``; the paper's steps whose level falls
in flow step i's band (sigma_{i+1}, sigma_i] are split into M consecutive groups, and before
flow step i's network move (after its churn) M gradient steps on L are taken, group j's moving
``alpha * guidance_gain * step_size * P[i, j] * grad L`` with ``P[i, j]`` = the sum of
``(sigma_k / sigma_min)^2 / 2`` over group j (:func:`guidance_pushes`).  grad L is evaluated
afresh at every sub-step (``jax.grad`` of the pose-only loss, no network call), so the
guidance's total push and its annealing over noise levels are the paper's, with M
sub-steps per flow step instead of up to ~40 (M at least the largest band's step count
reproduces the paper's guidance steps exactly).  Operator splitting: the guidance pushes by
its band's share, then the score moves the band's length of noise level, so the network has
the last word in every step (also in each refine step, whose guidance comes first).  The paper's 50 noise-free
refine steps (each ``alpha refine_guidance step_size / 2 grad L``) are shared out likewise
over the flow's refine steps (rows ``num_steps ..`` of the table, scaled by
``refine_guidance`` instead of ``guidance_gain``; with no refine steps they join the last
flow step).  In this mode the refine steps' score carries no guidance of its own.

Solver: ``solver="heun"`` (above; 2 network calls per step), ``"euler"`` (the Euler
proposal alone, 1 call per step: twice the levels for the same calls) or ``"multistep"``
(DPM-Solver++(2M), Lu et al. 2022, on the group; 1 call per step, second order).  Written
with the denoised estimate ``D_i = Exp(sigma_i^2 s_i) H_i`` (the Tweedie pose, a tangent
vector ``delta_i = sigma_i^2 s_i`` from H_i), an Euler step moves the share ``1 -
sigma_{i+1} / sigma_i`` of the way to ``D_i``; the multistep step moves the same share of
the way to the extrapolation ``(1 + c_i) delta_i - c_i Log_{H_i}(D_{i-1})``, with ``c_i =
h_i / (2 h_{i-1})``, ``h_i = ln(sigma_i / sigma_{i+1})`` and ``Log_{H_i}(D_{i-1})`` the exact
tangent vector from the current pose to the previous step's estimate (``[t_D' - t',
Log(R_D R^T)]``, so churn noise and guidance sub-steps in between are accounted for).  Its
first step and the final denoising step are Euler's; ``drift_gain`` scales the move.

Drift gain (``drift_gain`` = lambda, static): the flow and denoising steps move by lambda
times the probability-flow drift, ``dH/dsigma = -lambda sigma s``: for a Gaussian mode of
width w the spread left at sigma = 0 is ``w (w^2 / (w^2 + sigma_max^2))^((lambda - 1) / 2)``,
so lambda > 1 samples colder (narrow modes shrink most), as the paper's Langevin noise at
``noise_scale`` = 0.5 does; 1: the probability flow.

Langevin correctors (optional, the paper's step): before flow step i (before its churn),
for ``corrector_from`` <= i < ``corrector_to``, ``corrector_steps`` Langevin steps at the level sigma_i,
``v = c_i/2 s(H, sigma_i) + noise_scale sqrt(c_i) z`` with ``c_i = corrector_gain *
step_size * (sigma_i / sigma_paper_min)^2`` (sigma_paper_min = sigma(t_min) of the paper's
schedule, 0.0316): at gain 1 exactly the paper's annealed step at that level (it moves a
grasp half way to the denoiser's estimate and adds noise of std ``noise_scale`` sigma_i),
one network call each.  With guidance sub-steps their score carries no guidance (the
sub-steps already push by the paper's whole guidance); in the drift mode it carries
``alpha guidance_gain``.

Refinement (optional, the paper's last phase): ``refine_steps`` noise-free guided steps at
sigma_min, ``v = c/2 (s - alpha * refine_guidance * grad L)`` with c = ``step_size`` x
``refine_step_gain`` (1: exactly :mod:`hgd_jax.diffusion.langevin`'s refine step; with
guidance sub-steps the guidance part is taken by those).  They sharpen samples towards a
mode of the sigma_min density.

Network calls per grasp: ``num_calls`` = 2 per Heun step (1 per Euler step), 1 for the
final denoising step, 1 per corrector and per refine step.  Static sizes and levels live in :class:`FlowConfig`; the knobs are
:class:`hgd_jax.diffusion.langevin.SamplerKnobs` (traced: changing them never
recompiles): ``guidance_scale`` (alpha), ``noise_scale`` (churn noise), ``refine_guidance``
and ``step_size`` (refine steps).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.diffusion.langevin import SamplerKnobs, ScoreFn, langevin_move

SIGMA_T_MAX = diffusion.sigma_static(1.0)  # 0.736: the largest trained noise level (t = 1)
SIGMA_T_MIN = diffusion.sigma_static(diffusion.T_MIN_TRAIN)  # 0.00316: the smallest trained level
SIGMA_PAPER_MIN = diffusion.sigma_static(diffusion.T_MIN_SAMPLE)  # 0.0316: the paper schedule's last level
SOLVERS = ("heun", "euler", "multistep")


def time_of_sigma(sig) -> np.ndarray:
    """Diffusion time t of noise level(s) ``sig`` in (0, SIGMA_T_MAX] (float64 NumPy):
    the inverse of :func:`hgd_jax.diffusion.score_matching.sigma`."""
    sig = np.asarray(sig, np.float64)
    ln = math.log(0.5)
    return np.log1p(2.0 * ln * np.square(sig)) / (2.0 * ln)


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Static settings of the probability-flow sampler (hashable; each value compiles once).

    num_steps: noise-level intervals (solver steps; the last is an Euler step when ``denoise``).
    sigma_max / sigma_min: first / last positive noise level (dimensionless: rad and network
      units), within the trained range [SIGMA_T_MIN, SIGMA_T_MAX].
    rho: Karras exponent (1: levels evenly spaced in sigma; larger: denser at low noise).
    denoise: end with one Euler step from sigma_min to 0 (the Tweedie denoiser).
    churn: EDM's gamma, noise raising each level by the factor (1 + churn) before its step; 0: deterministic.
    churn_noise: multiplies the traced knob ``noise_scale`` in the churn noise's std.
    guidance_gain: multiplies the guidance scale alpha in the flow steps (not in refine steps).
    guidance_substeps: 0: guidance in the drift of the flow steps; M > 0: M guidance-only
      gradient steps before each flow and refine step's network move, pushing as the paper's Langevin steps of that
      band (:func:`guidance_pushes`; no extra network calls).
    solver: "heun" (2 network calls per step), "euler" or "multistep" (1 call per step;
      multistep: DPM-Solver++(2M), second order from the last step's denoised estimate).
    drift_gain: multiplies the drift of the flow and denoising steps (1: the probability flow; > 1: colder).
    corrector_steps: Langevin steps (the paper's noisy step, 1 network call each) at the level
      sigma_i before each flow step i in [corrector_from, corrector_to).
    corrector_from / corrector_to: the flow steps (0 = the step from sigma_max) preceded by
      corrector steps; corrector_to None: through the last step.
    corrector_gain: multiplies the corrector step ``c_i = step_size (sigma_i / 0.0316)^2`` (1: the paper's step).
    refine_steps: noise-free guided Langevin steps at sigma_min after the flow (the paper's last phase).
    refine_step_gain: multiplies the knob ``step_size`` in the refine steps' score move (a few
      refine steps stand for the paper's 50; the guidance sub-steps keep the paper's push).
    unroll: lax.scan unroll of the step loop.
    substep_unroll: lax.scan unroll of the guidance sub-step loop (the same arithmetic; on a GPU
      an unrolled loop runs without a loop iteration's launch and predicate round trip).
    """

    num_steps: int = 8
    sigma_max: float = SIGMA_T_MAX
    sigma_min: float = diffusion.sigma_static(diffusion.T_MIN_SAMPLE)
    rho: float = 7.0
    denoise: bool = True
    churn: float = 0.0
    churn_noise: float = 1.0
    guidance_gain: float = 1.0
    guidance_substeps: int = 0
    refine_steps: int = 0
    refine_step_gain: float = 1.0
    solver: str = "heun"
    drift_gain: float = 1.0
    corrector_steps: int = 0
    corrector_from: int = 0
    corrector_to: int | None = None
    corrector_gain: float = 1.0
    unroll: int = 1
    substep_unroll: int = 1

    def __post_init__(self):
        if (self.num_steps < 1 or self.refine_steps < 0 or self.unroll < 1 or self.substep_unroll < 1
                or self.guidance_substeps < 0
                or self.corrector_steps < 0 or not 0 <= self.corrector_from < self.corrector_end <= self.num_steps):
            raise ValueError(f"bad flow sampler sizes (need 0 <= corrector_from < corrector_to <= num_steps): {self}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if not self.corrector_gain > 0 or not self.drift_gain > 0:
            raise ValueError(f"need corrector_gain > 0 and drift_gain > 0, got {self.corrector_gain}, {self.drift_gain}")
        if not SIGMA_T_MIN * (1 - 1e-6) <= self.sigma_min < self.sigma_max <= SIGMA_T_MAX * (1 + 1e-6):
            raise ValueError(f"need {SIGMA_T_MIN:.5f} <= sigma_min < sigma_max <= {SIGMA_T_MAX:.5f} "
                             f"(the trained noise levels), got {self.sigma_min}, {self.sigma_max}")
        if not self.refine_step_gain > 0:
            raise ValueError(f"need refine_step_gain > 0, got {self.refine_step_gain}")
        if not self.rho > 0 or not self.churn >= 0 or not self.churn_noise >= 0 or not self.guidance_gain >= 0:
            raise ValueError(f"need rho > 0 and churn, churn_noise, guidance_gain >= 0; got {self.rho}, {self.churn}, "
                             f"{self.churn_noise}, {self.guidance_gain}")
        if self.num_steps == 1 and not self.denoise:
            raise ValueError("one step without denoise has no second noise level; use num_steps >= 2")

    @property
    def corrector_end(self) -> int:
        """One past the last flow step preceded by corrector steps."""
        return self.num_steps if self.corrector_to is None else self.corrector_to

    @property
    def num_calls(self) -> int:
        """Score-network calls per grasp."""
        solver_steps = self.num_steps - 1 if self.denoise else self.num_steps
        per_step = 2 if self.solver == "heun" else 1
        correctors = self.corrector_steps * (self.corrector_end - self.corrector_from)
        return per_step * solver_steps + int(self.denoise) + correctors + self.refine_steps


def default_config() -> FlowConfig:
    """The tuned few-step schedule: 15 levels (14 Euler steps + the denoising step), drift
    gain 1.5, churn 1 with churn noise 0.2 x noise_scale (0.1 at the default knobs), no
    refine steps: 15 network calls; the guidance as 8 sub-steps per step, pushing as the
    paper's Langevin steps do.  Tuned on the validation split, reported on the test split
    (docs/results.md, ``experiments/eval_fewstep.py``): within 2 points of the paper's
    190-call sampler in unguided and in task-oriented success."""
    return FlowConfig(num_steps=15, churn=1.0, churn_noise=0.2, refine_steps=0, guidance_substeps=8,
                      solver="euler", drift_gain=1.5)


def noise_levels(cfg: FlowConfig) -> np.ndarray:
    """sigma_0 = sigma_max > ... > sigma_min (> 0 when ``denoise``): (num_steps + 1,) float64 NumPy."""
    n = cfg.num_steps if cfg.denoise else cfg.num_steps + 1
    if n == 1:
        sig = np.array([cfg.sigma_max])
    else:
        a, b = cfg.sigma_max ** (1.0 / cfg.rho), cfg.sigma_min ** (1.0 / cfg.rho)
        sig = (a + np.arange(n) / (n - 1) * (b - a)) ** cfg.rho
        sig[-1] = cfg.sigma_min  # exact end point
    return np.concatenate([sig, [0.0]]) if cfg.denoise else sig


def raised_levels(cfg: FlowConfig) -> np.ndarray:
    """The level each step starts from after churn, sigma_i (1 + churn) capped at SIGMA_T_MAX: (num_steps,)."""
    sig = noise_levels(cfg)[:-1]
    return np.minimum(sig * (1.0 + cfg.churn), max(SIGMA_T_MAX, sig[0]))  # sig[0] <= SIGMA_T_MAX (+ rounding)


def level_times(cfg: FlowConfig) -> np.ndarray:
    """Diffusion times of every network call's level, as a table for
    :func:`hgd_jax.diffusion.score_matching.make_score_fn`: (2 num_steps + 1,) float32.

    Row 2i: step i's start (after churn); row 2i + 1: its end (the Heun correction; t_min
    for a step to 0, or an Euler step: never evaluated); row 2 num_steps: sigma_min (refine
    steps); with ``corrector_steps``, rows 2 num_steps + 1 + i: sigma_i (step i's correctors),
    (3 num_steps + 1,) then.  NumPy, a function of the static config only."""
    sig = noise_levels(cfg)
    start, end = raised_levels(cfg), np.maximum(sig[1:], cfg.sigma_min)
    rows = np.stack([start, end], -1).reshape(-1)
    corrector = sig[:cfg.num_steps] if cfg.corrector_steps else np.zeros((0,))
    return time_of_sigma(np.concatenate([rows, [cfg.sigma_min], corrector])).astype(np.float32)


def guidance_schedule(cfg: FlowConfig, knobs: SamplerKnobs):
    """``scale(level) -> ()`` for :func:`hgd_jax.diffusion.langevin.guided_score`:
    ``alpha * guidance_gain`` at the flow's levels (0 with ``guidance_substeps``: the
    guidance then acts in the sub-steps), ``alpha * refine_guidance`` in the refine steps
    (row ``2 num_steps`` of :func:`level_times`; the corrector rows after it take the flow's)."""
    refine_row = 2 * cfg.num_steps

    def scale(level):
        if cfg.guidance_substeps:
            return jnp.zeros((), jnp.float32)
        return knobs.guidance_scale * jnp.where(level.index == refine_row, knobs.refine_guidance,
                                                cfg.guidance_gain)
    return scale


def guidance_pushes(cfg: FlowConfig, paper=None) -> np.ndarray:
    """``P`` (num_steps + refine_steps, guidance_substeps) float64 NumPy: the paper's Langevin
    guidance push per unit ``alpha * step_size`` in flow step i's band of noise levels, split
    into ``guidance_substeps`` consecutive groups (module docstring), then one row per refine
    step holding an equal share of the paper's refine push.  ``paper``: the Langevin
    :class:`hgd_jax.diffusion.langevin.SamplerConfig` whose steps are matched (default: the
    paper's 70 x 2 + 50).  Bands: (sigma_{i+1}, sigma_i] of :func:`noise_levels`, the first
    also taking levels above sigma_max, the last down to 0."""
    from hgd_jax.diffusion import langevin
    paper = langevin.SamplerConfig() if paper is None else paper
    m = cfg.guidance_substeps
    if m < 1:
        raise ValueError(f"guidance_pushes needs guidance_substeps >= 1, got {m}")
    sig_k = np.array([diffusion.sigma_static(float(t)) for t in langevin.level_times(paper)[:-1]])
    per_step = 0.5 * np.square(sig_k / diffusion.sigma_static(paper.t_min))  # (K,) per unit step_size
    per_step = np.repeat(per_step, paper.steps_per_level)  # each level's steps, decreasing sigma
    sig_k = np.repeat(sig_k, paper.steps_per_level)
    edges = noise_levels(cfg)  # (n + 1,) decreasing (last 0 with denoise)
    n = cfg.num_steps
    out = np.zeros((n, m))
    for i in range(n):
        hi = np.inf if i == 0 else edges[i]
        lo = edges[i + 1] if i + 1 < len(edges) else 0.0
        if i == n - 1:
            lo = -np.inf
        band = per_step[(sig_k <= hi) & (sig_k > lo)]
        for j, group in enumerate(np.array_split(band, m)):
            out[i, j] = group.sum()
    refine = 0.5 * paper.refine_steps  # the paper's refine steps: c = step_size, alpha refine_guidance
    if cfg.refine_steps == 0:
        out[-1] += refine / m
        return out
    return np.concatenate([out, np.full((cfg.refine_steps, m), refine / (cfg.refine_steps * m))])


class FlowState(NamedTuple):
    rot: jax.Array  # (B, 3, 3)
    trans: jax.Array  # (B, 3) network units
    key: jax.Array


def multistep_coefficients(cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """DPM-Solver++(2M)'s per-step numbers for the solver steps (the denoising step excluded):
    ``frac_i = 1 - sigma_{i+1} / sigma_hat_i`` (the share of the way to the denoised estimate
    a step goes) and ``c_i = 1 / (2 r_i)``, ``r_i = h_{i-1} / h_i`` with ``h_i = ln(sigma_hat_i
    / sigma_{i+1})`` (0 at the first step, which is Euler's).  Two (num_steps,) float32 arrays."""
    start, nxt = raised_levels(cfg), noise_levels(cfg)[1:]
    frac = 1.0 - nxt / start
    h = np.log(start / np.maximum(nxt, 1e-30))
    coef = np.zeros_like(frac)
    coef[1:] = 0.5 * h[1:] / h[:-1]
    return frac.astype(np.float32), coef.astype(np.float32)


def _tangent_to(rot, trans, rot_b, trans_b):
    """The tangent 6-vectors v (B, 6) with ``_move(rot, trans, v) == (rot_b, trans_b)``:
    [t_b' - t', Log(R_b R^T)]."""
    return jnp.concatenate([trans_b - trans, se3.so3_log(rot_b @ jnp.swapaxes(rot, -1, -2))], -1)


def _move(rot, trans, v):
    """(R, t') moved by the tangent 6-vectors v (B, 6): t' + v_trans, Exp(v_rot) R."""
    return se3.so3_exp(v[:, 3:]) @ rot, trans + v[:, :3]


def make_flow_sampler(cfg: FlowConfig):
    """Factory: returns ``run(score_fn, rot0, trans0, key, knobs, guide=None) -> (rot, trans)``.

    ``score_fn(rot (B,3,3), trans (B,3), level: NoiseLevel) -> (B, 6)`` with levels from
    :func:`level_times` (guidance already composed in, e.g. with :func:`guidance_schedule`);
    knobs: :class:`SamplerKnobs` (``noise_scale``: churn; ``step_size``: refine steps and
    guidance sub-steps).  ``guide(rot, trans) -> (B, 6)``: the tangent gradient of the
    guidance loss (:func:`hgd_jax.diffusion.langevin.tangent_grad`), used by the guidance
    sub-steps when ``cfg.guidance_substeps > 0`` (None: no sub-steps).
    The factory does no array work, so it may be called inside a trace and reused."""
    sig = noise_levels(cfg)
    pushes = guidance_pushes(cfg).astype(np.float32) if cfg.guidance_substeps else None  # (n, M)
    start = raised_levels(cfg).astype(np.float32)  # (n,)
    nxt = sig[1:].astype(np.float32)  # (n,)
    extra = np.sqrt(np.maximum(np.square(raised_levels(cfg)) - np.square(sig[:-1]), 0.0)).astype(np.float32)
    corrector_c = (cfg.corrector_gain * np.square(sig[:cfg.num_steps] / SIGMA_PAPER_MIN)).astype(np.float32)  # (n,)
    times = level_times(cfg)
    n = cfg.num_steps
    solver_steps = n - 1 if cfg.denoise else n
    ms_frac, ms_coef = multistep_coefficients(cfg)

    def run(score_fn: ScoreFn, rot0, trans0, key, knobs: SamplerKnobs, guide=None):
        def guided(state: FlowState, i, gain=cfg.guidance_gain):
            if pushes is None or guide is None:
                return state
            size = knobs.guidance_scale * knobs.step_size * gain

            def sub(s, push):
                return FlowState(*_move(s.rot, s.trans, -size * push * guide(s.rot, s.trans)), s.key), None
            state, _ = jax.lax.scan(sub, state, jnp.asarray(pushes)[i], unroll=cfg.substep_unroll)
            return state

        def drift(state_rot, state_trans, s_level, row):
            level = diffusion.NoiseLevel(jnp.asarray(times)[row], jnp.asarray(row, jnp.int32))
            return -cfg.drift_gain * s_level * score_fn(state_rot, state_trans, level)  # (B, 6) dH/dsigma

        def churned(state: FlowState, i):
            if cfg.churn <= 0:
                return state
            key, sub = jax.random.split(state.key)
            z = jax.random.normal(sub, state.trans.shape[:-1] + (6,), state.trans.dtype)
            rot, trans = _move(state.rot, state.trans, cfg.churn_noise * knobs.noise_scale * jnp.asarray(extra)[i] * z)
            return FlowState(rot, trans, key)

        def corrected(state: FlowState, i):
            """``corrector_steps`` paper Langevin steps at sigma_i (row 2n + 1 + i)."""
            level = diffusion.NoiseLevel(jnp.asarray(times)[2 * n + 1 + i], jnp.asarray(2 * n + 1 + i, jnp.int32))
            c = knobs.step_size * jnp.asarray(corrector_c)[i]

            def langevin(s: FlowState, _):
                key, sub = jax.random.split(s.key)
                return FlowState(*langevin_move(score_fn, s.rot, s.trans, level, c, knobs.noise_scale, sub), key), None
            state, _ = jax.lax.scan(langevin, state, None, length=cfg.corrector_steps)
            return state

        def multistep_move(state: FlowState, prev, i):
            """DPM-Solver++(2M) on the group (module docstring): the move from the pose towards the
            extrapolated denoised estimate, and this step's denoised estimate (rot, trans)."""
            s0 = jnp.asarray(start)[i]
            level = diffusion.NoiseLevel(jnp.asarray(times)[2 * i], jnp.asarray(2 * i, jnp.int32))
            delta = jnp.square(s0) * score_fn(state.rot, state.trans, level)  # (B, 6) to the denoised pose
            est = _move(state.rot, state.trans, delta)
            to_prev = _tangent_to(state.rot, state.trans, *prev)  # (B, 6) to the last step's estimate
            c = jnp.asarray(ms_coef)[i]  # 0 at the first step: Euler
            return cfg.drift_gain * jnp.asarray(ms_frac)[i] * ((1.0 + c) * delta - c * to_prev), est

        def solver_step(with_corrector):
            def step(carry, i):
                state, prev = carry if cfg.solver == "multistep" else (carry, None)
                if with_corrector:
                    state = corrected(state, i)
                state = guided(churned(state, i), i)
                if cfg.solver == "multistep":
                    v, est = multistep_move(state, prev, i)
                    return (FlowState(*_move(state.rot, state.trans, v), state.key), est), None
                s0, s1 = jnp.asarray(start)[i], jnp.asarray(nxt)[i]
                h = s1 - s0
                d0 = drift(state.rot, state.trans, s0, 2 * i)
                if cfg.solver == "euler":
                    return FlowState(*_move(state.rot, state.trans, h * d0), state.key), None
                rot_p, trans_p = _move(state.rot, state.trans, h * d0)
                d1 = drift(rot_p, trans_p, s1, 2 * i + 1)
                rot, trans = _move(state.rot, state.trans, 0.5 * h * (d0 + d1))
                return FlowState(rot, trans, state.key), None
            return step

        state = FlowState(rot0, trans0, key)
        carry = (state, (rot0, trans0)) if cfg.solver == "multistep" else state  # + the last denoised estimate
        lo_c, hi_c = (cfg.corrector_from, cfg.corrector_end) if cfg.corrector_steps else (0, 0)
        for lo, hi, with_corrector in ((0, lo_c, False), (lo_c, hi_c, True), (hi_c, n, False)):
            lo, hi = min(lo, solver_steps), min(hi, solver_steps)  # the denoising step comes after the loop
            if hi > lo:
                carry, _ = jax.lax.scan(solver_step(with_corrector), carry, jnp.arange(lo, hi, dtype=jnp.int32),
                                        unroll=cfg.unroll)
        state = carry[0] if cfg.solver == "multistep" else carry
        if cfg.denoise:  # Euler to sigma = 0: H + sigma^2 s
            i = n - 1
            if cfg.corrector_steps and cfg.corrector_from <= i < cfg.corrector_end:
                state = corrected(state, i)
            state = guided(churned(state, i), i)
            d0 = drift(state.rot, state.trans, float(start[i]), 2 * i)
            rot, trans = _move(state.rot, state.trans, (0.0 - float(start[i])) * d0)
            state = FlowState(rot, trans, state.key)
        if cfg.refine_steps:
            last = diffusion.NoiseLevel(times[-1], jnp.int32(2 * n))

            def refine(s: FlowState, k):
                s = guided(s, n + k, knobs.refine_guidance)
                v = 0.5 * cfg.refine_step_gain * knobs.step_size * score_fn(s.rot, s.trans, last)
                return FlowState(*_move(s.rot, s.trans, v), s.key), None
            state, _ = jax.lax.scan(refine, state, jnp.arange(cfg.refine_steps, dtype=jnp.int32),
                                    unroll=cfg.unroll)
        return state.rot, state.trans

    return run
