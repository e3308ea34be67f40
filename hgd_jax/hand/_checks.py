"""Input checks for the hand package: clear ``ValueError``s instead of NaNs later.

Shape checks always run (shapes are static under ``jit``); value checks (NaN / inf,
degenerate clouds) run only on concrete arrays and are skipped on tracers.
"""
from __future__ import annotations

import jax
import numpy as np

MIN_CLOUD_POINTS = 16  # same minimum as hgd_jax's other public entry points


def concrete(x) -> bool:
    """True when ``x`` holds values (not a tracer under jit / vmap)."""
    return not isinstance(x, jax.core.Tracer)


def shape_of(x) -> tuple:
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


def check_cloud(cloud, name: str = "cloud", batched: bool = False):
    """An object cloud (N, 3) (or (..., N, 3) if ``batched``), metres, finite, N >= 16."""
    s = shape_of(cloud)
    if len(s) < 2 or s[-1] != 3 or (not batched and len(s) != 2):
        want = "(..., N, 3)" if batched else "(N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {s}")
    if s[-2] == 0:
        raise ValueError(f"{name} is empty (0 points)")
    if s[-2] < MIN_CLOUD_POINTS:
        raise ValueError(f"{name} has only {s[-2]} points; need at least {MIN_CLOUD_POINTS}")
    if concrete(cloud):
        c = np.asarray(cloud, dtype=np.float64)
        if not np.issubdtype(np.asarray(cloud).dtype, np.floating):
            raise ValueError(f"{name} must be floating point, got {np.asarray(cloud).dtype}")
        if not np.all(np.isfinite(c)):
            raise ValueError(f"{name} contains NaN or inf")
        if np.ptp(c.reshape(-1, s[-2], 3), axis=1).max() <= 1e-6:
            raise ValueError(f"{name} is degenerate: all points coincide")
        if np.abs(c).max() > 10.0:
            raise ValueError(f"{name} spans more than 10 m; clouds must be in metres")
    return cloud
