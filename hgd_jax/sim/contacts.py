"""MJX face-contact positions placed as C MuJoCo places them: midway between the two surfaces.

MJX's box-box and convex-convex collisions (``mujoco.mjx._src.collision_convex``) build a
contact manifold by clipping the incident face against the reference face and report each
contact point *on the reference face*; C MuJoCo reports the point midway between the two
surfaces.  The distance and normal are the same, but the point - where the contact force
acts - is off by half the penetration, towards one body.  For a thin, light object squeezed
by 70 N pads the soft contacts penetrate several millimetres (2.7 g toothbrush: 4.3 mm per
pad), so one pad pushes at its own face and the other at the object's: a spurious couple
that lets MJX pivot grasps out of the hand that plain MuJoCo holds (``docs/sim.md``).

:func:`midpoint_manifolds` swaps in a wrapper of MJX's manifold function that moves every
penetrating point by half its depth along the reference normal, for the duration of a
``with`` block.  JAX reads it while tracing, so a function jitted inside the block keeps the
corrected collision; code traced outside is untouched.  jit caches a trace per function,
so a function first traced inside the block keeps the correction wherever it is called
later: the checker's compiled functions are keyed on their :class:`SimConfig`
(``contact_midpoint`` included), so the two settings never share a trace.  If the installed
MJX lacks the function (another version), the block warns once and changes nothing.
"""
from __future__ import annotations

import contextlib
import functools
import inspect
import threading
import warnings

import jax.numpy as jnp

try:  # private MJX module: checked, not assumed
    from mujoco.mjx._src import collision_convex as _cc
except ImportError:  # pragma: no cover - depends on the installed mujoco-mjx
    _cc = None

_NAME = "_create_contact_manifold"
_PARAMS = ["clipping_poly", "subject_poly", "clipping_norm", "subject_norm", "sep_axis"]
_lock = threading.RLock()
_warned = False


@functools.cache
def _supported() -> bool:
    fn = getattr(_cc, _NAME, None)
    return fn is not None and list(inspect.signature(getattr(fn, "__wrapped__", fn)).parameters) == _PARAMS


def _midpoint(original):
    def manifold(clipping_poly, subject_poly, clipping_norm, subject_norm, sep_axis):
        dist, pos, normal = original(clipping_poly, subject_poly, clipping_norm, subject_norm, sep_axis)  # (4,), (4, 3), (4, 3)
        # pos lies on the reference face; the incident point is pos + dist * clipping_norm (dist < 0)
        depth = jnp.where(dist < 0, dist, 0.0)  # (4,) non-contacts (dist = 1) stay where they are
        return dist, pos + 0.5 * depth[:, None] * clipping_norm, normal
    manifold.__wrapped__ = original
    return manifold


def active() -> bool:
    """True while a :func:`midpoint_manifolds` block has MJX's manifold function swapped."""
    return _cc is not None and hasattr(getattr(_cc, _NAME, None), "__wrapped__")


@contextlib.contextmanager
def midpoint_manifolds(enabled: bool = True):
    """Within the block, MJX face contacts sit midway between the surfaces (as in C MuJoCo).

    Re-entrant and thread-safe (a lock is held for the block); ``enabled=False`` does nothing.
    """
    global _warned
    if not enabled:
        yield
        return
    with _lock:
        if active():  # nested block: already swapped
            yield
            return
        if not _supported():
            if not _warned:
                warnings.warn("this mujoco-mjx has no collision_convex._create_contact_manifold(clipping_poly, ...): "
                              "MJX contact points stay on the reference face (SimConfig.contact_midpoint ignored)")
                _warned = True
            yield
            return
        original = getattr(_cc, _NAME)
        setattr(_cc, _NAME, _midpoint(original))
        try:
            yield
        finally:
            setattr(_cc, _NAME, original)
