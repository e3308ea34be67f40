"""Batched queries of an :class:`hgd_jax.objects.geometry.ObjectSDF`: inside tests and depths,
bit for bit ObjectSDF's own numbers, with less NumPy work per point.

Object frame, metres; signed distances are negative inside.  :class:`BatchedSDF` answers

- ``depth(x)`` (N,): ``sdf(x)`` wherever ``sdf(x) < 0``; some value >= 0 elsewhere;
- ``inside(x)`` (N,) bool: ``sdf(x) < 0``.

Both give exactly what ``ObjectSDF`` gives (same per-primitive arithmetic, so the same bits),
by two routes:

- small batches (fewer than ``SMALL`` points): the primitives of each kind are evaluated
  together (stacked arrays, convex hulls' planes padded to the largest count), a handful of
  NumPy calls whatever the primitive count;
- large batches: a primitive is evaluated only at the points inside its axis-aligned bounds
  (grown by ``slack`` metres: a point outside them has a positive distance to it), and a
  convex hull first at up to 14 of its face planes (those facing the axis and diagonal
  directions): a point outside one of them is outside the hull, whatever the other planes
  say.  ``inside`` also skips points already found inside.

One-row matrix products take another BLAS route than products of two or more rows (their last
bits differ), so every product here has at least two rows (one row is doubled).  A caller that
mirrors a one-row ``ObjectSDF`` call passes ``single=True`` and gets that call itself.
"""
from __future__ import annotations

import numpy as np

from hgd_jax.objects.geometry import ObjectSDF, primitive_bounds, primitive_points

SMALL = 128  # points: below this the stacked route, from it the culled one
# Largest matrix product (rows x inner x columns) of one call: OpenBLAS runs larger ones on
# threads, which costs more than it gains on a shared or fully used machine.
GEMM_BUDGET = 1 << 17
_DIRECTIONS = np.concatenate([np.eye(3), -np.eye(3),
                              np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
                              / np.sqrt(3.0)])  # (14, 3) axis and diagonal directions


def two_rows(f, a: np.ndarray) -> np.ndarray:
    """f(a), computed on at least two rows (a single row is doubled, its result taken once)."""
    if len(a) == 1:
        return f(np.concatenate([a, a]))[:1]
    return f(a)


def blocked(f, a: np.ndarray, width: int) -> np.ndarray:
    """f(a) of a row-wise f, computed on blocks of rows: at least two each, and at most
    ``GEMM_BUDGET / (3 width)`` where possible (f multiplies its rows by a 3 x width matrix)."""
    rows = max(2, GEMM_BUDGET // (3 * max(1, width)))
    if len(a) <= rows:
        return two_rows(f, a)
    cuts = list(range(rows, len(a), rows))
    if len(a) - cuts[-1] == 1:
        cuts.pop()
    return np.concatenate([f(part) for part in np.split(a, cuts)])


def _planes_max(q: np.ndarray, eq: np.ndarray) -> np.ndarray:
    """ObjectSDF's convex distance of local points q (N, 3) to the planes eq (F, 4)."""
    return (q @ eq[:, :3].T + eq[:, 3]).max(-1)


class BatchedSDF:
    """Inside tests and depths of one object, equal to ``sdf``'s (see the module docstring).

    sdf: the object's ObjectSDF.  slack: metres added to each primitive's bounds before culling.
    centre (3,), radius: a ball holding the object (object frame, metres).
    """

    def __init__(self, sdf: ObjectSDF, slack: float = 1e-7):
        self.sdf = sdf
        prims = sdf.obj.primitives
        bounds = np.stack([primitive_bounds(p) for p in prims])  # (P, 2, 3)
        self.lo, self.hi = bounds[:, 0] - slack, bounds[:, 1] + slack
        # a ball around the object: every point inside lies within `radius` of `centre`
        self.centre = sdf.bounds.mean(0)
        self.radius = max(float(np.linalg.norm(primitive_points(p) - self.centre, axis=-1).max())
                          + (p.size[0] if p.kind in ("sphere", "capsule") else 0.0) for p in prims)
        # culled route: primitives by decreasing bounds volume (inside() stops at the first hit)
        self.order = np.argsort(-np.prod(bounds[:, 1] - bounds[:, 0], -1), kind="stable")
        self.first = []
        for eq in sdf.planes:
            if eq is None or len(eq) <= len(_DIRECTIONS) + 4:
                self.first.append(None)
            else:
                pick = np.unique((eq[:, :3] @ _DIRECTIONS.T).argmax(0))
                self.first.append(np.ascontiguousarray(eq[pick]))
        self.width = [3 if eq is None else max(3, len(eq)) for eq in sdf.planes]  # columns of its products
        # stacked route: primitive indices per kind, their frames, sizes and padded planes
        kinds = np.array(sdf.kinds)
        self.groups = {k: np.flatnonzero(kinds == k) for k in ("convex", "box", "sphere", "capsule")}
        self.groups = {k: g for k, g in self.groups.items() if len(g)}
        if "convex" in self.groups:
            g = self.groups["convex"]
            width = max(len(sdf.planes[i]) for i in g)
            self.normals_t = np.zeros((len(g), 3, width))  # (G, 3, F) plane normals as columns
            self.offsets = np.full((len(g), 1, width), -np.inf)  # padding planes never give the max
            for j, i in enumerate(g):
                eq = sdf.planes[i]
                self.normals_t[j, :, :len(eq)] = eq[:, :3].T
                self.offsets[j, 0, :len(eq)] = eq[:, 3]
        self.sizes = {k: np.stack([sdf.sizes[i] for i in g]) for k, g in self.groups.items() if k != "convex"}

    # ------------------------------------------------------------------ public queries

    def depth(self, x, single: bool = False) -> np.ndarray:
        """(N,) ``sdf(x)`` where negative, a value >= 0 elsewhere, for points x (N, 3).
        single: x is the one row of a one-row ObjectSDF call (that call is made)."""
        x = np.asarray(x, float).reshape(-1, 3)
        if single:
            return self.sdf(x)
        if len(x) < SMALL:
            return two_rows(self._stacked, x) if len(x) else np.zeros(0)
        return self._culled(x)

    def inside(self, x, single: bool = False) -> np.ndarray:
        """(N,) bool ``sdf(x) < 0`` for points x (N, 3); single as in :meth:`depth`."""
        x = np.asarray(x, float).reshape(-1, 3)
        if single:
            return self.sdf(x) < 0
        if len(x) < SMALL:
            return self.depth(x) < 0
        return self._culled(x, stop_inside=True) < 0

    def per_primitive(self, x, single: bool = False) -> np.ndarray:
        """(N, P) ``sdf.per_primitive(x)``; single as in :meth:`depth`."""
        x = np.asarray(x, float).reshape(-1, 3)
        return self.sdf.per_primitive(x) if single else blocked(self.sdf.per_primitive, x, max(self.width))

    def values(self, x, single: bool = False) -> np.ndarray:
        """(N,) ``sdf(x)``, negative or not; single as in :meth:`depth`."""
        x = np.asarray(x, float).reshape(-1, 3)
        if single:
            return self.sdf(x)
        return two_rows(self._stacked, x) if len(x) < SMALL else blocked(self.sdf, x, max(self.width))

    def normal(self, x, h: float = 1e-5, single: bool = False) -> np.ndarray:
        """(N, 3) ``sdf.normal(x, h)``: unit gradient by central differences; single as in :meth:`depth`."""
        x = np.asarray(x, float).reshape(-1, 3)
        if single:
            return self.sdf.normal(x, h)
        g = np.stack([self.values(x + h * e) - self.values(x - h * e) for e in np.eye(3)], -1)
        return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)

    # ------------------------------------------------------------------ routes

    def _stacked(self, x: np.ndarray) -> np.ndarray:
        """ObjectSDF's union distance of x (N >= 2, 3), one stacked evaluation per kind."""
        sdf, parts = self.sdf, []
        for kind, g in self.groups.items():
            q = np.matmul(x[None] - sdf.pos[g][:, None], sdf.rots[g])  # (G, N, 3) local points
            if kind == "convex":
                parts.append((np.matmul(q, self.normals_t) + self.offsets).max(-1))
            elif kind == "box":
                d = np.abs(q) - self.sizes[kind][:, None]
                parts.append(np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0))
            elif kind == "sphere":
                parts.append(np.linalg.norm(q, axis=-1) - self.sizes[kind][:, :1])
            else:  # capsule
                s = self.sizes[kind]
                z = np.clip(q[..., 2], -s[:, 1:2], s[:, 1:2])
                parts.append(np.linalg.norm(q - np.stack([0 * z, 0 * z, z], -1), axis=-1) - s[:, :1])
        return np.concatenate(parts).min(0)

    def _culled(self, x: np.ndarray, stop_inside: bool = False) -> np.ndarray:
        """(N,) min over the primitives that may contain each point of their distance (inf
        where none may); with stop_inside, a point found inside one is not tested further."""
        sdf = self.sdf
        member = np.ones((len(self.lo), len(x)), bool)  # (P, N): point within the primitive's bounds
        for j in range(3):
            member &= (x[:, j] > self.lo[:, j, None]) & (x[:, j] < self.hi[:, j, None])
        out = np.full(len(x), np.inf)
        for i in self.order:
            rows = np.flatnonzero(member[i] & (out >= 0)) if stop_inside else np.flatnonzero(member[i])
            if not len(rows):
                continue
            if self.first[i] is not None:
                q = blocked(lambda a: sdf._local(a, i), x[rows], 3)
                keep = blocked(lambda a: _planes_max(a, self.first[i]), q, len(self.first[i])) < 0
                rows, q = rows[keep], q[keep]
                if not len(rows):
                    continue
                v = blocked(lambda a: _planes_max(a, sdf.planes[i]), q, len(sdf.planes[i]))
            else:
                v = blocked(lambda a: sdf.primitive(a, i), x[rows], self.width[i])
            out[rows] = np.minimum(out[rows], v)
        return out
