"""Random shape families of the training world: builders ``(rng) -> CompoundObject``.

Each family draws a whole object from a NumPy generator, so an instance is deterministic
from its seed (:func:`make_family_object` seeds the generator with ``(crc32(family),
seed)``, as :mod:`hgd_jax.objects.procedural` does).  Units: metres, kg/m^3; object frame
with the origin at the bounding-box centre; upright shapes stand along +z.  Longest sides
lie in 2-25 cm (``SIZE_RANGE``); density and friction are drawn per instance
(``SOLID_DENSITY`` for solid bodies, ``SHELL_DENSITY`` for thin walls; ``FRICTION``).

Families (part labels in brackets):

- ``union``: random unions of boxes, capsules, spheres and convex pieces, every piece
  overlapping one before it; some carry a ring handle, a straight handle (tools: handle +
  head) or a thin fin [body, handle, head].
- ``superquadric``: convex superellipsoids (both exponents in [0.25, 1.9]) as the hull of
  42 surface points [body].
- ``polytope``: convex hulls of 6-20 random points around an ellipsoid [body].
- ``revolution``: solids of revolution of a random radius profile: 2-5 stacked convex
  frustum slices, sometimes elliptic, sometimes with a narrower cap on top [body, cap].
- ``vessel``: cups, bowls and pots: 8-10 thin convex wall panels round a base disk, some
  with a ring handle [body, base, handle].
- ``ring``: rings and tubes: open annuli of 8-10 convex panels, or closed chains of 8-10
  capsules round a circle or ellipse [body].
- ``extrusion``: prisms of random star-shaped polygons (thin plates to blocks), split into
  convex pieces by merging the polygon's fan triangles [body].
- ``holed_plate``: plates, washers and nuts: a convex outline with a convex hole, as one
  convex piece per outline edge [body].
- ``blob``: smooth random blobs: marching cubes of a sum of 2-6 Gaussians, as a mesh; its
  :class:`CompoundObject` comes from convex decomposition (``hgd_jax.sim.from_trimesh``,
  seconds per object), see :func:`blob_mesh` and :func:`hgd_jax.objects.world.make`.

Every primitive family keeps at most ``MAX_GEOMS`` geoms per object (the padded MJX
layout of a batch grows with the largest object).
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Callable

import numpy as np

from hgd_jax.objects.geometry import object_bounds, quat_axis_angle, quat_z_to, scale_primitive
from hgd_jax.objects.procedural import _box, _capsule, _ellipsoid, _frustum, _shell, _sphere, centre_primitives
from hgd_jax.shapes import CompoundObject, Primitive

MAX_GEOMS = 12
SIZE_RANGE = (0.02, 0.25)  # longest side of every instance, metres
SOLID_DENSITY = (100.0, 1200.0)  # kg/m^3, log-uniform: foam and wood to full bottles
SHELL_DENSITY = (500.0, 2500.0)  # kg/m^3, log-uniform: thin walls of plastic, ceramic, glass, metal sheet
FRICTION = (0.5, 1.0)  # sliding friction, uniform


# --------------------------------------------------------------------------- shared draws


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _longest(rng: np.random.Generator, lo: float = 0.03, hi: float = 0.22) -> float:
    """Target longest side (m), log-uniform in [lo, hi]."""
    return _log_uniform(rng, lo, hi)


def _random_rotation(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple(float(c) for c in q * np.sign(q[0] + 1e-12))


def _finish(prims, rng: np.random.Generator, family: str, shell: bool = False) -> CompoundObject:
    """Centre the primitives on their bounding box, bring the longest side into SIZE_RANGE
    (a uniform rescale, only when outside), draw density and friction."""
    prims = tuple(prims)
    if len(prims) > MAX_GEOMS:
        raise ValueError(f"{family}: {len(prims)} geoms exceed MAX_GEOMS={MAX_GEOMS}")
    tmp = CompoundObject(family, family, prims)
    b = object_bounds(tmp)
    longest = float(np.max(b[1] - b[0]))
    target = float(np.clip(longest, SIZE_RANGE[0] * 1.05, SIZE_RANGE[1] * 0.98))
    prims = centre_primitives(prims, (b[0] + b[1]) / 2)
    if target != longest:
        prims = tuple(scale_primitive(p, target / longest) for p in prims)
    density = _log_uniform(rng, *(SHELL_DENSITY if shell else SOLID_DENSITY))
    friction = float(rng.uniform(*FRICTION))
    return CompoundObject(family, family, prims, density=density, friction=friction)


def _ray_to_surface(p: Primitive, direction, iters: int = 40) -> np.ndarray:
    """Point (3,) where the ray from primitive p's centre along `direction` leaves p (object
    frame; p is convex, so the ray leaves once).  Bisection on p's signed distance."""
    from hgd_jax.objects.geometry import ObjectSDF

    sdf = ObjectSDF(CompoundObject("p", "p", (p,)))
    c = np.asarray(p.pos, float)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    hi = float(np.max(sdf.bounds[1] - sdf.bounds[0])) + 1e-3
    lo = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if sdf.primitive((c + mid * d)[None], 0)[0] < 0:
            lo = mid
        else:
            hi = mid
    return c + lo * d


def _half_length_z(p: Primitive) -> float:
    """Half extent (m) of a primitive along its own local z axis."""
    if p.kind == "box":
        return p.size[2]
    if p.kind == "sphere":
        return p.size[0]
    if p.kind == "capsule":
        return p.size[0] + p.size[1]
    return float(np.abs(np.asarray(p.vertices)[:, 2]).max())


def _random_piece(rng: np.random.Generator, scale: float, centre, quat, part: str) -> Primitive:
    """One random box / capsule / sphere / ellipsoid hull / frustum of size ~scale (m)."""
    kind = rng.choice(["box", "capsule", "sphere", "ellipsoid", "frustum"], p=[0.35, 0.25, 0.1, 0.15, 0.15])
    dims = scale * rng.uniform(0.25, 1.0, size=3)
    if kind == "box":
        return _box(centre, dims / 2, part, quat)
    if kind == "sphere":
        return _sphere(centre, dims[0] / 2, part)
    if kind == "capsule":
        r = dims[0] / 4
        return Primitive("capsule", (float(r), float(max(dims[2] / 2 - r, r))), tuple(float(c) for c in centre),
                         quat, part=part)
    if kind == "ellipsoid":
        e = _ellipsoid((0, 0, 0), dims / 2, part, lat=3, lon=8)
        return dataclasses.replace(e, pos=tuple(float(c) for c in centre), quat=quat)
    f = _frustum((0, 0, 0), dims[0] / 2, dims[0] / 2 * rng.uniform(0.5, 1.2), dims[2], part, sides=12)
    return dataclasses.replace(f, pos=tuple(float(c) for c in centre), quat=quat)


def _ring_handle(rng: np.random.Generator, body: Primitive, thickness: float, part: str = "handle",
                 segments: int = 3) -> list[Primitive]:
    """A loop handle of `segments` capsules on the +x side of `body`: both ends sit inside it."""
    b = object_bounds(CompoundObject("b", "b", (body,)))
    zc = float(np.asarray(body.pos)[2])
    span = 0.5 * (b[1, 2] - b[0, 2]) * rng.uniform(0.4, 0.8)
    ends = [_ray_to_surface(body, (1.0, 0.0, dz)) for dz in (-1e-9, 1e-9)]  # the +x surface at mid-height
    x_wall = float(ends[0][0])
    reach = rng.uniform(0.6, 1.3) * span
    pts = []
    for t in np.linspace(-np.pi / 2, np.pi / 2, segments + 1):
        pts.append(np.array([x_wall - 0.6 * thickness + reach * np.cos(t), 0.0, zc + span * np.sin(t)]))
    for k in (0, -1):  # anchor both ends inside the body's wall
        inner = _ray_to_surface(body, (1.0, 0.0, (pts[k][2] - zc) / max(x_wall - float(body.pos[0]), 1e-6)))
        pts[k] = inner - np.array([0.6 * thickness, 0.0, 0.0])
    return [_capsule(pts[i], pts[i + 1], thickness, part) for i in range(segments)]


# --------------------------------------------------------------------------- families


def build_union(rng: np.random.Generator) -> CompoundObject:
    """Random union of 2-9 primitives: a core, pieces grown on earlier pieces (each new
    piece contains a surface point of its parent, so the union is connected), then maybe
    a ring handle, a straight handle (a tool) or a thin fin."""
    size = _longest(rng, 0.04, 0.2)
    style = rng.choice(["blob", "ring_handle", "tool", "fin"], p=[0.45, 0.2, 0.2, 0.15])
    core_scale = size * (0.45 if style == "tool" else 0.6)
    prims = [_random_piece(rng, core_scale, (0.0, 0.0, 0.0), _random_rotation(rng) if rng.random() < 0.5
                           else (1.0, 0.0, 0.0, 0.0), "head" if style == "tool" else "body")]
    if style == "ring_handle":  # an upright core the handle wraps onto
        r, h = core_scale * rng.uniform(0.25, 0.45), core_scale * rng.uniform(0.7, 1.2)
        prims[0] = rng.choice([_frustum((0, 0, 0), r, r * rng.uniform(0.8, 1.15), h, "body", sides=16),
                               _box((0, 0, 0), (r, r * rng.uniform(0.6, 1.0), h / 2), "body")])
    n_extra = int(rng.integers(1, 6 if style == "blob" else 4))
    for _ in range(n_extra):
        parent = prims[int(rng.integers(len(prims)))]
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        anchor = _ray_to_surface(parent, d)
        quat = quat_z_to(d)
        piece = _random_piece(rng, core_scale * rng.uniform(0.4, 0.8), (0.0, 0.0, 0.0), quat, parent.part)
        centre = anchor + d * _half_length_z(piece) * rng.uniform(0.2, 0.8)
        prims.append(dataclasses.replace(piece, pos=tuple(float(c) for c in centre)))
    if style == "ring_handle":
        prims += _ring_handle(rng, prims[0], size * rng.uniform(0.03, 0.06), segments=int(rng.integers(3, 5)))
    elif style == "tool":
        head = prims[0]
        d = np.array([-1.0, 0.0, 0.0])
        anchor = _ray_to_surface(head, d)
        length, r = size * rng.uniform(0.5, 0.8), size * rng.uniform(0.03, 0.07)
        end = anchor + d * length
        if rng.random() < 0.5:
            prims.append(_capsule(anchor - d * r, end, r, "handle"))
        else:
            prims.append(_box((anchor + end) / 2 - d * r / 2, (length / 2 + r / 2, r, r * rng.uniform(0.5, 1.0)),
                              "handle"))
    elif style == "fin":
        parent = prims[0]
        d = rng.normal(size=3)
        d[2] = 0.0
        d /= np.linalg.norm(d) + 1e-12
        anchor = _ray_to_surface(parent, d)
        t = rng.uniform(0.0015, 0.004)
        ext = size * rng.uniform(0.2, 0.45)
        rot = quat_axis_angle((0, 0, 1), float(np.arctan2(d[1], d[0])))
        prims.append(_box(anchor + d * ext * 0.4, (ext / 2, t, size * rng.uniform(0.1, 0.3)), "body", rot))
    return _finish(prims[:MAX_GEOMS], rng, "union")


def superquadric_points(radii, e1: float, e2: float, lat: int = 5, lon: int = 8) -> np.ndarray:
    """lat * lon + 2 points on the superellipsoid |x/a|^(2/e2) + |y/b|^(2/e2))^(e2/e1) + |z/c|^(2/e1) = 1
    (metres, centred), on the parametric latitude/longitude grid."""
    def spow(c, e):
        return np.sign(c) * np.abs(c) ** e

    a, b, c = radii
    pts = [[0.0, 0.0, -c], [0.0, 0.0, c]]
    for row, eta in enumerate(np.linspace(-np.pi / 2, np.pi / 2, lat + 2)[1:-1]):
        for om in 2 * np.pi * (np.arange(lon) + 0.5 * (row % 2)) / lon + np.pi / lon:
            ce = spow(np.cos(eta), e1)
            pts.append([a * ce * spow(np.cos(om), e2), b * ce * spow(np.sin(om), e2), c * spow(np.sin(eta), e1)])
    return np.array(pts)


def build_superquadric(rng: np.random.Generator) -> CompoundObject:
    """A convex superellipsoid (exponents 0.25-1.9: boxy to diamond-like), semi-axes of up
    to 5:1 aspect, as one convex hull of 42 surface points."""
    size = _longest(rng)
    radii = size / 2 * np.sort(rng.uniform(0.2, 1.0, size=3))[::-1]
    radii[0] = size / 2
    radii = rng.permutation(radii)
    e1, e2 = rng.uniform(0.25, 1.9, size=2)
    v = superquadric_points(radii, float(e1), float(e2))
    prim = Primitive("convex", (), (0.0, 0.0, 0.0), _random_rotation(rng) if rng.random() < 0.3 else
                     (1.0, 0.0, 0.0, 0.0), _hull_vertices(v), part="body")
    return _finish([prim], rng, "superquadric")


def _hull_vertices(points) -> np.ndarray:
    from scipy.spatial import ConvexHull

    p = np.asarray(points, float)
    return p[ConvexHull(p).vertices]


def build_polytope(rng: np.random.Generator) -> CompoundObject:
    """Convex hull of 6-20 random points: directions uniform, radii 0.6-1 of a random
    ellipsoid (aspect up to 6:1, so slabs and sticks appear)."""
    size = _longest(rng)
    radii = size / 2 * np.array([1.0, rng.uniform(0.17, 1.0), rng.uniform(0.17, 1.0)])
    n = int(rng.integers(6, 21))
    while True:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = d * rng.uniform(0.6, 1.0, size=(n, 1)) * rng.permutation(radii)
        v = _hull_vertices(pts)
        if len(v) >= 4:
            break
    return _finish([Primitive("convex", (), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), v, part="body")], rng, "polytope")


def build_revolution(rng: np.random.Generator) -> CompoundObject:
    """Solid of revolution about +z: 2-5 stacked frustum slices (16 sides) through random
    radii, sometimes elliptic (y squashed to 0.5-1); 30 % carry a cap, a short narrower
    slice on top."""
    height = _longest(rng, 0.03, 0.24)
    r_max = min(height * rng.uniform(0.15, 0.7), 0.06)
    n = int(rng.integers(2, 6))
    radii = r_max * rng.uniform(0.3, 1.0, size=n + 1)
    cap = rng.random() < 0.3
    body_height = height * (rng.uniform(0.8, 0.93) if cap else 1.0)
    heights = rng.dirichlet(np.full(n, 2.0)) * body_height
    squash = 1.0 if rng.random() < 0.7 else float(rng.uniform(0.5, 1.0))
    prims, z = [], 0.0
    for i in range(n):
        prims.append(_frustum((0, 0, z + heights[i] / 2), radii[i], radii[i + 1], heights[i], "body", sides=16,
                              squash=squash))
        z += heights[i]
    if cap:
        rc, hc = radii[-1] * rng.uniform(0.4, 0.9), height - body_height
        prims.append(_frustum((0, 0, z + hc / 2 - 1e-4), rc, rc * rng.uniform(0.85, 1.0), hc + 2e-4, "cap",
                              sides=16, squash=squash))
    return _finish(prims, rng, "revolution")


def build_vessel(rng: np.random.Generator) -> CompoundObject:
    """Open vessel about +z (cup, bowl, pot): 8-10 wall panels (wall 2-6 mm) round a base
    disk; 40 % carry a loop handle of 3 capsules on the +x side."""
    handle = rng.random() < 0.4
    panels = 8 if handle else int(rng.integers(8, 11))
    r_top = _log_uniform(rng, 0.02, 0.1)
    height = r_top * rng.uniform(0.4, 2.6)
    r_bottom = r_top * rng.uniform(0.5, 1.1)
    wall = min(rng.uniform(0.002, 0.006), 0.25 * min(r_top, r_bottom))
    prims = _shell(r_bottom, r_top, height, wall, 0.0, "body", "base", panels=panels)
    if handle:
        t = rng.uniform(0.003, 0.006)
        z1, z2 = np.sort(rng.uniform(0.15, 0.9, size=2)) * height
        if z2 - z1 < 0.3 * height:
            z1, z2 = 0.2 * height, 0.85 * height
        r_at = lambda z: r_bottom + (r_top - r_bottom) * z / height  # outer wall radius at height z
        p1 = np.array([r_at(z1) - wall / 2, 0.0, z1])
        p2 = np.array([r_at(z2) - wall / 2, 0.0, z2])
        out = rng.uniform(0.015, 0.035)
        mid1 = np.array([max(p1[0], p2[0]) + out, 0.0, z1 + 0.15 * (z2 - z1)])
        mid2 = np.array([max(p1[0], p2[0]) + out, 0.0, z2 - 0.15 * (z2 - z1)])
        prims += [_capsule(p1, mid1, t, "handle"), _capsule(mid1, mid2, t, "handle"), _capsule(mid2, p2, t, "handle")]
    return _finish(prims, rng, "vessel", shell=True)


def build_ring(rng: np.random.Generator) -> CompoundObject:
    """Ring or tube about +z: an open annulus of 8-10 convex panels (rectangular section;
    flat washers to tubes), or a closed chain of 8-10 capsules round a circle or ellipse
    (round section: rings, tori, links)."""
    r = _log_uniform(rng, 0.012, 0.1)
    n = int(rng.integers(8, 11))
    if rng.random() < 0.5:
        wall = r * rng.uniform(0.08, 0.4)
        height = _log_uniform(rng, 0.003, min(0.2, 4 * r))
        prims = []
        dth = 2 * np.pi / n
        ry = rng.uniform(0.7, 1.0)
        for i in range(n):
            t = np.array([i * dth - 0.02, (i + 1) * dth + 0.02])
            pts = [[rr * np.cos(tt), ry * rr * np.sin(tt), z] for z in (0.0, height) for rr in (r, r - wall) for tt in t]
            prims.append(Primitive("convex", (), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), np.array(pts), part="body"))
        return _finish(prims, rng, "ring", shell=True)
    ry = r * rng.uniform(0.5, 1.0)
    tube = r * rng.uniform(0.08, 0.35)
    t = 2 * np.pi * np.arange(n + 1) / n
    pts = np.stack([r * np.cos(t), ry * np.sin(t), np.zeros(n + 1)], -1)
    prims = [_capsule(pts[i], pts[i + 1], tube, "body") for i in range(n)]
    return _finish(prims, rng, "ring")


def star_polygon(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """(n, 2) counter-clockwise polygon, star-shaped about the origin (every vertex sees it):
    jittered angles, radii in [0.3, 1] * radius (random, alternating star or near-regular)."""
    base = 2 * np.pi * np.arange(n) / n
    ang = np.sort(base + rng.uniform(-0.35, 0.35, size=n) * (2 * np.pi / n))
    style = rng.choice(["random", "star", "regular"], p=[0.5, 0.3, 0.2])
    if style == "random":
        rad = radius * rng.uniform(0.3, 1.0, size=n)
    elif style == "star":
        rad = radius * np.where(np.arange(n) % 2 == 0, 1.0, rng.uniform(0.35, 0.7)) * rng.uniform(0.9, 1.0, size=n)
    else:
        rad = radius * rng.uniform(0.9, 1.0, size=n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)


def _convex_ccw(poly: np.ndarray) -> bool:
    """Whether the closed polygon (k, 2) is convex and counter-clockwise (no reflex vertex)."""
    a = np.roll(poly, 1, 0) - poly
    b = np.roll(poly, -1, 0) - poly
    cross = b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0]  # > 0 at a left turn
    return bool(np.all(cross > 1e-12))


def fan_convex_pieces(poly: np.ndarray) -> list[np.ndarray]:
    """Split a polygon (n, 2), star-shaped about the origin and counter-clockwise, into
    convex pieces: the fan triangles (origin, v_i, v_i+1), consecutive ones merged while
    the merged polygon (origin, v_i, ..., v_j) stays convex.  The pieces tile the polygon."""
    n = len(poly)
    origin = np.zeros((1, 2))
    # start the sweep at a vertex where the chain must break, so the wrap-around needs no merge
    start = 0
    for i in range(n):
        if not _convex_ccw(np.concatenate([origin, poly[[(i - 1) % n, i, (i + 1) % n]]])):
            start = i
            break
    order = [(start + k) % n for k in range(n + 1)]
    pieces, chain = [], [order[0], order[1]]
    for k in order[2:]:
        trial = np.concatenate([origin, poly[chain + [k]]])
        if _convex_ccw(trial):
            chain.append(k)
        else:
            pieces.append(np.concatenate([origin, poly[chain]]))
            chain = [chain[-1], k]
    pieces.append(np.concatenate([origin, poly[chain]]))
    return pieces


def _prism(poly: np.ndarray, z0: float, z1: float, part: str) -> Primitive:
    v = np.concatenate([np.column_stack([poly, np.full(len(poly), z)]) for z in (z0, z1)])
    return Primitive("convex", (), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), v, part=part)


def build_extrusion(rng: np.random.Generator) -> CompoundObject:
    """Prism of a random star-shaped polygon (5-12 vertices) along +z, split into <= 12
    convex pieces (:func:`fan_convex_pieces`); 40 % are thin plates (2-8 mm)."""
    radius = _longest(rng, 0.025, 0.22) / 2
    thick = _log_uniform(rng, 0.002, 0.008) if rng.random() < 0.4 else _log_uniform(rng, 0.008, 0.08)
    while True:
        n = int(rng.integers(5, 13))
        poly = star_polygon(rng, n, radius)
        pieces = fan_convex_pieces(poly)
        if len(pieces) <= MAX_GEOMS:
            break
    return _finish([_prism(p, 0.0, thick, "body") for p in pieces], rng, "extrusion")


def build_holed_plate(rng: np.random.Generator) -> CompoundObject:
    """Plate with a through hole along +z (washer, nut, frame, tag): a convex outline of 4-10
    vertices and a convex hole at the same angles (0.25-0.75 of the outline's radius,
    optionally off-centre), one convex piece per outline edge; thickness 2 mm - 3 cm."""
    radius = _longest(rng, 0.02, 0.2) / 2
    thick = _log_uniform(rng, 0.002, 0.03)
    while True:
        n = int(rng.integers(4, 11))
        ang = 2 * np.pi * np.arange(n) / n + rng.uniform(0, 2 * np.pi)
        if rng.random() < 0.5:  # regular (nut, washer)
            rad_o = np.full(n, radius)
        else:
            rad_o = radius * rng.uniform(0.75, 1.0, size=n)
        outer = np.stack([rad_o * np.cos(ang), rad_o * np.sin(ang)], -1) * [1.0, rng.uniform(0.6, 1.0)]
        k = rng.uniform(0.25, 0.75)
        shift = rng.uniform(-0.15, 0.15, size=2) * radius * (1 - k)
        inner = outer * k + shift
        quads = [np.stack([outer[i], outer[(i + 1) % n], inner[(i + 1) % n], inner[i]]) for i in range(n)]
        if _convex_ccw(outer) and all(_convex_ccw(q[::-1]) or _convex_ccw(q) for q in quads):
            break
    return _finish([_prism(q, 0.0, thick, "body") for q in quads], rng, "holed_plate")


def blob_mesh(rng: np.random.Generator, resolution: int = 40):
    """A smooth random blob as a watertight trimesh (metres, centred on its bounding box, longest
    side log-uniform in 3-20 cm): a 0.3-0.6 level set of a sum of 2-6 Gaussians whose centres
    form a chain (each 1.5-3 widths from an earlier one), marched on a `resolution`^3
    grid (skimage), largest connected component."""
    import trimesh
    from skimage.measure import marching_cubes

    k = int(rng.integers(2, 7))
    sig = rng.uniform(0.12, 0.3, size=(k, 1)) * np.column_stack([np.ones(k), rng.uniform(0.5, 1.0, size=(k, 2))])
    centres = [np.zeros(3)]
    for i in range(1, k):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        centres.append(centres[int(rng.integers(i))] + d * rng.uniform(1.5, 3.0) * sig[i].mean())
    centres = np.array(centres)
    weights = rng.uniform(0.8, 1.5, size=k)
    lo, hi = centres.min(0) - 3 * sig.max(), centres.max(0) + 3 * sig.max()
    axes = [np.linspace(a, b, resolution) for a, b in zip(lo, hi)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    field = sum(w * np.exp(-0.5 * np.sum(((g - c) / s) ** 2, -1)) for w, c, s in zip(weights, centres, sig))
    level = rng.uniform(0.3, 0.6) * min(1.0, field.max())
    verts, faces, _, _ = marching_cubes(field, level, spacing=tuple(float(a[1] - a[0]) for a in axes))
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    if mesh.volume < 0:
        mesh.invert()
    size = _longest(rng, 0.03, 0.2)
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2)
    mesh.apply_scale(size / float(np.max(mesh.extents)))
    return mesh


def blob_material(rng: np.random.Generator) -> tuple[float, float]:
    """(density kg/m^3, friction) of a blob, drawn after its mesh."""
    return _log_uniform(rng, *SOLID_DENSITY), float(rng.uniform(*FRICTION))


# --------------------------------------------------------------------------- registry


@dataclasses.dataclass(frozen=True)
class FamilySpec:
    """A shape family: builder ``(rng) -> CompoundObject`` (None for mesh families, built
    through :func:`blob_mesh` and convex decomposition), the part labels its instances
    draw from, and whether it is mesh-based."""

    name: str
    build: Callable | None
    parts: tuple[str, ...]
    mesh_based: bool = False


FAMILIES: dict[str, FamilySpec] = {s.name: s for s in [
    FamilySpec("union", build_union, ("body", "handle", "head")),
    FamilySpec("superquadric", build_superquadric, ("body",)),
    FamilySpec("polytope", build_polytope, ("body",)),
    FamilySpec("revolution", build_revolution, ("body", "cap")),
    FamilySpec("vessel", build_vessel, ("base", "body", "handle")),
    FamilySpec("ring", build_ring, ("body",)),
    FamilySpec("extrusion", build_extrusion, ("body",)),
    FamilySpec("holed_plate", build_holed_plate, ("body",)),
    FamilySpec("blob", None, ("body",), mesh_based=True),
]}


def family_names() -> tuple[str, ...]:
    """Names of the shape families, in registry order."""
    return tuple(FAMILIES)


def family_rng(family: str, seed: int) -> np.random.Generator:
    """The generator of instance `seed` of `family`: seeded by (crc32(family), seed)."""
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return np.random.default_rng([zlib.crc32(family.encode()), int(seed)])


def make_family_object(family: str, seed: int, name: str | None = None) -> CompoundObject:
    """Instance `seed` of a primitive family (deterministic), named `name` (default
    'family_0000123'), category = the family.  Mesh families (blob) raise ValueError: they
    need convex decomposition, see :func:`hgd_jax.objects.world.make`."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    spec = FAMILIES[family]
    if spec.mesh_based:
        raise ValueError(f"family {family!r} is mesh-based: build it with hgd_jax.objects.world.make")
    obj = spec.build(family_rng(family, seed))
    return dataclasses.replace(obj, name=name or f"{family}_{int(seed):07d}", category=family)
