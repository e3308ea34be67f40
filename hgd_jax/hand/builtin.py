"""A licence-free, MANO-compatible built-in right hand (our own geometry, no MANO data).

Same interface and joint semantics as MANO (:mod:`hgd_jax.hand.mano`): 16-joint tree with
``PARENTS``, 48 axis-angle pose values in the rest-frame axes, shape (10,), trans (3,),
21 output joints with the fingertips taken from surface vertices, so OakInk
``pose``/``shape``/``tsl`` drive it.  Rest pose (hand frame, metres): a flat right hand,
wrist joint at the origin, fingers along -x, palm facing -y, thumb on the +z side at about
45 degrees between the fingers and +z (MANO's rest convention).

Geometry: one closed surface per bone, a superellipsoid (tube with rounded ends) meshed in
rings with roughly even vertex spacing (~5-6 mm, like MANO's palm), rigidly skinned to its
joint (one-hot weights, no pose blend shapes).  The palm is a flat rounded box (about
9.1 x 8 x 2.7 cm); fingers and thumb are tubes of 1.2-2.8 cm diameter whose ends overlap
the neighbouring bones by 12 % of the bone length.  Bone lengths are round numbers of a
medium adult right hand (hand length ~18 cm, middle finger 8.7 cm from its MCP joint,
palm breadth 8 cm); the knuckle positions and finger splay of the rest pose were chosen
close (within ~1 cm) to the MANO mean hand's published rest joint layout, fingers fanned
out from +4 deg (index) to -30 deg (little finger), so OakInk finger poses bend similar
fingers in similar directions.

Shape (10,) approximates MANO's first betas loosely by named, linear blend shapes (one unit
~ one standard deviation of adult hands):
  beta[0] overall size (+4 % per unit), beta[1] finger and thumb length (+4 %),
  beta[2] palm length (+4 %), beta[3] palm breadth / finger spread (+4 %),
  beta[4] finger and palm thickness (+5 %); beta[5:] have no effect.
As in MANO the blend shapes add linearly and the joint regressor is exact for every beta.
PCA coefficients on this hand are plain axis-angle (``hands_components`` = identity).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.hand import mano

OVERLAP = 0.12  # fraction of a bone's length by which its tube reaches past each joint

# finger: (MCP joint, MCP position (m), splay angle towards +z (deg), bone lengths (m),
#          (thickness, width) half-sizes per bone (m))
_FINGERS = {
    "index": (1, (-0.088, -0.003, 0.020), 4.0, (0.036, 0.022, 0.021),
              ((0.0088, 0.0098), (0.0078, 0.0088), (0.0068, 0.0078))),
    "middle": (4, (-0.093, -0.002, -0.003), -9.0, (0.040, 0.025, 0.022),
               ((0.0091, 0.0101), (0.0081, 0.0091), (0.0071, 0.0081))),
    "pinky": (7, (-0.074, -0.007, -0.040), -30.0, (0.029, 0.018, 0.018),
              ((0.0076, 0.0084), (0.0068, 0.0076), (0.0061, 0.0069))),
    "ring": (10, (-0.085, -0.004, -0.024), -16.0, (0.037, 0.024, 0.021),
             ((0.0086, 0.0096), (0.0076, 0.0086), (0.0067, 0.0077))),
    "thumb": (13, (-0.024, -0.014, 0.025), None, (0.031, 0.027, 0.033),
              ((0.0125, 0.0140), (0.0105, 0.0112), (0.0092, 0.0098))),
}
_THUMB_DIR = np.array([-0.75, -0.10, 0.65])
# palm: centre offset from the wrist in the palm frame (along fingers, palmar, radial),
# half-sizes (length, thickness, breadth), exponents (lengthwise, cross-section)
_PALM_CENTRE = (0.0425, 0.0, -0.010)
_PALM_HALF = (0.0455, 0.0135, 0.040)
_PALM_EPS = (0.35, 0.5)
_FINGER_EPS = (0.6, 1.0)
# mesh resolution: (rings, vertices per ring)
_PALM_RES = (18, 36)
_BONE_RES = ((9, 10), (6, 10), (6, 10))
# linear shape coefficients per unit beta
_G_SIZE, _G_FLEN, _G_PLEN, _G_PWID, _G_THICK = 0.04, 0.04, 0.04, 0.04, 0.05


class _Segment(NamedTuple):
    joint: int
    frame: np.ndarray  # (3, 3) columns e1 (along bone), e2 (palmar), e3 = e1 x e2
    unit: np.ndarray  # (P, 3) local unit-shape coordinates (s, y, z) in [-1, 1]
    faces: np.ndarray  # (F, 3) local indices


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _finger_dir(name):
    if name == "thumb":
        return _unit(_THUMB_DIR)
    ang = np.deg2rad(_FINGERS[name][2])
    return np.array([-np.cos(ang), 0.0, np.sin(ang)])


def _factors(beta):
    b = np.zeros(mano.NUM_BETAS)
    b[: len(beta)] = beta
    size = _G_SIZE * b[0]
    return dict(len=1 + size + _G_FLEN * b[1], px=1 + size + _G_PLEN * b[2], py=1 + size,
                pz=1 + size + _G_PWID * b[3], thick=1 + size + _G_THICK * b[4])


def _geometry(beta):
    """Joints (16, 3) and per-segment (origin, centre offset (3,), half-sizes (3,)), all
    affine in beta."""
    f = _factors(beta)
    joints = np.zeros((16, 3))
    seg = {0: (np.zeros(3), np.array([_PALM_CENTRE[0] * f["px"], 0.0, _PALM_CENTRE[2] * f["pz"]]),
               np.array([_PALM_HALF[0] * f["px"], _PALM_HALF[1] * f["thick"], _PALM_HALF[2] * f["pz"]]))}
    for name, (m, pos, _, lengths, radii) in _FINGERS.items():
        d = _finger_dir(name)
        j = np.array(pos) * np.array([f["px"], f["py"], f["pz"]])
        for i in range(3):
            k = m + i
            joints[k] = j
            L = lengths[i] * f["len"]
            if i < 2:
                off, half = 0.5 * L, L * (0.5 + OVERLAP)
            else:  # distal: from the joint (minus overlap) to the fingertip exactly
                off, half = 0.5 * L * (1 - OVERLAP), 0.5 * L * (1 + OVERLAP)
            b, c = radii[i]
            seg[k] = (j.copy(), np.array([off, 0.0, 0.0]), np.array([half, b * f["thick"], c * f["thick"]]))
            j = j + L * d
    return joints, seg


def _arclength_samples(points, n, interior):
    """Parameters (indices into a dense curve) at even arc length; (n,) floats in [0, 1]."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    t = np.linspace(0, 1, len(points))
    targets = np.linspace(0, 1, n + 2)[1:-1] if interior else np.linspace(0, 1, n, endpoint=False)
    return np.interp(targets, cum, t)


def _sgnpow(x, e):
    return np.sign(x) * np.abs(x) ** e


def _superellipsoid(n_rings, n_lon, eps, half):
    """Unit-shape points (2 + n_rings * n_lon, 3) (s, y, z) and outward faces; vertex 0 is
    the proximal pole (s = -1), the last the distal pole (s = +1).  Samples are spaced
    evenly along the surface for the rest half-sizes ``half``."""
    e1, e2 = eps
    a, b, c = half
    dense = 4000
    # cross-section: (y, z) = (cos^e2, sin^e2) scaled (b, c), even arc length
    w = np.linspace(0, 2 * np.pi, dense)
    ring = np.stack([b * _sgnpow(np.cos(w), e2), c * _sgnpow(np.sin(w), e2)], -1)
    wu = 2 * np.pi * _arclength_samples(ring, n_lon, interior=False)
    cy, cz = _sgnpow(np.cos(wu), e2), _sgnpow(np.sin(wu), e2)
    # profile: s in [-1, 1], radius (1 - |s|^(2/e1))^(e1/2), even arc length
    s = np.linspace(-1, 1, dense)
    r = np.clip(1 - np.abs(s) ** (2 / e1), 0, None) ** (e1 / 2)
    prof = np.stack([a * s, 0.5 * (b + c) * r], -1)
    su = -1 + 2 * _arclength_samples(prof, n_rings, interior=True)
    ru = np.clip(1 - np.abs(su) ** (2 / e1), 0, None) ** (e1 / 2)
    pts = [np.array([-1.0, 0.0, 0.0])]
    for si, ri in zip(su, ru):
        pts.extend(np.stack([np.full(n_lon, si), ri * cy, ri * cz], -1))
    pts.append(np.array([1.0, 0.0, 0.0]))
    pts = np.array(pts)
    last = len(pts) - 1
    faces = []
    rid = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append((0, rid(0, j + 1), rid(0, j)))
        faces.append((last, rid(n_rings - 1, j), rid(n_rings - 1, j + 1)))
        for i in range(n_rings - 1):
            faces.append((rid(i, j), rid(i, j + 1), rid(i + 1, j + 1)))
            faces.append((rid(i, j), rid(i + 1, j + 1), rid(i + 1, j)))
    faces = np.array(faces)
    # make the faces point outwards (positive signed volume)
    scaled = pts * np.array(half)
    tri = scaled[faces]
    vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    if vol < 0:
        faces = faces[:, ::-1]
    return pts, faces


def _frames(rest_joints):
    """Rest frames (16, 3, 3) of the segments: columns (along bone, palmar, e1 x e2)."""
    palm_n = np.asarray(mano.MANO_PALM_NORMAL, np.float64)
    thumb_p = mano.thumb_palmar_direction(rest_joints, palm_n)
    frames = np.zeros((16, 3, 3))
    frames[0] = np.stack([[-1.0, 0, 0], palm_n, np.cross([-1.0, 0, 0], palm_n)], 1)
    for name, (m, *_rest) in _FINGERS.items():
        e1 = _finger_dir(name)
        p = thumb_p if name == "thumb" else palm_n
        e2 = _unit(p - e1 * (p @ e1))
        for k in range(m, m + 3):
            frames[k] = np.stack([e1, e2, np.cross(e1, e2)], 1)
    return frames


def _segments():
    rest_joints, seg0 = _geometry(np.zeros(mano.NUM_BETAS))
    frames = _frames(rest_joints)
    out = []
    for k in range(16):
        if k == 0:
            res, eps = _PALM_RES, _PALM_EPS
        else:
            res, eps = _BONE_RES[(k - 1) % 3], _FINGER_EPS
        pts, faces = _superellipsoid(res[0], res[1], eps, seg0[k][2])
        out.append(_Segment(k, frames[k], pts, faces))
    return out


def _vertices(beta, segments):
    """Vertices (V, 3) and joints (16, 3) of the rest pose for shape ``beta`` (numpy)."""
    joints, seg = _geometry(beta)
    verts = []
    for s in segments:
        origin, centre, half = seg[s.joint]
        verts.append(origin + (centre + s.unit * half) @ s.frame.T)
    return np.concatenate(verts), joints


def rest_joints(beta=None) -> np.ndarray:
    """Analytic rest joints (16, 3) of the built-in hand for shape ``beta`` (metres)."""
    return _geometry(np.zeros(mano.NUM_BETAS) if beta is None else np.asarray(beta, np.float64))[0]


def segment_slices() -> list[slice]:
    """Vertex index range of each of the 16 bone surfaces (index = joint id)."""
    sizes = [len(s.unit) for s in _segments()]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    return [slice(int(starts[k]), int(starts[k + 1])) for k in range(16)]


def _buried(verts, part, segments, margin=0.9):
    """(V,) True for vertices inside another bone's surface (cannot touch anything)."""
    _, seg = _geometry(np.zeros(mano.NUM_BETAS))
    inside = np.zeros(len(verts), bool)
    for s in segments:
        origin, centre, half = seg[s.joint]
        e1, e2 = (_PALM_EPS if s.joint == 0 else _FINGER_EPS)
        u = np.abs(((verts - origin) @ s.frame - centre) / half)  # (V, 3) unit-shape coordinates
        f = (u[:, 1] ** (2 / e2) + u[:, 2] ** (2 / e2)) ** (e2 / e1) + u[:, 0] ** (2 / e1)
        inside |= (f < margin) & (part != s.joint)
    return inside


@functools.lru_cache(maxsize=4)
def _build(dtype_name: str) -> mano.HandModel:
    # Eager even when first called inside a jit / vmap / grad trace: the cached model must
    # hold concrete arrays, never tracers (and the NumPy steps below need concrete values).
    with jax.ensure_compile_time_eval():
        return _build_eager(dtype_name)


def _build_eager(dtype_name: str) -> mano.HandModel:
    segments = _segments()
    v0, j0 = _vertices(np.zeros(mano.NUM_BETAS), segments)
    nv = len(v0)
    shapedirs = np.zeros((nv, 3, mano.NUM_BETAS))
    for i in range(mano.NUM_BETAS):
        e = np.zeros(mano.NUM_BETAS)
        e[i] = 1.0
        shapedirs[:, :, i] = _vertices(e, segments)[0] - v0  # exact: vertices are affine in beta
    faces, part, tips = [], [], {}
    jreg = np.zeros((16, nv))
    start = 0
    for s in segments:
        p = len(s.unit)
        faces.append(s.faces + start)
        part.append(np.full(p, s.joint))
        # joint = fixed affine combination of 4 vertices of its own bone surface
        n_rings, n_lon = _PALM_RES if s.joint == 0 else _BONE_RES[(s.joint - 1) % 3]
        mid = 1 + (n_rings // 2) * n_lon
        idx = np.array([0, p - 1, mid, mid + n_lon // 4]) + start
        a = np.concatenate([v0[idx].T, np.ones((1, 4))], 0)  # (4, 4)
        w = np.linalg.solve(a, np.append(j0[s.joint], 1.0))
        jreg[s.joint, idx] = w
        if s.joint in (3, 6, 9, 12, 15):
            tips[s.joint] = start + p - 1  # distal pole = fingertip
        start += p
    faces = np.concatenate(faces)
    part = np.concatenate(part)
    weights = np.eye(16)[part]
    normals = np.asarray(mano.vertex_normals(jnp.asarray(v0), jnp.asarray(faces)))
    palm_n = np.asarray(mano.MANO_PALM_NORMAL, np.float64)
    mask = mano.palm_side_mask(normals, part, j0, palm_n) & ~_buried(v0, part, segments)
    dt = jnp.dtype(dtype_name)
    return mano.HandModel(
        v_template=jnp.asarray(v0, dt), shapedirs=jnp.asarray(shapedirs, dt),
        posedirs=jnp.zeros((nv, 3, 9 * 15), dt), j_regressor=jnp.asarray(jreg, dt),
        weights=jnp.asarray(weights, dt), faces=jnp.asarray(faces, jnp.int32),
        tip_vertices=jnp.asarray([tips[k] for k in (15, 3, 6, 12, 9)], jnp.int32),
        palm_mask=jnp.asarray(mask), part=jnp.asarray(part, jnp.int32),
        hands_components=jnp.eye(45, dtype=dt), hands_mean=jnp.zeros(45, dt),
        palm_normal=jnp.asarray(palm_n, dt), finger_axis=jnp.asarray([-1.0, 0.0, 0.0], dt))


def builtin_hand(dtype=jnp.float32) -> mano.HandModel:
    """The built-in right hand as a :class:`~hgd_jax.hand.mano.HandModel` (cached per dtype;
    concrete arrays, also when first called inside a trace)."""
    return _build(jnp.dtype(dtype).name)
