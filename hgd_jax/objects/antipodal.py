"""Antipodal grasp candidates for the Franka hand, sampled as ACRONYM did.

A surface point p with outward normal n is picked uniformly on the surface; the ray from
p along -n gives the opposite contact q (normal n_q).  The pair is kept when the jaw width
|q - p| fits the open hand and n_q lies within `cone_angle` of the ray (both contacts
inside a friction-cone-like tolerance).  Two sources give p and q:

- an object (:func:`sample_antipodal`): p on its exposed surface, q where the ray leaves
  the object (ray marching its signed distance);
- a point cloud with normals (:func:`sample_antipodal_cloud`, e.g. a camera's view): p a
  cloud point, q the first cloud point along the ray within `line_radius` of it.

The gripper's
closing axis x is q - p (randomly flipped: the hand is symmetric under a half turn
about its approach axis), its approach axis z is a random direction perpendicular to
x, and the contact midpoint sits at the grasp centre (0, 0, 0.1034) shifted by a random
depth offset along z.  Candidates whose open hand would contain surface points (and, for
an object, whose hand surface would lie inside it) are dropped (an approximate
pre-filter; the simulator has the final word).

Poses are (K, 4, 4) gripper-to-object transforms (object frame, metres).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from hgd_jax import gripper
from hgd_jax.objects.geometry import ObjectSDF
from hgd_jax.objects.pointcloud import _as_rng, _Surface
from hgd_jax.shapes import CompoundObject

GRIPPER_BOXES = gripper.OPEN_HAND_BOXES  # (5, 2, 3): palm, pads, knuckles (centre, half extents), m


@dataclasses.dataclass(frozen=True)
class AntipodalConfig:
    """Settings of antipodal sampling (metres, radians).

    min_width / max_width: accepted jaw widths |q - p| (the hand opens to 0.08 m).
    cone_angle: largest angle between the closing axis and the exit normal n_q.
    depth_range: offset of the contact midpoint along the approach axis relative to the
      grasp centre z = 0.1034 (positive: towards the finger tips); the pads span z
      0.0954..0.1119.
    reject_collisions: drop candidates whose open hand contains object surface points
      (`collision_points` of them, with `collision_margin` metres of slack) or whose
      hand surface points (5 mm grid) lie inside the object.
    batch: surface points tried per round; max_rounds bounds the work.
    min_step: smallest ray-marching step (m), object source.
    line_radius: largest distance (m) of the opposite contact from the ray, cloud source.
    """

    min_width: float = 0.002
    max_width: float = gripper.MAX_OPENING - 0.002
    cone_angle: float = float(np.deg2rad(30.0))
    depth_range: tuple[float, float] = (-0.006, 0.006)
    reject_collisions: bool = True
    collision_points: int = 768
    collision_margin: float = 0.0
    batch: int = 2048
    max_rounds: int = 40
    min_step: float = 2e-4
    line_radius: float = 0.004


def default_config(**overrides) -> AntipodalConfig:
    """AntipodalConfig with keyword overrides."""
    return AntipodalConfig(**overrides)


# Candidates from a partial cloud (the two-stage antipodal baseline): 3-80 mm jaw widths,
# opposite normals within 20 deg, the contact midpoint 0-2 cm deeper than the grasp centre,
# 4 rounds of 200 points; collisions against the whole cloud.
CLOUD_CONFIG = AntipodalConfig(min_width=0.003, max_width=0.08, cone_angle=float(np.deg2rad(20.0)),
                               depth_range=(0.0, 0.02), batch=200, max_rounds=4, line_radius=0.004)


@dataclasses.dataclass(frozen=True)
class GraspCandidates:
    """K candidates: poses (K, 4, 4) float64 gripper->object; contacts (K, 2, 3) [p, q] and
    normals (K, 2, 3) outward, object frame, metres; widths (K,) = |q - p|; depth (K,) offset
    along approach; parts (K, 2) int32 indices into part_names of the two contacts (-1 and
    no part names for a cloud without labels)."""

    poses: np.ndarray
    contacts: np.ndarray
    normals: np.ndarray
    widths: np.ndarray
    depth: np.ndarray
    parts: np.ndarray
    part_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.poses)


def exit_points(sdf: ObjectSDF, points, directions, max_dist: float, min_step: float = 2e-4,
                bisect: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Where rays from surface points along inward `directions` leave the object.

    Returns (distance (N,), ok (N,)): ok is False when the ray is still inside after
    `max_dist` metres.  Inside the object the ray advances by the depth |sdf| (a lower
    bound of the distance to the surface), at least `min_step`; the exit is bisected.
    """
    p, d = np.asarray(points, float), np.asarray(directions, float)
    n = len(p)
    t = np.full(n, 1e-5)
    lo = np.zeros(n)
    ok = np.zeros(n, bool)
    active = np.arange(n)
    while len(active):
        s = sdf(p[active] + t[active, None] * d[active])
        out = s >= 0
        ok[active[out]] = True
        step = np.maximum(-s, min_step)
        lo[active[~out]] = t[active[~out]]
        t[active[~out]] += step[~out]
        active = active[~out]
        active = active[t[active] <= max_dist + min_step]
    hi = t.copy()
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        inside = sdf(p + mid[:, None] * d) < 0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return hi, ok & (hi <= max_dist)


def _perpendicular(x: np.ndarray) -> np.ndarray:
    a = np.where(np.abs(x[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(x, a)
    return u / np.linalg.norm(u, axis=-1, keepdims=True)


def grasp_poses(p, q, angle, depth, flip) -> np.ndarray:
    """Poses (K, 4, 4) closing along q - p, approach rotated by `angle` (rad) about that axis,
    contact midpoint at the grasp centre + `depth` along the approach; `flip` (K,) bool
    applies the half turn about z (x, y -> -x, -y)."""
    axis = q - p
    x = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    u = _perpendicular(x)
    v = np.cross(x, u)
    z = np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v
    sgn = np.where(flip, -1.0, 1.0)[:, None]
    x = sgn * x
    y = np.cross(z, x)
    poses = np.tile(np.eye(4), (len(p), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, y, z
    poses[:, :3, 3] = 0.5 * (p + q) - (gripper.GRASP_CENTER[2] + depth)[:, None] * z
    return poses


def _random_frames(p, q, rng: np.random.Generator, cfg: AntipodalConfig) -> tuple[np.ndarray, np.ndarray]:
    """Poses (K, 4, 4) closing along q - p with a uniform angle about it, a uniform depth
    in ``cfg.depth_range`` and a random half turn; -> (poses, depth (K,))."""
    k = len(p)
    angle = rng.uniform(0, 2 * np.pi, k)
    depth = rng.uniform(*cfg.depth_range, k)
    flip = rng.random(k) < 0.5
    return grasp_poses(p, q, angle, depth, flip), depth


def hand_contains(poses, points, margin: float = 0.0) -> np.ndarray:
    """(K,) bool: some of `points` (M, 3, object frame) lie inside the open hand's boxes
    (:data:`GRIPPER_BOXES` grown by `margin` metres) at each pose (K, 4, 4)."""
    poses = np.asarray(poses, float)
    pts = np.asarray(points, float)
    hit = np.zeros(len(poses), bool)
    for s in range(0, len(poses), 256):
        P = poses[s:s + 256]
        local = np.matmul(pts[None] - P[:, None, :3, 3], P[:, :3, :3])  # rows: R^T (x - t)
        near = np.all(np.abs(local - [0.0, 0.0, 0.06]) < [0.11, 0.035, 0.06 + margin], -1)  # hull of all boxes
        k, m = np.nonzero(near)
        if len(k) == 0:
            continue
        x = local[k, m]
        inside = np.zeros(len(k), bool)
        for c, h in GRIPPER_BOXES:
            inside |= np.all(np.abs(x - c) < h + margin, axis=-1)
        hit[s + np.unique(k[inside])] = True
    return hit


def hand_surface_points(spacing: float = 0.005) -> np.ndarray:
    """Grid points (M, 3) on the open hand's boxes (gripper frame, metres): all faces of the
    finger boxes and the object-facing (+z) face of the palm."""
    pts = []
    for b, (c, h) in enumerate(GRIPPER_BOXES):
        axes = [np.linspace(-hh, hh, max(2, int(np.ceil(2 * hh / spacing)) + 1)) for hh in h]
        for ax in range(3):
            for sgn in (-1.0, 1.0):
                if b == 0 and not (ax == 2 and sgn > 0):
                    continue
                o = [axes[i] for i in range(3) if i != ax]
                g = np.stack(np.meshgrid(*o, indexing="ij"), -1).reshape(-1, 2)
                full = np.insert(g, ax, sgn * h[ax], axis=1)
                pts.append(full + c)
    return np.concatenate(pts)


_HAND_POINTS = hand_surface_points()


def hand_penetrates(sdf: ObjectSDF, poses, bounds_margin: float = 0.0) -> np.ndarray:
    """(K,) bool: some point of :func:`hand_surface_points` lies inside the object at each pose."""
    poses = np.asarray(poses, float)
    x = np.matmul(_HAND_POINTS, np.swapaxes(poses[:, :3, :3], 1, 2)) + poses[:, None, :3, 3]  # (K, M, 3)
    flat = x.reshape(-1, 3)
    near = np.all((flat > sdf.bounds[0] - bounds_margin) & (flat < sdf.bounds[1] + bounds_margin), -1)
    inside = np.zeros(len(flat), bool)
    if near.any():
        inside[near] = sdf(flat[near]) < 0
    return inside.reshape(len(poses), -1).any(-1)


def sample_antipodal(obj: CompoundObject, num_grasps: int = 2000, seed=0,
                     config: AntipodalConfig | None = None) -> GraspCandidates:
    """Up to `num_grasps` antipodal candidates on `obj` (fewer if the object has few
    graspable places within `config.max_rounds` rounds)."""
    cfg = config or default_config()
    if num_grasps < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    rng = _as_rng(seed)
    surf = _Surface(obj)
    sdf = surf.sdf
    coll_pts = surf.sample(cfg.collision_points, rng)[0] if cfg.reject_collisions else None
    cos_cone = np.cos(cfg.cone_angle)
    out = {k: [] for k in ("poses", "contacts", "normals", "widths", "depth", "parts")}
    have = 0
    for _ in range(cfg.max_rounds):
        if have >= num_grasps:
            break
        p, n, idx = surf.sample(cfg.batch, rng)
        if len(p) == 0:
            continue
        dist, ok = exit_points(sdf, p, -n, cfg.max_width, cfg.min_step)
        q = p - dist[:, None] * n
        nq = sdf.normal(q)
        ok &= (dist >= cfg.min_width) & (np.einsum("ij,ij->i", nq, -n) >= cos_cone)
        if not ok.any():
            continue
        p, q, n, nq, idx = p[ok], q[ok], n[ok], nq[ok], idx[ok]
        poses, depth = _random_frames(p, q, rng, cfg)
        keep = np.ones(len(p), bool)
        if cfg.reject_collisions:
            keep = ~hand_contains(poses, coll_pts, cfg.collision_margin)
            if keep.any():
                keep[keep] = ~hand_penetrates(sdf, poses[keep])
        if not keep.any():
            continue
        # part of the exit point: the primitive whose surface it lies on
        q_part = sdf.part_of_primitive[np.abs(sdf.per_primitive(q[keep])).argmin(-1)]
        out["poses"].append(poses[keep])
        out["contacts"].append(np.stack([p[keep], q[keep]], 1))
        out["normals"].append(np.stack([n[keep], nq[keep]], 1))
        out["widths"].append(np.linalg.norm(q[keep] - p[keep], axis=-1))
        out["depth"].append(depth[keep])
        out["parts"].append(np.stack([sdf.part_of_primitive[idx[keep]], q_part], 1))
        have += int(keep.sum())
    if have == 0:
        return GraspCandidates(np.zeros((0, 4, 4)), np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), np.zeros(0),
                               np.zeros(0), np.zeros((0, 2), np.int32), obj.parts)
    cat = {k: np.concatenate(v)[:num_grasps] for k, v in out.items()}
    return GraspCandidates(cat["poses"], cat["contacts"], cat["normals"], cat["widths"], cat["depth"],
                           cat["parts"].astype(np.int32), obj.parts)


def cloud_exits(points, normals, p, n, cfg: AntipodalConfig) -> tuple[np.ndarray, np.ndarray]:
    """Opposite contacts in a cloud: for each p (M, 3) with outward normal n, the index (M,)
    into `points` (N, 3) of the first point along the ray p - s n (``cfg.min_width`` < s <
    ``cfg.max_width``) within ``cfg.line_radius`` of it whose normal lies within
    ``cfg.cone_angle`` of -n, and whether one exists (M,) bool."""
    rel = points[None] - p[:, None]  # (M, N, 3)
    s = -np.einsum("mnc,mc->mn", rel, n)  # distance along the ray
    perp = np.linalg.norm(rel + s[..., None] * n[:, None], axis=-1)  # distance from the ray
    opp = -np.einsum("nc,mc->mn", normals, n) >= np.cos(cfg.cone_angle)
    ok = (s > cfg.min_width) & (s < cfg.max_width) & (perp < cfg.line_radius) & opp
    s = np.where(ok, s, np.inf)
    j = s.argmin(1)
    return j, np.isfinite(s[np.arange(len(p)), j])


def sample_antipodal_cloud(points, normals, num_grasps: int = 100, seed=0,
                           config: AntipodalConfig | None = None) -> GraspCandidates:
    """Up to `num_grasps` antipodal candidates from a cloud with outward normals (N, 3) each,
    object frame, metres (default settings :data:`CLOUD_CONFIG`); possibly none.  Each round
    tries ``config.batch`` distinct cloud points; candidates whose open hand contains cloud
    points (``collision_margin`` of slack) are dropped when ``reject_collisions``."""
    cfg = CLOUD_CONFIG if config is None else config
    if num_grasps < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    rng = _as_rng(seed)
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    out = {k: [] for k in ("poses", "contacts", "normals", "widths", "depth")}
    have = 0
    for _ in range(cfg.max_rounds):
        if have >= num_grasps:
            break
        i = rng.choice(len(pts), size=min(len(pts), cfg.batch), replace=False)
        p, n = pts[i], nrm[i]
        j, ok = cloud_exits(pts, nrm, p, n, cfg)
        if not ok.any():
            continue
        p, n, j = p[ok], n[ok], j[ok]
        q = pts[j]
        poses, depth = _random_frames(p, q, rng, cfg)
        keep = ~hand_contains(poses, pts, cfg.collision_margin) if cfg.reject_collisions else np.ones(len(p), bool)
        out["poses"].append(poses[keep])
        out["contacts"].append(np.stack([p[keep], q[keep]], 1))
        out["normals"].append(np.stack([n[keep], nrm[j[keep]]], 1))
        out["widths"].append(np.linalg.norm(q[keep] - p[keep], axis=-1))
        out["depth"].append(depth[keep])
        have += int(keep.sum())
    if have == 0:
        return GraspCandidates(np.zeros((0, 4, 4)), np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), np.zeros(0),
                               np.zeros(0), np.zeros((0, 2), np.int32), ())
    cat = {k: np.concatenate(v)[:num_grasps] for k, v in out.items()}
    return GraspCandidates(cat["poses"], cat["contacts"], cat["normals"], cat["widths"], cat["depth"],
                           np.full((len(cat["poses"]), 2), -1, np.int32), ())
