"""Procedural library of everyday objects with part labels, modelled on OakInk's categories.

Every object is a :class:`hgd_jax.shapes.CompoundObject` made of MJX-friendly primitives
(boxes, spheres, capsules, convex hulls of at most a few dozen vertices; round solids
are 12-20 sided prisms).  Sizes are random but realistic (metres), drawn from a
generator seeded by ``(category, seed)``, so ``make_object(c, s)`` is deterministic.
The object frame follows OakInk: the origin is the centre of the axis-aligned bounding
box.  Upright objects stand along +z; long tools lie along +x (handle towards -x).
Density defaults to 150 kg/m^3 (ACRONYM) for all objects (solid bodies: a mug or a
bottle is modelled as a solid, a bowl and a frying pan as thin-walled shells).
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Callable

import numpy as np

from hgd_jax.objects.geometry import object_bounds, quat_axis_angle, quat_multiply, quat_z_to
from hgd_jax.shapes import CompoundObject, Primitive

SPLITS = ("train", "val", "test")
# Instance seeds of the splits live in disjoint ranges, so no test instance can ever
# appear in training or validation, whatever the number of objects per category.
SPLIT_SEED_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SEED_RANGE = 1_000_000

_X = (1.0, 0.0, 0.0)
_Y = (0.0, 1.0, 0.0)
_Z = (0.0, 0.0, 1.0)
_Q_Z_TO_X = quat_z_to(_X)
_Q_Z_TO_Y = quat_z_to(_Y)


# --------------------------------------------------------------------------- building blocks


def _box(center, half, part, quat=(1.0, 0.0, 0.0, 0.0)) -> Primitive:
    return Primitive("box", tuple(float(h) for h in half), tuple(float(c) for c in center), tuple(quat), part=part)


def _sphere(center, r, part) -> Primitive:
    return Primitive("sphere", (float(r),), tuple(float(c) for c in center), part=part)


def _capsule(a, b, r, part) -> Primitive:
    """Capsule of radius r between the segment ends a and b (object frame)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return Primitive("capsule", (float(r), float(np.linalg.norm(b - a) / 2)), tuple((a + b) / 2),
                     quat_z_to(b - a), part=part)


def _ring(r, z, sides, phase=0.0, ry=None):
    t = phase + 2 * np.pi * np.arange(sides) / sides
    ry = r if ry is None else ry
    return np.stack([r * np.cos(t), ry * np.sin(t), np.full(sides, z)], -1)


def _frustum(center, r0, r1, h, part, axis=_Z, sides=20, squash=1.0) -> Primitive:
    """Convex prism (cylinder if r0 == r1, cone frustum otherwise) of height h along `axis`:
    radius r0 at the -axis end, r1 at the +axis end; `squash` scales the local y radius."""
    v = np.concatenate([_ring(r0, -h / 2, sides, ry=r0 * squash), _ring(r1, h / 2, sides, ry=r1 * squash)])
    return Primitive("convex", (), tuple(float(c) for c in center), quat_z_to(axis), v, part=part)


def _ellipsoid(center, radii, part, lat=4, lon=10) -> Primitive:
    """Convex hull of a latitude/longitude grid (lat * lon + 2 points) on an ellipsoid with semi-axes `radii`."""
    pts = [[0, 0, -radii[2]], [0, 0, radii[2]]]
    for row, phi in enumerate(np.linspace(-np.pi / 2, np.pi / 2, lat + 2)[1:-1]):
        for th in 2 * np.pi * (np.arange(lon) + 0.5 * (row % 2)) / lon:
            pts.append([radii[0] * np.cos(phi) * np.cos(th), radii[1] * np.cos(phi) * np.sin(th),
                        radii[2] * np.sin(phi)])
    return Primitive("convex", (), tuple(float(c) for c in center), (1.0, 0.0, 0.0, 0.0), np.array(pts), part=part)


def _slab(poly_xz, half_thickness, center, part, quat=(1.0, 0.0, 0.0, 0.0)) -> Primitive:
    """Flat convex plate: the polygon (k, 2) in the local x-z plane extruded +-half_thickness in y."""
    p = np.asarray(poly_xz, float)
    v = np.concatenate([np.stack([p[:, 0], np.full(len(p), s * half_thickness), p[:, 1]], -1) for s in (-1, 1)])
    return Primitive("convex", (), tuple(float(c) for c in center), tuple(quat), v, part=part)


def _arc(center, radius, thickness, a0, a1, n, part, plane=("x", "z")):
    """Chain of n capsules along a circular arc (angles in rad) in the given plane."""
    ax = {"x": 0, "y": 1, "z": 2}
    c = np.asarray(center, float)
    pts = []
    for t in np.linspace(a0, a1, n + 1):
        p = c.copy()
        p[ax[plane[0]]] += radius * np.cos(t)
        p[ax[plane[1]]] += radius * np.sin(t)
        pts.append(p)
    return [_capsule(pts[i], pts[i + 1], thickness, part) for i in range(n)]


def _shell(r_bottom, r_top, height, wall, z0, part, base_part, panels=12):
    """Open thin-walled shell of revolution (bowl, pan): `panels` convex wall panels plus a base disk."""
    prims = []
    dth = 2 * np.pi / panels
    for i in range(panels):
        t = np.array([i * dth - 0.02, (i + 1) * dth + 0.02])  # small overlap between panels
        pts = []
        for z, r in ((z0 + wall, r_bottom), (z0 + height, r_top)):
            for rr in (r, r - wall):
                for tt in t:
                    pts.append([rr * np.cos(tt), rr * np.sin(tt), z])
        prims.append(Primitive("convex", (), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), np.array(pts), part=part))
    prims.append(_frustum((0, 0, z0 + wall / 2), r_bottom, r_bottom, wall, base_part, sides=panels + 4))
    return prims


# --------------------------------------------------------------------------- categories


def _mug(u):
    r, h = u(0.032, 0.042), u(0.08, 0.105)
    hr, ht = u(0.022, 0.03), u(0.005, 0.007)
    return [_frustum((0, 0, 0), r * u(0.88, 1.0), r, h, "body"),
            *_arc((r - 0.004, 0, 0), hr, ht, -1.35, 1.35, 5, "handle")]


def _cup(u):
    r0, r1, h = u(0.022, 0.03), u(0.032, 0.042), u(0.08, 0.12)
    lt = u(0.006, 0.01)
    return [_frustum((0, 0, 0), r0, r1, h, "body"), _frustum((0, 0, h / 2 + lt / 2), r1 + 0.002, r1 * 0.9, lt, "lid")]


def _bottle(u):
    r, h = u(0.025, 0.038), u(0.12, 0.19)
    rn, hs, hn, hc = u(0.011, 0.015), u(0.02, 0.04), u(0.02, 0.035), u(0.015, 0.022)
    return [_frustum((0, 0, h / 2), r, r, h, "body"),
            _frustum((0, 0, h + hs / 2), r, rn, hs, "body"),
            _frustum((0, 0, h + hs + hn / 2), rn, rn, hn, "neck", sides=16),
            _frustum((0, 0, h + hs + hn + hc / 2), rn + 0.002, rn + 0.002, hc, "cap", sides=16)]


def _cylinder_bottle(u):
    r, h, hc = u(0.028, 0.04), u(0.14, 0.22), u(0.015, 0.025)
    rc = r * u(0.45, 0.7)
    return [_frustum((0, 0, h / 2), r, r, h, "body"), _frustum((0, 0, h + hc / 2), rc, rc, hc, "cap", sides=16)]


def _bowl(u):
    rt, h = u(0.06, 0.085), u(0.045, 0.075)
    return _shell(rt * u(0.45, 0.6), rt, h, u(0.004, 0.006), 0.0, "body", "base")


def _can(u):
    r, h = u(0.026, 0.034), u(0.09, 0.125)
    return [_frustum((0, 0, 0), r, r, h, "body"), _frustum((0, 0, h / 2 + 0.002), r * 0.96, r * 0.9, 0.004, "lid")]


def _knife(u):
    lh, lb = u(0.09, 0.12), u(0.1, 0.17)
    hy, hz = u(0.006, 0.009), u(0.009, 0.013)
    hb, t = u(0.018, 0.032), u(0.0011, 0.0015)
    top = hz
    blade = [(0, top), (0, top - hb), (lb * 0.75, top - hb * 0.7), (lb, top - 0.002), (lb * 0.9, top)]
    return [_box((-lh / 2, 0, 0), (lh / 2, hy, hz), "handle"), _slab(blade, t, (0, 0, 0), "blade")]


def _hammer(u):
    lh, hy, hz = u(0.24, 0.32), u(0.011, 0.015), u(0.008, 0.012)
    hx, hyy, hzz = u(0.014, 0.02), u(0.013, 0.017), u(0.045, 0.065)
    return [_box((0, 0, 0), (lh / 2, hy, hz), "handle"),
            _box((lh / 2 + hx * 0.6, 0, hzz * u(0.1, 0.35)), (hx, hyy, hzz), "head")]


def _screwdriver(u):
    rh, lh = u(0.012, 0.017), u(0.08, 0.11)
    rs, ls, lt = u(0.0028, 0.004), u(0.06, 0.14), u(0.008, 0.012)
    return [_frustum((lh / 2, 0, 0), rh, rh * 0.85, lh, "handle", axis=_X, sides=16),
            _capsule((lh, 0, 0), (lh + ls, 0, 0), rs, "shaft"),
            _box((lh + ls + rs + lt / 2, 0, 0), (lt / 2, rs * 1.2, rs * 0.35), "tip")]


def _wrench(u):
    l, hy, hz = u(0.12, 0.2), u(0.008, 0.012), u(0.003, 0.005)
    gap, jl, jw = u(0.01, 0.02), u(0.012, 0.018), u(0.006, 0.009)
    x0 = l / 2
    return [_box((0, 0, 0), (l / 2, hy, hz), "handle"),
            _box((x0 + jw / 2, 0, 0), (jw / 2, gap / 2 + jw, hz * 1.2), "head"),
            _box((x0 + jw + jl / 2, gap / 2 + jw / 2, 0), (jl / 2, jw / 2, hz * 1.2), "head"),
            _box((x0 + jw + jl / 2, -gap / 2 - jw / 2, 0), (jl / 2, jw / 2, hz * 1.2), "head")]


def _toothbrush(u):
    l, hy, hz = u(0.13, 0.16), u(0.005, 0.0065), u(0.0035, 0.0045)
    bl, bh = u(0.02, 0.028), u(0.008, 0.011)
    return [_box((0, 0, 0), (l / 2, hy, hz), "handle"),
            _box((l / 2 - bl / 2, 0, hz + bh / 2), (bl / 2, hy * 0.9, bh / 2), "head")]


def _pen(u):
    r, l = u(0.0045, 0.0065), u(0.11, 0.14)
    lc, lt = u(0.04, 0.055), u(0.012, 0.018)
    return [_frustum((0, 0, 0), r, r, l, "body", axis=_X, sides=12),
            _frustum((-l / 2 + lc / 2 - 0.003, 0, 0), r + 0.001, r + 0.001, lc, "cap", axis=_X, sides=12),
            _box((-l / 2 + lc / 2, 0, r + 0.0025), (lc * 0.35, 0.0015, 0.0012), "cap"),
            _frustum((l / 2 + lt / 2, 0, 0), r, 0.0008, lt, "tip", axis=_X, sides=12)]


def _fryingpan(u):
    rt, h, w = u(0.1, 0.13), u(0.03, 0.045), u(0.004, 0.006)
    lh, hy, hz = u(0.14, 0.19), u(0.011, 0.015), u(0.006, 0.009)
    prims = _shell(rt * 0.85, rt, h, w, 0.0, "body", "body")
    prims.append(_box((rt - 0.006 + lh / 2, 0, h * 0.8), (lh / 2, hy, hz), "handle",
                      quat_axis_angle(_Y, -0.12)))
    return prims


def _teapot(u):
    a = u(0.055, 0.075)
    c = a * u(0.7, 0.85)
    rl, lt = a * u(0.35, 0.5), u(0.008, 0.012)
    sr = u(0.008, 0.011)
    prims = [_ellipsoid((0, 0, 0), (a, a, c), "body"),
             _frustum((0, 0, c * 0.93 + lt / 2), rl, rl * 0.9, lt, "lid", sides=16),
             _sphere((0, 0, c * 0.93 + lt + 0.006), u(0.007, 0.01), "lid"),
             _capsule((a * 0.75, 0, 0), (a + u(0.04, 0.06), 0, c * u(0.6, 0.9)), sr, "spout")]
    prims += _arc((-a + 0.006, 0, 0.005), u(0.03, 0.04), u(0.006, 0.008), np.pi / 2 + 0.2, 3 * np.pi / 2 - 0.2, 5,
                  "handle")
    return prims


def _flashlight(u):
    r, l = u(0.012, 0.019), u(0.1, 0.17)
    rh, lh = r * u(1.3, 1.7), u(0.03, 0.05)
    return [_frustum((0, 0, 0), r, r, l, "body", axis=_X, sides=16),
            _frustum((l / 2 + lh / 2, 0, 0), r, rh, lh, "head", axis=_X, sides=16),
            _box((0, 0, r), (0.008, 0.004, 0.003), "switch")]


def _scissors(u):
    lb, ang = u(0.075, 0.1), u(0.05, 0.12)
    t = u(0.001, 0.0016)
    blade = [(0, -0.006), (0, 0.006), (lb, 0.0015), (lb, -0.0005)]
    rot = quat_axis_angle(_X, np.pi / 2)  # blades lie in the object's x-y plane
    prims = [_slab(blade, t, (0, 0, s * t), "blade", quat_multiply(quat_axis_angle(_Z, s * ang), rot))
             for s in (-1, 1)]
    rr, rt = u(0.012, 0.016), u(0.0025, 0.0035)
    for s in (-1, 1):
        centre = (-rr - 0.01, s * (rr + 0.002), 0)
        prims += _arc(centre, rr, rt, 0, 2 * np.pi, 5, "handle", plane=("x", "y"))
        prims.append(_capsule((-0.012, s * 0.004, 0), (0.002, s * 0.001, 0), rt, "handle"))
    return prims


def _wineglass(u):
    r0, r1, hb = u(0.02, 0.026), u(0.03, 0.04), u(0.06, 0.09)
    rs, ls = u(0.003, 0.0045), u(0.05, 0.08)
    rb = u(0.028, 0.036)
    return [_frustum((0, 0, 0.003), rb, rb * 0.9, 0.006, "base"),
            _capsule((0, 0, 0.006), (0, 0, 0.006 + ls), rs, "stem"),
            _frustum((0, 0, 0.006 + ls + hb / 2), r0, r1, hb, "bowl"),
            _frustum((0, 0, 0.006 + ls - 0.004), rs * 1.5, r0, 0.012, "bowl", sides=16)]


def _phone(u):
    hx, hy, hz = u(0.033, 0.039), u(0.068, 0.08), u(0.0035, 0.0048)
    return [_box((0, 0, 0), (hx, hy, hz), "body"), _box((0, 0, hz + 0.0004), (hx - 0.002, hy - 0.004, 0.0004), "screen")]


def _stapler(u):
    l, w, tb = u(0.12, 0.16), u(0.018, 0.024), u(0.005, 0.008)
    th, ang = u(0.009, 0.013), u(0.03, 0.08)
    return [_box((0, 0, tb), (l / 2, w, tb), "base"),
            _box((-l / 2 + 0.012, 0, 2 * tb + 0.012), (0.012, w * 0.8, 0.012), "base"),
            _box((0.0, 0, 2 * tb + 0.012 + th + l / 2 * np.sin(ang) * 0.5), (l / 2, w * 0.9, th), "head",
                 quat_axis_angle(_Y, ang))]


def _trigger_sprayer(u):
    r, h = u(0.03, 0.04), u(0.12, 0.18)
    rn, hn = u(0.013, 0.016), u(0.02, 0.03)
    hx, hz = u(0.025, 0.035), u(0.018, 0.024)
    z1 = h + hn
    return [_frustum((0, 0, h / 2), r, r, h, "body", squash=u(0.6, 0.9)),
            _frustum((0, 0, h + hn / 2), rn, rn, hn, "body", sides=16),
            _box((hx * 0.5, 0, z1 + hz), (hx, 0.012, hz), "head"),
            _box((hx * 1.5 + 0.006, 0, z1 + hz * 1.4), (0.006, 0.006, 0.006), "nozzle"),
            _box((hx * 1.2, 0, z1 - 0.012), (0.004, 0.007, u(0.014, 0.02)), "trigger", quat_axis_angle(_Y, 0.3))]


def _lotion_pump(u):
    r, h = u(0.028, 0.038), u(0.1, 0.16)
    rn, hn = u(0.009, 0.012), u(0.025, 0.04)
    return [_frustum((0, 0, h / 2), r, r, h, "body"),
            _frustum((0, 0, h + hn / 2), rn, rn, hn, "pump", sides=16),
            _box((0, 0, h + hn + 0.008), (0.014, 0.012, 0.008), "pump"),
            _capsule((0.01, 0, h + hn + 0.01), (0.01 + u(0.02, 0.03), 0, h + hn + 0.01), 0.0035, "pump")]


def _power_drill(u):
    lb, rb = u(0.14, 0.19), u(0.025, 0.032)
    lc, rc = u(0.03, 0.045), u(0.012, 0.016)
    lg, gy, gx = u(0.1, 0.13), u(0.014, 0.018), u(0.018, 0.024)
    return [_frustum((0, 0, 0), rb, rb, lb, "body", axis=_X, sides=16),
            _frustum((lb / 2 + lc / 2, 0, 0), rc, rc * 0.8, lc, "chuck", axis=_X, sides=16),
            _box((-lb * 0.2, 0, -rb - lg / 2 + 0.006), (gx, gy, lg / 2), "handle", quat_axis_angle(_Y, 0.2)),
            _box((-lb * 0.2 - lg / 2 * np.sin(0.2), 0, -rb - lg - 0.006), (0.045, 0.032, 0.018), "battery")]


def _apple(u):
    a = u(0.033, 0.045)
    return [_ellipsoid((0, 0, 0), (a, a, a * u(0.85, 0.95)), "body"),
            _capsule((0, 0, a * 0.8), (0.002, 0, a * 0.8 + u(0.012, 0.018)), 0.0018, "stem")]


def _banana(u):
    r, rad, span = u(0.016, 0.02), u(0.1, 0.14), u(0.9, 1.3)
    prims = _arc((0, 0, rad), rad, r, -np.pi / 2 - span / 2, -np.pi / 2 + span / 2, 5, "body")
    end = np.array([rad * np.cos(-np.pi / 2 + span / 2), 0, rad + rad * np.sin(-np.pi / 2 + span / 2)])
    prims.append(_capsule(end, end + np.array([0.012, 0, 0.016]), 0.005, "stem"))
    return prims


def _lightbulb(u):
    rb, rs, hs = u(0.027, 0.034), u(0.012, 0.0135), u(0.022, 0.028)
    return [_ellipsoid((0, 0, hs + 0.012 + rb * 0.9), (rb, rb, rb * 1.1), "bulb"),
            _frustum((0, 0, hs + 0.01), rs, rb * 0.7, 0.02, "bulb", sides=16),
            _frustum((0, 0, hs / 2), rs * 0.8, rs, hs, "base", sides=16)]


def _mouse(u):
    a, b, c = u(0.05, 0.062), u(0.027, 0.033), u(0.016, 0.021)
    return [_ellipsoid((0, 0, 0), (a, b, c), "body"),
            _capsule((a * 0.45, 0, c * 0.85), (a * 0.62, 0, c * 0.75), 0.004, "wheel")]


def _binoculars(u):
    r, l, sep = u(0.019, 0.025), u(0.1, 0.14), u(0.06, 0.075)
    return [_frustum((0, s * sep / 2, 0), r, r * 1.15, l, "barrel", axis=_X, sides=16) for s in (-1, 1)] + \
        [_box((-l * 0.1, 0, 0), (l * 0.2, sep / 2 - r * 0.5, r * 0.5), "bridge")]


def _cameras(u):
    hx, hy, hz = u(0.05, 0.065), u(0.018, 0.024), u(0.032, 0.042)
    rl, ll = u(0.02, 0.03), u(0.02, 0.05)
    return [_box((0, 0, 0), (hx, hy, hz), "body"),
            _frustum((0, hy + ll / 2, 0), rl, rl, ll, "lens", axis=_Y, sides=16),
            _box((-hx + 0.012, hy + 0.008, 0), (0.012, 0.008, hz * 0.9), "grip")]


def _donut(u):
    rr, rt = u(0.032, 0.042), u(0.014, 0.019)
    return _arc((0, 0, 0), rr, rt, 0, 2 * np.pi, 8, "body", plane=("x", "y"))


def _gamecontroller(u):
    hx, hy, hz = u(0.05, 0.065), u(0.025, 0.032), u(0.011, 0.015)
    gr = u(0.014, 0.018)
    prims = [_box((0, 0, 0), (hx, hy, hz), "body")]
    for s in (-1, 1):
        prims.append(_capsule((s * hx * 0.75, -hy * 0.3, 0), (s * (hx + 0.01), -hy - 0.03, 0), gr, "grip"))
    return prims


def _squeezable(u):
    r, h, hc = u(0.022, 0.03), u(0.1, 0.16), u(0.015, 0.022)
    sq = u(0.45, 0.65)
    return [_frustum((0, 0, hc + h / 2), r, r * 1.1, h, "body", squash=sq),
            _frustum((0, 0, hc / 2), r * sq * 0.9, r * sq * 0.9, hc, "cap", sides=16)]


def _pincer(u):
    l, t = u(0.1, 0.14), u(0.003, 0.005)
    ang = u(0.08, 0.16)
    prims = []
    for s in (-1, 1):
        rot = quat_axis_angle(_Z, s * ang)
        d = np.array([np.cos(s * ang), np.sin(s * ang), 0.0])
        prims.append(_box(d * l * 0.3, (l * 0.3, 0.005, t), "handle", rot))
        prims.append(_box(d * l * 0.6 + d * l * 0.15, (l * 0.15, 0.0035, t), "jaw", rot))
    prims.append(_box((0, 0, 0), (0.01, 0.006, t * 1.2), "handle"))
    return prims


@dataclasses.dataclass(frozen=True)
class CategorySpec:
    """A procedural category: its builder (rng-uniform -> primitives) and its part labels."""

    name: str
    build: Callable
    parts: tuple[str, ...]


def _spec(name, fn, *parts):
    return CategorySpec(name, fn, tuple(sorted(parts)))


CATEGORIES: dict[str, CategorySpec] = {s.name: s for s in [
    _spec("apple", _apple, "body", "stem"),
    _spec("banana", _banana, "body", "stem"),
    _spec("binoculars", _binoculars, "barrel", "bridge"),
    _spec("bottle", _bottle, "body", "neck", "cap"),
    _spec("bowl", _bowl, "body", "base"),
    _spec("cameras", _cameras, "body", "lens", "grip"),
    _spec("can", _can, "body", "lid"),
    _spec("cup", _cup, "body", "lid"),
    _spec("cylinder_bottle", _cylinder_bottle, "body", "cap"),
    _spec("donut", _donut, "body"),
    _spec("flashlight", _flashlight, "body", "head", "switch"),
    _spec("fryingpan", _fryingpan, "body", "handle"),
    _spec("gamecontroller", _gamecontroller, "body", "grip"),
    _spec("hammer", _hammer, "handle", "head"),
    _spec("knife", _knife, "handle", "blade"),
    _spec("lightbulb", _lightbulb, "bulb", "base"),
    _spec("lotion_pump", _lotion_pump, "body", "pump"),
    _spec("mouse", _mouse, "body", "wheel"),
    _spec("mug", _mug, "body", "handle"),
    _spec("pen", _pen, "body", "cap", "tip"),
    _spec("phone", _phone, "body", "screen"),
    _spec("pincer", _pincer, "handle", "jaw"),
    _spec("power_drill", _power_drill, "body", "chuck", "handle", "battery"),
    _spec("scissors", _scissors, "blade", "handle"),
    _spec("screwdriver", _screwdriver, "handle", "shaft", "tip"),
    _spec("squeezable", _squeezable, "body", "cap"),
    _spec("stapler", _stapler, "base", "head"),
    _spec("teapot", _teapot, "body", "lid", "spout", "handle"),
    _spec("toothbrush", _toothbrush, "handle", "head"),
    _spec("trigger_sprayer", _trigger_sprayer, "body", "head", "nozzle", "trigger"),
    _spec("wineglass", _wineglass, "base", "stem", "bowl"),
    _spec("wrench", _wrench, "handle", "head"),
]}


def categories() -> tuple[str, ...]:
    """Names of all procedural categories (OakInk names), sorted."""
    return tuple(sorted(CATEGORIES))


def category_parts(category: str) -> tuple[str, ...]:
    """Sorted part labels every instance of `category` carries."""
    return _get(category).parts


def _get(category: str) -> CategorySpec:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; known: {', '.join(categories())}")
    return CATEGORIES[category]


def _rng(category: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(category.encode()), int(seed)])


def centre_primitives(prims, centre) -> tuple[Primitive, ...]:
    """Shift primitives by -centre (3,) (object frame, metres)."""
    c = np.asarray(centre, float)
    return tuple(dataclasses.replace(p, pos=tuple(float(v) for v in np.asarray(p.pos) - c)) for p in prims)


def object_name(category: str, seed: int) -> str:
    """Unique instance name, e.g. 'mug_0000003'."""
    return f"{category}_{int(seed):07d}"


def make_object(category: str, seed: int) -> CompoundObject:
    """Build instance `seed` of `category`: a CompoundObject centred on its bounding-box centre.

    Deterministic: the same (category, seed) always gives the identical object.
    Sizes in metres; density 150 kg/m^3, friction 1.0 (ACRONYM's values).
    """
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    spec = _get(category)
    rng = _rng(category, seed)
    prims = tuple(spec.build(lambda lo, hi: float(rng.uniform(lo, hi))))
    tmp = CompoundObject(object_name(category, seed), category, prims)
    b = object_bounds(tmp)
    return dataclasses.replace(tmp, primitives=centre_primitives(prims, (b[0] + b[1]) / 2))


def object_split(split: str, per_category: int = 8, cats=None) -> list[tuple[str, int]]:
    """The first `per_category` instances of every category in `split`, as (category, seed).

    Splits are by instance: train seeds are 0.., validation 1_000_000.., test 2_000_000..,
    so the three never share an instance.  `cats`: subset of categories (default all).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not 0 <= per_category <= SPLIT_SEED_RANGE:
        raise ValueError(f"per_category must be in [0, {SPLIT_SEED_RANGE}], got {per_category}")
    cats = categories() if cats is None else tuple(cats)
    for c in cats:
        _get(c)
    off = SPLIT_SEED_OFFSET[split]
    return [(c, off + i) for c in cats for i in range(per_category)]


def split_of(seed: int) -> str:
    """Which split an instance seed belongs to."""
    i = int(seed) // SPLIT_SEED_RANGE
    if not 0 <= i < len(SPLITS):
        raise ValueError(f"seed {seed} is outside every split's range")
    return SPLITS[i]
