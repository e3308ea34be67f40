"""Input checks for the public entry points (sampling, the hand, the baselines): clear
``ValueError``s instead of NaNs later.

Shape and dtype checks always run (both are static under ``jit`` / ``vmap``); value checks
(NaN / inf, degenerate clouds, units) run only on concrete arrays and are skipped on
tracers, which hold no values.
"""
from __future__ import annotations

import jax
import numpy as np

MIN_CLOUD_POINTS = 16
MAX_CLOUD_EXTENT = 10.0  # m: a cloud larger than this, or farther from its frame's origin, is refused


def concrete(x) -> bool:
    """True when ``x`` holds values (not a tracer under jit / vmap)."""
    return not isinstance(x, jax.core.Tracer)


def shape_of(x) -> tuple:
    """The shape of an array, a tracer or a nested sequence."""
    s = getattr(x, "shape", None)
    return tuple(np.shape(x)) if s is None else tuple(s)


def check_vector(x, length: int, name: str):
    """A (..., length) float array with finite values; returns it unchanged."""
    s = shape_of(x)
    if len(s) < 1 or s[-1] != length:
        raise ValueError(f"{name} must have length {length} in its last axis, got shape {s}")
    if concrete(x) and not np.all(np.isfinite(np.asarray(x, dtype=np.float64))):
        raise ValueError(f"{name} contains NaN or inf")
    return x


def check_cloud(cloud, name: str = "cloud"):
    """An object cloud: (N, 3) float, N >= 16, finite, metres, object frame (within
    :data:`MAX_CLOUD_EXTENT` of the origin); the messages say which of these fails."""
    shape = getattr(cloud, "shape", None)
    if shape is None:
        cloud = np.asarray(cloud)
        shape = cloud.shape
    if len(shape) != 2 or shape[-1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(shape)}")
    if shape[0] == 0:
        raise ValueError(f"{name} is empty (0 points)")
    if shape[0] < MIN_CLOUD_POINTS:
        raise ValueError(f"{name} has only {shape[0]} points; need at least {MIN_CLOUD_POINTS}")
    dtype = np.dtype(getattr(cloud, "dtype", np.float32))
    if not np.issubdtype(dtype, np.floating):
        raise ValueError(f"{name} must be floating point, got {dtype}")
    if concrete(cloud):
        c = np.asarray(cloud)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"{name} contains NaN or inf")
        if np.ptp(c, axis=0).max() <= 1e-6:
            raise ValueError(f"{name} is degenerate: all points coincide")
        extent = float(np.ptp(c, axis=0).max())
        if extent > MAX_CLOUD_EXTENT:
            raise ValueError(f"{name} spans {extent:.3g} m (more than {MAX_CLOUD_EXTENT:g} m); clouds must be in metres")
        if np.abs(c).max() > MAX_CLOUD_EXTENT:
            centre = (c.min(0) + c.max(0)) / 2
            raise ValueError(f"{name} lies {float(np.linalg.norm(centre)):.3g} m from the origin of its frame (its "
                             f"centre is [{', '.join(f'{x:.3g}' for x in centre)}] m, its extent {extent:.3g} m): "
                             f"give it in the object frame (origin at the object), in metres, with the hand in "
                             f"that frame too")
    return cloud


def check_poses(poses, name: str = "poses", atol: float = 1e-3):
    """Rigid transforms (..., 4, 4): finite, orthonormal rotation, last row 0 0 0 1."""
    shape = getattr(poses, "shape", np.shape(poses))
    if len(shape) < 2 or tuple(shape[-2:]) != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(shape)}")
    if concrete(poses):
        p = np.asarray(poses, np.float64)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"{name} contains NaN or inf")
        r = p[..., :3, :3]
        err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(initial=0.0)
        det = np.linalg.det(r) if r.size else np.ones(0)
        row = np.abs(p[..., 3, :] - np.array([0, 0, 0, 1.0])).max(initial=0.0)
        if err > atol or row > atol or np.any(det < 0):
            raise ValueError(f"{name} are not rigid transforms (orthonormality error {err:.2e}, "
                             f"last-row error {row:.2e}, min det {det.min() if det.size else 1:.3f})")
    return poses


def check_finite_array(x, shape: tuple, name: str):
    """Exact shape (use -1 for any size) and finite values."""
    s = tuple(getattr(x, "shape", np.shape(x)))
    if len(s) != len(shape) or any(a != b and b != -1 for a, b in zip(s, shape)):
        raise ValueError(f"{name} must have shape {shape}, got {s}")
    if concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} contains NaN or inf")
    return x
