"""Object pose from a partial, noisy cloud: a batched global search, then point-to-plane ICP.

The inference phase of the paper: the object's model (a full cloud with normals, object
frame) and an observed cloud of the object (camera frame, one view, noisy, with outliers)
-> ``camera_from_object`` (4, 4), the pose that maps the model onto the observation.

Method (fixed sizes, one jitted function, vmappable over objects):

1. **Global start.**  ``num_rotations`` rotations spread evenly over SO(3) (a
   super-Fibonacci spiral, a NumPy constant) are tried in one batched pass.  Each starts
   with the translation that puts the centroid of the model points facing the camera under
   that rotation on the observation's centroid, moved along the view until the near sides
   agree (the 5 % quantile of the depths of those model points and of the observed points),
   takes ``shift_steps`` mean-shift steps up the kernel correlation of the observation with
   the camera-facing model points (kernel width from ``shift_sigma_start`` to
   ``shift_sigma_end``), then ``global_steps`` ICP steps
   (below) whose inlier distance shrinks from ``global_gate`` to ``global_trunc``, and is
   scored by a truncated point-to-plane chamfer distance: the mean over observed points of
   ``min(r, trunc)^2``, r the point-to-plane residual to the nearest model point, with the
   full ``trunc^2`` where that point is farther than the gate.  Outliers cost at most
   ``trunc^2``; model parts the camera does not see cost nothing.  This stage uses strided
   subsets of ``global_points`` observed and ``global_model_points`` model points.
2. **Refinement.**  The ``num_candidates`` best starts, picked greedily among the
   ``candidate_pool`` lowest scores so that they are at least ``candidate_separation_deg``
   apart (a cluster of near-equal starts around one wrong pose does not crowd out the
   others), each run ``icp_iterations`` ICP steps on ``icp_points`` observed points; the one
   with the lowest score runs ``final_iterations`` more on all of them.  An ICP step
   (``lax.scan``) matches each observed point to its nearest model point, drops the pairs
   farther apart than the current inlier distance (shrinking geometrically from
   ``icp_dist_start`` to ``icp_dist_end`` over both phases) and solves one damped
   Gauss-Newton step of the point-to-plane error plus a small point-to-point term
   (``point_weight``) on SE(3).
3. The result reports the final score (truncated at ``inlier_dist``), the inlier fraction
   and the inliers' RMS residual, which tell a good fit from a poor one.

Nearest neighbours are brute force (points x model points): the global stage costs
``num_rotations x global_points x global_model_points x (global_steps + 1)`` distance
evaluations, the refinement ``(num_candidates x icp_iterations x icp_points +
final_iterations x N) x M``.

Units: metres; the observed cloud is in the camera frame, the model in the object frame.
Objects with a rotational symmetry have many equally good poses; the estimate is one of
them (:func:`symmetric_error` measures the error that matters then).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3


@dataclasses.dataclass(frozen=True)
class RegistrationConfig:
    """Static sizes of :func:`make_registration` (each distinct value compiles once).

    num_rotations: rotations tried by the global start.
    global_points / global_model_points: observed / model points the global stage uses
      (strided subsets; all of them when there are fewer; give the observed points in a
      random order, as :func:`hgd_jax.perception.depth.resample_points` does).
    global_steps: ICP steps per rotation in the global stage.
    num_candidates: global starts refined by ICP; candidate_pool: the lowest-scoring starts
      they are picked from; candidate_separation_deg: the least angle between two picks.
    icp_points: observed points (strided) the candidates' ICP uses.
    icp_iterations: ICP steps per candidate; final_iterations: ICP steps of the best one on
      all observed points.
    rotation_chunk: rotations per step of the global stage's ``lax.map`` (bounds memory).
    """

    num_rotations: int = 512
    global_points: int = 128
    global_model_points: int = 256
    shift_steps: int = 6
    global_steps: int = 3
    num_candidates: int = 6
    candidate_pool: int = 48
    candidate_separation_deg: float = 30.0
    icp_points: int = 256
    icp_iterations: int = 20
    final_iterations: int = 10
    rotation_chunk: int = 128  # rotations per lax.map step of the global stage (memory)

    def __post_init__(self):
        for name in ("num_rotations", "global_points", "global_model_points", "num_candidates", "icp_points",
                     "icp_iterations", "rotation_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"RegistrationConfig.{name} must be >= 1, got {getattr(self, name)}")
        if min(self.shift_steps, self.global_steps, self.final_iterations) < 0:
            raise ValueError("RegistrationConfig.shift_steps, global_steps and final_iterations must be >= 0")
        if not self.num_candidates <= self.candidate_pool <= self.num_rotations:
            raise ValueError("RegistrationConfig needs num_candidates <= candidate_pool <= num_rotations")
        if not 0 <= self.candidate_separation_deg <= 180:
            raise ValueError("RegistrationConfig.candidate_separation_deg must be in [0, 180]")


def default_config(**overrides) -> RegistrationConfig:
    return RegistrationConfig(**overrides)


class RegistrationKnobs(NamedTuple):
    """Traced tolerances (float32 scalars, metres unless noted; changing them never recompiles).

    shift_sigma_start / shift_sigma_end: kernel width of the global stage's first / last
      mean-shift translation step.
    global_trunc: truncation of the point-to-plane residual in the global score.
    global_gate: an observed point whose nearest model point is farther than this costs the
      full ``global_trunc^2`` in the global score; the translation steps shrink their inlier
      distance from ``global_gate`` to ``global_trunc``.
    icp_dist_start / icp_dist_end: ICP's inlier distance (observed point to nearest model
      point) at the first / last iteration; keep ``icp_dist_end`` above the model's point spacing.
    inlier_dist: point-to-plane residual under which an observed point counts as an inlier
      (the final score's truncation, ``inlier_fraction``, ``rmse``).
    point_weight: weight of the point-to-point term next to the point-to-plane one (unitless).
    damping: Levenberg damping of the 6 x 6 Gauss-Newton system (per inlier, m^2).
    """

    shift_sigma_start: jax.Array
    shift_sigma_end: jax.Array
    global_trunc: jax.Array
    global_gate: jax.Array
    icp_dist_start: jax.Array
    icp_dist_end: jax.Array
    inlier_dist: jax.Array
    point_weight: jax.Array
    damping: jax.Array


def default_knobs(**overrides) -> RegistrationKnobs:
    """Defaults (shift_sigma_start 0.05, shift_sigma_end 0.01, global_trunc 0.01, global_gate 0.03,
    icp_dist_start 0.03, icp_dist_end 0.01, inlier_dist 0.005 m; point_weight 0.05; damping 1e-6);
    override any by name."""
    values = dict(shift_sigma_start=0.05, shift_sigma_end=0.01, global_trunc=0.01, global_gate=0.03, icp_dist_start=0.03, icp_dist_end=0.01, inlier_dist=0.005,
                  point_weight=0.05, damping=1e-6)
    unknown = sorted(set(overrides) - set(values))
    if unknown:
        raise ValueError(f"unknown registration knobs {unknown}; known: {sorted(values)}")
    values.update(overrides)
    for name, v in values.items():
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"registration knob {name} must be finite and >= 0, got {v}")
    return RegistrationKnobs(**{k: jnp.float32(v) for k, v in values.items()})


class Registration(NamedTuple):
    """The estimate (leading batch axes under vmap).

    camera_from_object (4, 4): the object's pose in the camera frame.
    score: truncated chamfer score at ``icp_dist_end`` [m^2] (mean over valid observed points).
    inlier_fraction: valid observed points within ``icp_dist_end`` of the posed model.
    rmse: root mean square distance of those inliers [m].
    global_score: the winning candidate's score before ICP [m^2, at ``global_trunc``].
    """

    camera_from_object: jax.Array
    score: jax.Array
    inlier_fraction: jax.Array
    rmse: jax.Array
    global_score: jax.Array


def rotation_grid(n: int) -> np.ndarray:
    """(n, 3, 3) rotations spread evenly over SO(3): the super-Fibonacci spiral (Alexa, 2022),
    float32 NumPy, deterministic."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, big_r = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], -1)
    w, x, y, z = q.T
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    return rot.astype(np.float32)


def _strided(n_total: int, n: int) -> np.ndarray:
    return np.linspace(0, n_total - 1, min(n, n_total)).round().astype(np.int32)


FACING_COS = 0.3  # a model point can match an observed point when n . (q - camera) < FACING_COS |q - camera|


def _nearest(q: jax.Array, model: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest model point of each query: (index (..., N) int32, squared distance (..., N))."""
    d2 = (jnp.sum(q * q, -1)[..., :, None] - 2.0 * q @ model.T + jnp.sum(model * model, -1))  # (..., N, M)
    j = jnp.argmin(d2, -1)
    diff = q - model[j]
    return j, jnp.sum(diff * diff, -1)


def _residuals(q, camera, model, normals):
    """Matches of observed points q (N, 3) (object frame) seen from ``camera`` (3,) (the
    camera's origin in the object frame): the nearest model point j among those whose normal
    faces the camera along the ray to q (within :data:`FACING_COS`), the squared distance d2
    (+1 m^2 where no model point faces it) and the point-to-plane residual r."""
    d2_all = jnp.sum(q * q, -1)[:, None] - 2.0 * q @ model.T + jnp.sum(model * model, -1)  # (N, M)
    ray = q - camera  # (N, 3)
    facing = ray @ normals.T < FACING_COS * jnp.linalg.norm(ray, axis=-1, keepdims=True)  # (N, M)
    j = jnp.argmin(jnp.where(facing, d2_all, d2_all + 1.0), -1)
    diff = q - model[j]
    ok = jnp.take_along_axis(facing, j[:, None], -1)[:, 0]
    d2 = jnp.sum(diff * diff, -1) + jnp.where(ok, 0.0, 1.0)
    return j, d2, jnp.sum(diff * normals[j], -1)


def _match(camera_from_object, obs, model, normals):
    """:func:`_residuals` of the observed points obs (N, 3) (camera frame) under a pose."""
    inv = se3.invert(camera_from_object)
    return _residuals(se3.transform_points(inv, obs), se3.pose_trans(inv), model, normals)


def _robust_score(d2, r, w, trunc, gate):
    """Mean over weighted points of min(r^2, trunc^2), with trunc^2 for points whose nearest
    model point is farther than gate."""
    cost = jnp.where(d2 < gate * gate, jnp.minimum(r * r, trunc * trunc), trunc * trunc)
    return jnp.sum(w * cost, -1) / jnp.maximum(jnp.sum(w, -1), 1e-9)


def _mean_shift(obs, w, model, normals, rot, t, sigma):
    """One mean-shift step of the translation (camera_from_object's, rotation ``rot`` fixed) up
    the Gaussian kernel correlation of the observed points with the camera-facing model points:
    ``t + sum_ij k_ij (x_i - R m_j - t) / sum_ij k_ij``, ``k_ij = exp(-|x_i - R m_j - t|^2 / 2 sigma^2)``."""
    rm, rn = model @ rot.T, normals @ rot.T  # model in the camera's axes
    x = obs - t
    d2 = jnp.sum(x * x, -1)[:, None] - 2.0 * x @ rm.T + jnp.sum(rm * rm, -1)
    facing = obs @ rn.T < FACING_COS * jnp.linalg.norm(obs, axis=-1, keepdims=True)  # rays from the camera origin
    k = w[:, None] * facing * jnp.exp(-jnp.maximum(d2, 0.0) / (2.0 * sigma * sigma))  # (N, M)
    total = jnp.sum(k)
    step = (jnp.sum(k, 1) @ x - jnp.sum(k, 0) @ rm) / jnp.maximum(total, 1e-12)
    return t + jnp.where(total > 1e-12, step, 0.0)


FRONT_QUANTILE = 0.05  # the near side of a cloud along the view: this quantile of its depths


def _low_quantile(x, mask, q: float):
    """The ``q`` quantile of the entries of x (N,) where mask (N,) is set (x's minimum when none is)."""
    n = jnp.sum(mask)
    srt = jnp.sort(jnp.where(mask, x, jnp.inf))
    k = jnp.clip(jnp.floor(q * n).astype(jnp.int32), 0, x.shape[0] - 1)
    return jnp.where(n > 0, srt[k], jnp.min(x))


def _global_candidates(obs, w, model, normals, rots, shift_steps, icp_steps, knobs):
    """Global starts from the rotations rots (R, 3, 3): scores (R,) and poses (R, 4, 4)
    (camera_from_object) after ``shift_steps`` mean-shift translation steps and ``icp_steps``
    ICP steps each."""
    wsum = jnp.maximum(jnp.sum(w), 1e-9)
    centroid = jnp.sum(w[:, None] * obs, 0) / wsum  # (3,)
    view = centroid / jnp.maximum(jnp.linalg.norm(centroid), 1e-9)  # camera -> object direction
    sigmas = knobs.shift_sigma_start * (knobs.shift_sigma_end / knobs.shift_sigma_start) ** (
        np.arange(shift_steps, dtype=np.float32) / max(shift_steps - 1, 1))
    gates = knobs.global_gate * (knobs.global_trunc / knobs.global_gate) ** (
        np.arange(icp_steps, dtype=np.float32) / max(icp_steps - 1, 1))  # coarse to fine
    obs_front = _low_quantile(obs @ view, w > 0, FRONT_QUANTILE)  # depth of the observation's near side

    def one(rot):
        facing = (jnp.einsum("ij,mj->mi", rot, normals) @ view) < 0.0  # (M,) model normals toward the camera
        fw = facing.astype(obs.dtype)
        c_vis = jnp.where(jnp.sum(fw) > 0, jnp.sum(fw[:, None] * model, 0) / jnp.maximum(jnp.sum(fw), 1.0),
                          jnp.mean(model, 0))
        t = centroid - rot @ c_vis
        # along the view: the model's near side (its facing points) onto the observation's near side
        t = t + (obs_front - _low_quantile((model @ rot.T + t) @ view, facing, FRONT_QUANTILE)) * view
        t, _ = jax.lax.scan(lambda t, sig: (_mean_shift(obs, w, model, normals, rot, t, sig), None), t, sigmas)
        pose = _icp(obs, w, model, normals, se3.make_pose(rot, t), knobs, gates)
        _, d2, r = _match(pose, obs, model, normals)
        return _robust_score(d2, r, w, knobs.global_trunc, knobs.global_gate), pose

    return jax.vmap(one)(rots)


def _diverse_best(scores, rots, k: int, pool: int, cos_half_sep: float) -> jax.Array:
    """Indices (k,) of low-score rotations, greedily: the best of the ``pool`` lowest, then
    repeatedly the best of those farther than the separation angle from every pick (the
    lowest remaining ones when no such rotation is left)."""
    pool = min(pool, scores.shape[0])
    _, idx = jax.lax.top_k(-scores, pool)  # ascending score
    q = se3.matrix_to_quat(rots[idx])  # (P, 4)
    near = jnp.abs(q @ q.T) > cos_half_sep  # (P, P): rotation angle below the separation

    def pick(carry, _):
        taken, blocked = carry
        free = ~blocked & ~taken
        i = jnp.where(jnp.any(free), jnp.argmax(free), jnp.argmax(~taken))  # first (= best) free one
        return (taken.at[i].set(True), blocked | near[i]), i

    init = (jnp.zeros(pool, bool), jnp.zeros(pool, bool))
    _, picks = jax.lax.scan(pick, init, None, length=k)
    return idx[picks]


def _icp(obs, w, model, normals, pose0, knobs: RegistrationKnobs, taus):
    """Point-to-plane ICP from camera_from_object ``pose0``, one iteration per inlier
    distance in ``taus``: the refined pose (4, 4)."""

    def step(s, tau):
        q = se3.transform_points(s, obs)  # (N, 3) object frame
        j, d2, r_pl = _residuals(q, se3.pose_trans(s), model, normals)
        m, n = model[j], normals[j]
        wi = w * (d2 < tau * tau)
        j_pl = jnp.concatenate([n, jnp.cross(q, n)], -1)  # (N, 6): d r / d (v, omega), update s <- Exp(xi) s
        a = jnp.einsum("n,ni,nj->ij", wi, j_pl, j_pl)
        b = jnp.einsum("n,ni,n->i", wi, j_pl, r_pl)
        # point-to-point: r = q - m, d r / d (v, omega) = [I, -hat(q)]
        j_pt = jnp.concatenate([jnp.broadcast_to(jnp.eye(3, dtype=obs.dtype), (len(q), 3, 3)), -se3.hat(q)], -1)
        a = a + knobs.point_weight * jnp.einsum("n,nki,nkj->ij", wi, j_pt, j_pt)
        b = b + knobs.point_weight * jnp.einsum("n,nki,nk->i", wi, j_pt, q - m)
        count = jnp.sum(wi)
        a = a + knobs.damping * jnp.maximum(count, 1.0) * jnp.eye(6, dtype=obs.dtype)
        xi = -jnp.linalg.solve(a, b)
        xi = jnp.where(count >= 6, xi, 0.0)  # too few inliers: stay
        return se3.compose(se3.se3_exp(xi), s), None

    s, _ = jax.lax.scan(step, se3.invert(pose0), taus)  # s = object_from_camera
    return se3.invert(s)


def make_registration(config: RegistrationConfig | None = None):
    """Pure ``register(model_points (M, 3), model_normals (M, 3), observed (N, 3), weights (N,),
    knobs) -> Registration`` (jit / vmap it; :func:`register` is the jitted, checked call).

    model_*: object frame, metres, unit outward normals; observed: camera frame, metres;
    weights: 1 for a valid observed point, 0 for padding (or soft weights in [0, 1]).
    """
    cfg = default_config() if config is None else config
    rots_np = rotation_grid(cfg.num_rotations)
    n_chunks = -(-cfg.num_rotations // cfg.rotation_chunk)
    rots_padded = np.concatenate([rots_np, np.broadcast_to(np.eye(3, dtype=np.float32),
                                                           (n_chunks * cfg.rotation_chunk - cfg.num_rotations, 3, 3))])
    n_iter = cfg.icp_iterations + cfg.final_iterations
    frac = np.arange(n_iter, dtype=np.float32) / max(n_iter - 1, 1)  # tau schedule over both ICP phases

    def register_fn(model, normals, obs, weights, knobs: RegistrationKnobs) -> Registration:
        model = jnp.asarray(model, jnp.float32)
        normals = jnp.asarray(normals, jnp.float32)
        obs = jnp.asarray(obs, jnp.float32)
        w = jnp.asarray(weights, jnp.float32)
        gi = _strided(obs.shape[0], cfg.global_points)
        gm = _strided(model.shape[0], cfg.global_model_points)
        ci = _strided(obs.shape[0], cfg.icp_points)
        scores, poses = jax.lax.map(
            lambda r: _global_candidates(obs[gi], w[gi], model[gm], normals[gm], r, cfg.shift_steps,
                                         cfg.global_steps, knobs),
            jnp.asarray(rots_padded).reshape(n_chunks, cfg.rotation_chunk, 3, 3))
        scores = scores.reshape(-1)[:cfg.num_rotations]
        poses = poses.reshape(-1, 4, 4)[:cfg.num_rotations]
        best = _diverse_best(scores, se3.pose_rot(poses), cfg.num_candidates, cfg.candidate_pool,
                             np.cos(np.radians(cfg.candidate_separation_deg) / 2))
        starts = poses[best]  # (K, 4, 4)
        taus = knobs.icp_dist_start * (knobs.icp_dist_end / knobs.icp_dist_start) ** jnp.asarray(frac)
        refined = jax.vmap(lambda p: _icp(obs[ci], w[ci], model, normals, p, knobs,
                                          taus[:cfg.icp_iterations]))(starts)
        _, d2, r = jax.vmap(lambda p: _match(p, obs[ci], model, normals))(refined)  # (K, n)
        cand = _robust_score(d2, r, w[ci][None], knobs.inlier_dist, knobs.icp_dist_end)  # (K,)
        k = jnp.argmin(cand)
        pose = _icp(obs, w, model, normals, refined[k], knobs, taus[cfg.icp_iterations:])
        _, d2, r = _match(pose, obs, model, normals)
        score = _robust_score(d2, r, w, knobs.inlier_dist, knobs.icp_dist_end)
        inl = w * (d2 < knobs.icp_dist_end ** 2) * (jnp.abs(r) < knobs.inlier_dist)
        n_inl = jnp.sum(inl)
        rmse = jnp.sqrt(jnp.sum(inl * r * r) / jnp.maximum(n_inl, 1.0))
        return Registration(pose, score, n_inl / jnp.maximum(jnp.sum(w), 1e-9), rmse, scores[best[k]])

    return register_fn


@functools.lru_cache(maxsize=16)
def _jitted(config: RegistrationConfig):
    return jax.jit(make_registration(config))


def _check_points(x, name: str) -> None:
    s = tuple(np.shape(x))
    if len(s) != 2 or s[1] != 3 or s[0] < 6:
        raise ValueError(f"{name} must have shape (N >= 6, 3), got {s}")
    if not isinstance(x, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} contains NaN or inf")


def register(model_points, model_normals, observed, weights=None, *, config: RegistrationConfig | None = None,
             knobs: RegistrationKnobs | None = None) -> Registration:
    """Estimate ``camera_from_object`` of one object (jitted, cached by ``config``).

    model_points, model_normals: (M, 3) object frame [m], unit outward normals (e.g.
      :func:`hgd_jax.objects.sample_surface` or :func:`hgd_jax.objects.sample_mesh_surface`);
    observed: (N, 3) the object's observed points, camera frame [m] (e.g.
      :func:`hgd_jax.perception.depth.resample_points` of a depth view);
    weights: (N,) 1 valid / 0 padding (default all valid).
    For a batch of objects, ``jax.vmap`` the pure :func:`make_registration` instead.
    """
    _check_points(model_points, "model_points")
    _check_points(observed, "observed")
    if np.shape(model_normals) != np.shape(model_points):
        raise ValueError(f"model_normals shape {np.shape(model_normals)} differs from model_points "
                         f"{np.shape(model_points)}")
    weights = jnp.ones(np.shape(observed)[0], jnp.float32) if weights is None else weights
    if np.shape(weights) != (np.shape(observed)[0],):
        raise ValueError(f"weights must have shape ({np.shape(observed)[0]},), got {np.shape(weights)}")
    cfg = default_config() if config is None else config
    if not isinstance(cfg, RegistrationConfig):
        raise ValueError(f"config must be a RegistrationConfig, got {type(cfg).__name__}")
    knobs = default_knobs() if knobs is None else RegistrationKnobs(*(jnp.asarray(v, jnp.float32) for v in knobs))
    return _jitted(cfg)(model_points, model_normals, observed, weights, knobs)


def symmetric_error(model_points, estimate, truth) -> jax.Array:
    """ADD-S [m]: mean distance from each model point under ``estimate`` to the nearest model
    point under ``truth`` (both camera_from_object (4, 4)); 0 for any pose that maps the model
    onto itself, so symmetric objects are not penalised for an equivalent pose."""
    a = se3.transform_points(jnp.asarray(estimate), jnp.asarray(model_points))
    b = se3.transform_points(jnp.asarray(truth), jnp.asarray(model_points))
    _, d2 = _nearest(a, b)
    return jnp.mean(jnp.sqrt(d2))
