"""Point clouds with normals and part labels, sampled from an object's outer surface.

Points and normals are in the object frame (metres, unit outward normals).  For a
:class:`CompoundObject` only the exposed surface is sampled (points of one primitive
that lie inside another are rejected); sphere and capsule samples are projected onto
their exact surfaces, so every point lies on the surface the simulator sees.  Partial
(single-view) clouds keep the points with a free line of sight to a pinhole camera,
found by sphere tracing the object's signed distance.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from hgd_jax.objects.geometry import ObjectSDF, primitive_mesh
from hgd_jax.shapes import CompoundObject

DEFAULT_POINTS = 1024


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """points (N, 3) float32 and normals (N, 3) float32, object frame, metres;
    parts (N,) int32 indices into part_names; camera (3,) for partial clouds, else None."""

    points: np.ndarray
    normals: np.ndarray
    parts: np.ndarray
    part_names: tuple[str, ...]
    camera: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    @property
    def labels(self) -> list[str]:
        """Per-point part names."""
        return [self.part_names[i] for i in self.parts]


def _as_rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _sample_faces(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """`count` points uniform on the mesh's surface (area-weighted faces, uniform in each
    triangle: :func:`trimesh.sample.sample_surface` drawing from `rng`) -> (points (count, 3),
    face index (count,))."""
    if not mesh.area > 0:
        raise ValueError("mesh has zero surface area")
    pts, f = trimesh.sample.sample_surface(mesh, count, seed=rng)
    return np.asarray(pts, float), np.asarray(f)


class _Surface:
    """Cached per-primitive meshes + SDF of one object, for repeated sampling."""

    def __init__(self, obj: CompoundObject):
        self.obj = obj
        self.sdf = ObjectSDF(obj)
        self.meshes = [primitive_mesh(p) for p in obj.primitives]
        self.areas = np.array([m.area for m in self.meshes])

    def sample(self, count: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """About `count` exposed surface points: (points, normals, primitive index)."""
        n_prim = rng.multinomial(count, self.areas / self.areas.sum())
        pts, nrm, idx = [], [], []
        for i, (m, k) in enumerate(zip(self.meshes, n_prim)):
            if k == 0:
                continue
            p, f = _sample_faces(m, int(k), rng)
            n = np.asarray(m.face_normals)[f]
            if self.sdf.kinds[i] in ("sphere", "capsule"):
                p = self.sdf.project(p, i)
                n = _prim_normal(self.sdf, p, i)
            others = [j for j in range(len(self.meshes)) if j != i]
            if others:
                d = np.stack([self.sdf.primitive(p, j) for j in others], -1).min(-1)
                keep = d > 1e-6
                p, n = p[keep], n[keep]
            pts.append(p)
            nrm.append(n)
            idx.append(np.full(len(p), i))
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)
        return np.concatenate(pts), np.concatenate(nrm), np.concatenate(idx)


def _prim_normal(sdf: ObjectSDF, p, i, h=1e-6):
    g = np.stack([sdf.primitive(p + h * e, i) - sdf.primitive(p - h * e, i) for e in np.eye(3)], -1)
    return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)


def _finish(obj_parts, sdf, pts, nrm, idx, n, rng, camera=None, replace_ok=False) -> PointCloud:
    if len(pts) == 0:
        raise ValueError("empty point cloud: no surface point survived sampling")
    if len(pts) >= n:
        sel = rng.choice(len(pts), n, replace=False)
    elif replace_ok:
        sel = np.concatenate([rng.permutation(len(pts)), rng.choice(len(pts), n - len(pts))])
    else:
        raise ValueError(f"only {len(pts)} surface points for {n} requested")
    parts = sdf.part_of_primitive[idx[sel]].astype(np.int32)
    return PointCloud(pts[sel].astype(np.float32), nrm[sel].astype(np.float32), parts, obj_parts,
                      None if camera is None else np.asarray(camera, np.float32))


def sample_surface(obj: CompoundObject, n: int = DEFAULT_POINTS, seed=0) -> PointCloud:
    """Full cloud: n points uniform on the exposed surface of `obj`, with normals and part labels."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = _as_rng(seed)
    surf = _Surface(obj)
    pts, nrm, idx = surf.sample(int(n * 1.6) + 16, rng)
    for _ in range(8):
        if len(pts) >= n:
            break
        p2, n2, i2 = surf.sample(2 * n, rng)
        pts, nrm, idx = np.concatenate([pts, p2]), np.concatenate([nrm, n2]), np.concatenate([idx, i2])
    return _finish(obj.parts, surf.sdf, pts, nrm, idx, n, rng)


def random_camera(seed=0, distance: float = 0.6, min_elevation: float = -0.3) -> np.ndarray:
    """Camera position (3,) on a sphere of `distance` metres around the origin, looking at it;
    elevation sin >= min_elevation (so the camera is mostly above the object)."""
    rng = _as_rng(seed)
    while True:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if d[2] >= min_elevation:
            return distance * d


def visible(sdf: ObjectSDF, points: np.ndarray, normals: np.ndarray, camera, max_iters: int = 2000,
            min_step: float = 2e-4) -> np.ndarray:
    """(N,) bool: the segment from each surface point to the camera misses the object.

    Points facing away from the camera are invisible.  Sphere tracing with steps of the
    (lower-bound) signed distance, at least `min_step` metres, so only features thinner
    than `min_step` could be missed.  A ray stops once it leaves the object's bounds
    (``sdf.bounds``, when the SDF has them): nothing beyond can block it, and most of the
    steps towards a camera 0.6 m away are spent out there.
    """
    cam = np.asarray(camera, float)
    p = np.asarray(points, float)
    to_cam = cam - p
    dist = np.linalg.norm(to_cam, axis=-1)
    d = to_cam / np.maximum(dist[:, None], 1e-12)
    bounds = getattr(sdf, "bounds", None)
    if bounds is not None:  # slab test: where each ray leaves the (slightly padded) bounding box
        b = np.asarray(bounds, float)
        lo, hi = b[0] - 1e-4, b[1] + 1e-4
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - p) / d, (hi - p) / d
        t_far = np.where(d != 0, np.maximum(t1, t2), np.inf).min(-1)
        dist = np.minimum(dist, np.maximum(t_far, 0.0))
    vis = np.einsum("ij,ij->i", np.asarray(normals, float), d) > 1e-3
    active = np.nonzero(vis)[0]
    t = np.full(len(p), 1e-5)
    for _ in range(max_iters):
        if len(active) == 0:
            break
        x = p[active] + t[active, None] * d[active]
        s = sdf(x)
        hit = s < 0
        vis[active[hit]] = False
        t[active] += np.maximum(s, min_step)
        done = hit | (t[active] >= dist[active])
        active = active[~done]
    return vis


def sample_partial(obj: CompoundObject, n: int = DEFAULT_POINTS, camera=None, seed=0,
                   oversample: int = 4) -> PointCloud:
    """Single-view cloud: n points of the surface visible from `camera` (3,) (object frame,
    metres; default :func:`random_camera` from the seed).  Resampled with replacement if
    fewer than n visible points are found; ValueError if none is visible."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = _as_rng(seed)
    cam = random_camera(rng) if camera is None else np.asarray(camera, float)
    if np.linalg.norm(cam) <= 1e-6 or ObjectSDF(obj)(cam[None])[0] <= 0:
        raise ValueError("camera must be outside the object")
    surf = _Surface(obj)
    pts, nrm, idx = [], [], []
    total = 0
    for _ in range(4):
        p, nm, i = surf.sample(oversample * n, rng)
        keep = visible(surf.sdf, p, nm, cam)
        pts.append(p[keep])
        nrm.append(nm[keep])
        idx.append(i[keep])
        total += int(keep.sum())
        if total >= n:
            break
    return _finish(obj.parts, surf.sdf, np.concatenate(pts), np.concatenate(nrm), np.concatenate(idx), n, rng,
                   camera=cam, replace_ok=True)


def sample_mesh_surface(mesh: trimesh.Trimesh, n: int = DEFAULT_POINTS, seed=0, face_parts=None,
                        part_names=("body",)) -> PointCloud:
    """Cloud of n points on a triangle mesh (e.g. a user or ACRONYM mesh), with face normals.

    face_parts: optional (F,) int part index per face (default: mesh.metadata['face_parts']
    or all 0); part_names: names for those indices.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if mesh is None or len(mesh.faces) == 0:
        raise ValueError("empty mesh: no faces to sample")
    rng = _as_rng(seed)
    if face_parts is None and "face_parts" in mesh.metadata:
        face_parts = mesh.metadata["face_parts"]
        part_names = tuple(mesh.metadata.get("part_names", part_names))
    pts, f = _sample_faces(mesh, n, rng)
    parts = np.zeros(n, np.int32) if face_parts is None else np.asarray(face_parts, np.int32)[f]
    return PointCloud(pts.astype(np.float32), np.asarray(mesh.face_normals, np.float32)[f], parts,
                      tuple(part_names))
