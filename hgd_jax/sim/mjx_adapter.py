"""Every use of MuJoCo MJX internals by :mod:`hgd_jax.sim`, in one place, for the checked MJX versions.

The grasp check reads MJX state that MJX keeps in private fields and changes one private
function; nothing else in :mod:`hgd_jax.sim` touches MJX beyond its public API (and that only
through :data:`mjx` here):

- ``Data._impl.contact`` (``dist`` m, ``pos`` m, ``geom`` ids): the contact buffer of the JAX
  implementation (:func:`contact_dist`, :func:`contact_geom`, :func:`contact_pos`).
- ``Model._impl.mesh_convex`` (per mesh: ``vert``, ``face``, ``face_normal``, ``edge``,
  ``edge_face_normal``): padded to common shapes so same-layout models stack
  (:func:`pad_convex_meshes`).
- ``Model._impl.geom_rbound_hfield``: per-geom bounding radii that MJX reads for height fields
  only, zeroed so that models of one layout hash alike (:func:`put_model`).
- ``mujoco.mjx._src.collision_convex._create_contact_manifold``: wrapped so that face contacts sit
  midway between the two surfaces, as C MuJoCo places them (:func:`midpoint_contacts`).

:func:`require_known_version` raises :class:`UnsupportedMJXError` unless the installed
mujoco-mjx is one of :data:`KNOWN_VERSIONS` (the versions these internals were read against);
the MJX check calls it before building anything.  Importing this module never fails on an
unknown version, so plain-MuJoCo code (``reference_check``) keeps working; nor when mujoco-mjx
is not installed at all (e.g. a plain-MuJoCo labeller carrying only ``mujoco``'s wheel): then
:data:`mjx` is a :class:`MissingMJX` whose every attribute raises an ``ImportError`` saying so.

Importing MJX without its optional Warp backend makes MJX print ``Failed to import warp: No
module named 'warp'`` and ``Failed to import mujoco_warp: No module named 'warp'`` to stdout
(``mujoco/mjx/warp/__init__.py``).  MJX's JAX implementation, the one used here, does not need
Warp, so :data:`mjx` is imported with exactly those two lines dropped; any other output of the
import is written through unchanged.

Face-contact points.  MJX's box-box and convex-convex collisions clip the incident face
against the reference face and report each contact point *on the reference face*; C MuJoCo
reports the point midway between the two surfaces.  Distance and normal agree; the point,
where the contact force acts, is off by half the penetration.  For a thin, light object
squeezed by 70 N pads the soft contacts penetrate millimetres (4.3 mm per pad into a 2.7 g
toothbrush), so one pad pushes at its own face and the other at the object's: a couple that
lets MJX pivot grasps out of the hand that plain MuJoCo holds (``docs/sim.md``).  Within a
:func:`midpoint_contacts` block, the wrapper moves every penetrating point by half its depth
along the reference normal.  JAX reads the flag while tracing, so whatever is traced inside
the block keeps the correction in its compiled form, and code traced outside is untouched.
The flag is a :mod:`contextvars` variable: per thread, re-entrant, no lock.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import importlib.metadata
import inspect
import io
import re
import sys
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hgd_jax.sim.cpu_deadlock import version_tuple

# --- quiet import of MJX ------------------------------------------------------------------------

# MJX's messages for the optional Warp backend when the ``warp`` package is absent (the normal
# install): these two lines exactly, nothing else, are dropped from the import's stdout
_OPTIONAL_BACKEND_LINE = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp'")


def without_optional_backend_lines(text: str) -> str:
    """``text`` less the lines that are exactly MJX's missing-Warp messages (:data:`_OPTIONAL_BACKEND_LINE`)."""
    return "".join(ln for ln in text.splitlines(keepends=True)
                   if not _OPTIONAL_BACKEND_LINE.fullmatch(ln.rstrip("\r\n")))


class MissingMJX:
    """Stands for ``mujoco.mjx`` when it cannot be imported: any attribute raises ``ImportError``
    with the reason, so only the MJX check fails, at its first use, and plain MuJoCo works."""

    def __init__(self, reason: str):
        self.reason = reason

    def error(self, what: str = "the MJX grasp check") -> ImportError:
        return ImportError(f"{what} needs the mujoco-mjx package, which could not be imported ({self.reason}); "
                           f"install mujoco-mjx, or use the plain-MuJoCo check (hgd_jax.sim.reference_check, "
                           f"--labeller mujoco)")

    def __getattr__(self, name):
        raise self.error(f"mujoco.mjx.{name} (the MJX grasp check)")


def _import_mjx():
    """``mujoco.mjx``, imported with MJX's missing-Warp messages dropped from its stdout, or a
    :class:`MissingMJX` when it is not installed."""
    if sys.modules.get("mujoco.mjx") is not None:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import mujoco.mjx as module
    except ImportError as e:
        return MissingMJX(f"{type(e).__name__}: {e}")
    finally:
        kept = without_optional_backend_lines(buf.getvalue())
        if kept:
            sys.stdout.write(kept)
    return module


mjx = _import_mjx()

try:  # a private module: its absence fails require_known_version, not the import of hgd_jax.sim
    from mujoco.mjx._src import collision_convex as _collision_convex  # noqa: E402  (after the quiet import)
except ImportError:  # pragma: no cover - depends on the installed mujoco-mjx
    _collision_convex = None

# --- version gate ---------------------------------------------------------------------------------

KNOWN_VERSIONS = ((3, 17),)  # (major, minor) of mujoco-mjx whose internals this module was read against


class UnsupportedMJXError(RuntimeError):
    """The installed mujoco-mjx is not one whose internals :mod:`hgd_jax.sim.mjx_adapter` knows."""


@functools.cache
def installed_version() -> tuple[int, ...]:
    """The installed mujoco-mjx version, e.g. ``(3, 17, 0)`` (``mujoco.__version__`` for a source build)."""
    try:
        return version_tuple(importlib.metadata.version("mujoco-mjx"))
    except importlib.metadata.PackageNotFoundError:
        return version_tuple(mujoco.__version__)


_MANIFOLD = "_create_contact_manifold"
_MANIFOLD_PARAMS = ["clipping_poly", "subject_poly", "clipping_norm", "subject_norm", "sep_axis"]


def _manifold_signature_ok() -> bool:
    fn = getattr(_collision_convex, _MANIFOLD, None)
    fn = getattr(fn, "__wrapped__", fn)
    return fn is not None and list(inspect.signature(fn).parameters) == _MANIFOLD_PARAMS


def require_known_version(version: tuple[int, ...] | None = None) -> None:
    """Raise :class:`UnsupportedMJXError` unless ``version`` (default: the installed mujoco-mjx's)
    is in :data:`KNOWN_VERSIONS` and MJX's manifold function has the expected signature."""
    if isinstance(mjx, MissingMJX):
        raise mjx.error()
    v = tuple(version) if version is not None else installed_version()
    known = ", ".join(f"{a}.{b}.*" for a, b in KNOWN_VERSIONS)
    if tuple(v[:2]) not in KNOWN_VERSIONS:
        raise UnsupportedMJXError(
            f"hgd_jax.sim's MJX grasp check reads MJX internals (Data._impl.contact, Model._impl.mesh_convex, "
            f"Model._impl.geom_rbound_hfield, collision_convex.{_MANIFOLD}) checked against mujoco-mjx {known}; "
            f"the installed mujoco-mjx is {'.'.join(map(str, v)) or 'unknown'}.  Install a checked version "
            f"(pip install 'mujoco=={KNOWN_VERSIONS[-1][0]}.{KNOWN_VERSIONS[-1][1]}.*' "
            f"'mujoco-mjx=={KNOWN_VERSIONS[-1][0]}.{KNOWN_VERSIONS[-1][1]}.*'), or check those internals in "
            f"the new version and add it to hgd_jax/sim/mjx_adapter.py KNOWN_VERSIONS.  "
            f"The plain-MuJoCo reference_check does not need MJX.")
    if version is None and not _manifold_signature_ok():
        raise UnsupportedMJXError(f"mujoco-mjx {'.'.join(map(str, v))}: collision_convex.{_MANIFOLD} does not "
                                  f"have the parameters {_MANIFOLD_PARAMS} this module wraps")


# --- model and data -------------------------------------------------------------------------------

def put_model(m: mujoco.MjModel):
    """``m`` as an MJX model of the JAX implementation, with the height-field bounding radii
    zeroed when ``m`` has no height field (MJX reads them for height fields only; as static
    numpy data they would make every object's model a separate jit key)."""
    mx = mjx.put_model(m, impl="jax")
    if np.any(np.asarray(m.geom_type) == mujoco.mjtGeom.mjGEOM_HFIELD):
        return mx
    return mx.replace(_impl=mx._impl.replace(geom_rbound_hfield=np.zeros_like(mx._impl.geom_rbound_hfield)))


def make_data(mx):
    """A fresh MJX data of the JAX implementation for model ``mx``."""
    return mjx.make_data(mx, impl="jax")


def _pad_edge(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Pad by repeating the last entry along each axis ('edge'), which adds only duplicates."""
    return np.pad(x, [(0, s - d) for d, s in zip(x.shape, shape)], mode="edge")


_CONVEX_FIELDS = ("vert", "face", "face_normal", "edge", "edge_face_normal")


def pad_convex_meshes(models: list) -> list:
    """MJX models whose convex-hull arrays (per mesh slot) are padded with duplicate entries to
    the largest shape over ``models``, so models of one geom layout have equal leaf shapes."""
    conv = [m._impl.mesh_convex for m in models]
    if not conv or not len(conv[0]):
        return list(models)
    new = [list(c) for c in conv]
    for k in range(len(conv[0])):
        for field in _CONVEX_FIELDS:
            arrs = [np.asarray(getattr(c[k], field)) for c in conv]
            shape = tuple(np.max([a.shape for a in arrs], axis=0))
            for i, a in enumerate(arrs):
                new[i][k] = new[i][k].replace(**{field: jnp.asarray(_pad_edge(a, shape))})
    return [m.replace(_impl=m._impl.replace(mesh_convex=tuple(n))) for m, n in zip(models, new)]


def contact_dist(d) -> jax.Array:
    """Signed distances (ncon,) m of the contact buffer (< 0: penetrating; unused slots far positive)."""
    return d._impl.contact.dist


def contact_pos(d) -> jax.Array:
    """Contact points (ncon, 3), world frame, m."""
    return d._impl.contact.pos


def contact_geom(d) -> jax.Array:
    """Geom id pairs (ncon, 2) of the contact buffer's slots (fixed per model, unless
    ``SimConfig.max_geom_pairs`` / ``max_contact_points`` cap them: then chosen per step)."""
    return d._impl.contact.geom


# --- face-contact points midway between the surfaces -------------------------------------------------

_midpoint_on = contextvars.ContextVar("hgd_jax_mjx_midpoint_contacts", default=False)
_install_lock = threading.Lock()


def _midpoint_wrapper(original):
    def manifold(clipping_poly, subject_poly, clipping_norm, subject_norm, sep_axis):
        dist, pos, normal = original(clipping_poly, subject_poly, clipping_norm, subject_norm, sep_axis)
        if not _midpoint_on.get():  # read at trace time
            return dist, pos, normal
        # pos (4, 3) lies on the reference face; the incident point is pos + dist * clipping_norm (dist < 0)
        depth = jnp.where(dist < 0, dist, 0.0)  # (4,); non-contacts (dist = 1) stay where they are
        return dist, pos + 0.5 * depth[:, None] * clipping_norm, normal
    manifold.__wrapped__ = original
    manifold.__hgd_midpoint__ = True
    return manifold


def _install_wrapper() -> None:
    """Wrap MJX's manifold function once (the wrapper is transparent outside a block)."""
    with _install_lock:
        fn = getattr(_collision_convex, _MANIFOLD)
        if not getattr(fn, "__hgd_midpoint__", False):
            setattr(_collision_convex, _MANIFOLD, _midpoint_wrapper(fn))


def active() -> bool:
    """True while MJX traces in this context place face contacts midway (inside an enabled block)."""
    fn = getattr(_collision_convex, _MANIFOLD, None)
    return bool(_midpoint_on.get()) and getattr(fn, "__hgd_midpoint__", False)


@contextlib.contextmanager
def midpoint_contacts(enabled: bool = True):
    """Within the block, MJX face contacts traced here sit midway between the surfaces (as in C
    MuJoCo); ``enabled=False`` places them on the reference face (MJX's own), also inside an
    enabled block.  Per thread / context, nestable."""
    if enabled:
        require_known_version()
        _install_wrapper()
    token = _midpoint_on.set(bool(enabled))
    try:
        yield
    finally:
        _midpoint_on.reset(token)
