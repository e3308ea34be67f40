"""Two-stage baseline with a non-learned, task-agnostic sampler (stands in for RTAGrasp).

Stage 1: antipodal candidates from a cloud with normals, e.g. one camera view or several
merged (:func:`hgd_jax.objects.antipodal.sample_antipodal_cloud`); stage 2 keeps the one
with the lowest constraint loss of :func:`hgd_jax.diffusion.guidance.constraint_loss`
against the demonstration's target (P_region, D_direct), the filter that Ours-TS
(:mod:`hgd_jax.baselines.two_stage`) applies to unguided diffusion samples.  When the
cloud yields no candidate, the hand-derived pose (:func:`hgd_jax.api.hand_pose`) is
returned.  NumPy for stage 1 (data-dependent candidate counts), JAX for the loss.
Poses are (4, 4) gripper -> object frame, metres.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from hgd_jax import api, se3
from hgd_jax.diffusion import guidance
from hgd_jax.objects.antipodal import AntipodalConfig, sample_antipodal_cloud


class AntipodalBaselineResult(NamedTuple):
    """pose (4, 4) float64; loss: its constraint loss (NaN for the hand-pose fallback);
    num_candidates: how many antipodal candidates stage 1 found."""

    pose: np.ndarray
    loss: float
    num_candidates: int


def lowest_loss(poses, target: guidance.GraspTarget, knobs: guidance.GuidanceKnobs) -> tuple[np.ndarray, float]:
    """The pose of lowest constraint loss among candidates (K >= 1, 4, 4), and that loss."""
    p = jnp.asarray(poses, jnp.float32)
    loss = np.asarray(guidance.constraint_loss(se3.pose_rot(p), se3.pose_trans(p), target, knobs))
    i = int(np.argmin(loss))
    return np.asarray(poses[i]), float(loss[i])


def antipodal_two_stage(points, normals, target: guidance.GraspTarget, knobs: guidance.GuidanceKnobs, seed=0,
                        num_candidates: int = 100, config: AntipodalConfig | None = None) -> AntipodalBaselineResult:
    """One grasp for one demonstration: the lowest-loss of up to `num_candidates` antipodal
    candidates from `points` / outward `normals` (N, 3) (object frame, metres); `seed` an int,
    a seed sequence or a numpy Generator; `config` the cloud sampler's settings (default
    :data:`hgd_jax.objects.antipodal.CLOUD_CONFIG`)."""
    cands = sample_antipodal_cloud(points, normals, num_candidates, seed, config).poses
    if len(cands) == 0:
        return AntipodalBaselineResult(np.asarray(api.hand_pose(target), np.float64), float("nan"), 0)
    pose, loss = lowest_loss(cands, target, knobs)
    return AntipodalBaselineResult(pose, loss, int(len(cands)))
