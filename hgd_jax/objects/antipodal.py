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
import functools

import numpy as np

from hgd_jax import gripper
from hgd_jax.objects.batched_sdf import GEMM_BUDGET, BatchedSDF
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
    `max_dist` metres (its distance is then where the marching stopped).  Inside the object
    the ray advances by the depth |sdf| (a lower bound of the distance to the surface), at
    least `min_step`; the exit is bisected.
    """
    return _exit_points(BatchedSDF(sdf), points, directions, max_dist, min_step, bisect)


def _exit_points(solid: BatchedSDF, points, directions, max_dist: float, min_step: float = 2e-4,
                 bisect: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """:func:`exit_points` on the object's :class:`BatchedSDF` (the same numbers)."""
    p, d = np.asarray(points, float), np.asarray(directions, float)
    n = len(p)
    t = np.full(n, 1e-5)
    lo = np.zeros(n)
    ok = np.zeros(n, bool)
    # the rays still inside, compacted: index, origin, direction, distance, last inside distance
    ids, pa, da, ta, la = np.arange(n), p, d, t.copy(), lo.copy()
    while len(ids):
        s = solid.depth(pa + ta[:, None] * da, single=len(ids) == 1)
        out = s >= 0
        if out.any():
            ok[ids[out]] = True
            t[ids[out]], lo[ids[out]] = ta[out], la[out]
            keep = ~out
            ids, pa, da, ta, la, s = ids[keep], pa[keep], da[keep], ta[keep], la[keep], s[keep]
        la = ta.copy()
        ta = ta + np.maximum(-s, min_step)
        gone = ta > max_dist + min_step
        if gone.any():
            t[ids[gone]], lo[ids[gone]] = ta[gone], la[gone]
            keep = ~gone
            ids, pa, da, ta, la = ids[keep], pa[keep], da[keep], ta[keep], la[keep]
    hi = t.copy()
    left = np.flatnonzero(ok)  # rays that left: bisect their exits
    if len(left):
        pl, dl, lo_l, hi_l = p[left], d[left], lo[left], hi[left]
        for _ in range(bisect):
            mid = 0.5 * (lo_l + hi_l)
            inside = solid.inside(pl + mid[:, None] * dl, single=n == 1)
            lo_l = np.where(inside, mid, lo_l)
            hi_l = np.where(inside, hi_l, mid)
        hi[left] = hi_l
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


# The open hand's outline in hand_contains (gripper frame, metres): centre and half extents of a
# box around all of GRIPPER_BOXES (its z half extent grows by the margin).
_HAND_HULL = (np.array([0.0, 0.0, 0.06]), np.array([0.11, 0.035, 0.06]))


@functools.lru_cache(maxsize=16)
def _folded_boxes(margin: float, slack: float = 1e-9) -> np.ndarray:
    """Boxes (B, 2, 3) that hold every point of GRIPPER_BOXES (grown by `margin` + `slack`)
    once x and y are replaced by |x| and |y| (mirror images in x or y give one box)."""
    boxes = np.stack([np.abs(GRIPPER_BOXES[:, 0]) * [1, 1, 0] + GRIPPER_BOXES[:, 0] * [0, 0, 1],
                      GRIPPER_BOXES[:, 1] + margin + slack], 1)
    return np.unique(boxes, axis=0)


def hand_contains(poses, points, margin: float = 0.0) -> np.ndarray:
    """(K,) bool: some of `points` (M, 3, object frame) lie inside the open hand's boxes
    (:data:`GRIPPER_BOXES` grown by `margin` metres) at each pose (K, 4, 4).

    All (pose, point) pairs are screened with matrix products (gripper-frame coordinates to
    within 1e-15 m) against the boxes grown by 1e-9 m; the few pairs that pass are decided on
    the coordinates R^T (x - t), each pose's as one product of all its points would give."""
    poses = np.asarray(poses, float)
    pts = np.asarray(points, float).reshape(-1, 3)
    hit = np.zeros(len(poses), bool)
    if not len(pts):
        return hit
    folded = _folded_boxes(margin)
    hc, hh = _HAND_HULL
    hh = hh + [0.0, 0.0, margin]
    step = max(1, GEMM_BUDGET // (9 * len(pts)))  # poses per screening product
    for s in range(0, len(poses), step):
        P = poses[s:s + step]
        R, t = P[:, :3, :3], P[:, :3, 3]
        approx = pts @ R.transpose(1, 2, 0).reshape(3, -1) - np.einsum("ki,kij->jk", t, R).reshape(-1)
        approx = approx.reshape(len(pts), 3, len(P))  # (M, axis, K) gripper-frame coordinates
        ax, ay, z = np.abs(approx[:, 0]), np.abs(approx[:, 1]), approx[:, 2]
        screen = np.zeros((len(pts), len(P)), bool)
        for c, h in folded:
            screen |= (np.abs(z - c[2]) < h[2]) & (np.abs(ay - c[1]) < h[1]) & (np.abs(ax - c[0]) < h[0])
        kk, mm = np.nonzero(screen.T)
        if not len(kk):
            continue
        ks, g = np.unique(kk, return_inverse=True)  # the screened poses; each pair's among them
        rel = np.empty((len(ks), len(pts), 3))
        for j in range(3):
            rel[..., j] = pts[None, :, j] - t[ks, None, j]
        x = np.matmul(rel, R[ks])[g, mm]  # rows: R^T (x - t)
        near = (np.abs(x[:, 0] - hc[0]) < hh[0]) & (np.abs(x[:, 1] - hc[1]) < hh[1]) & (np.abs(x[:, 2] - hc[2]) < hh[2])
        inside = np.zeros(len(x), bool)
        for c, h in GRIPPER_BOXES:
            inside |= ((np.abs(x[:, 0] - c[0]) < h[0] + margin) & (np.abs(x[:, 1] - c[1]) < h[1] + margin)
                       & (np.abs(x[:, 2] - c[2]) < h[2] + margin))
        hit[s + np.unique(kk[near & inside])] = True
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
_HAND_POINTS_SQ = np.einsum("mi,mi->m", _HAND_POINTS, _HAND_POINTS)


def hand_penetrates(sdf: ObjectSDF, poses, bounds_margin: float = 0.0) -> np.ndarray:
    """(K,) bool: some point of :func:`hand_surface_points` lies inside the object at each pose."""
    return _hand_penetrates(BatchedSDF(sdf), poses, bounds_margin)


def _hand_penetrates(solid: BatchedSDF, poses, bounds_margin: float = 0.0) -> np.ndarray:
    """:func:`hand_penetrates` on the object's :class:`BatchedSDF` (the same answers).

    Hand points farther than the object's bounding ball (screened with matrix products) are
    outside; the others are placed by each pose as one product of all its points would place
    them, then tested."""
    poses = np.asarray(poses, float)
    hit = np.zeros(len(poses), bool)
    lo, hi = solid.sdf.bounds[0] - bounds_margin, solid.sdf.bounds[1] + bounds_margin
    step = max(1, GEMM_BUDGET // (3 * len(_HAND_POINTS)))  # poses per screening product
    for s in range(0, len(poses), step):
        R, t = poses[s:s + step, :3, :3], poses[s:s + step, :3, 3]
        centre = np.einsum("kij,ki->kj", R, solid.centre - t)  # the ball's centre, gripper frame
        dist2 = _HAND_POINTS_SQ[:, None] - 2 * (_HAND_POINTS @ centre.T) + np.einsum("ki,ki->k", centre, centre)
        kk, mm = np.nonzero((dist2 < (solid.radius + 1e-6) ** 2).T)
        if not len(kk):
            continue
        ks, g = np.unique(kk, return_inverse=True)  # the screened poses; each pair's among them
        x = np.matmul(_HAND_POINTS, np.swapaxes(R[ks], 1, 2))[g, mm]
        x += t[kk]
        near = ((x[:, 0] > lo[0]) & (x[:, 0] < hi[0]) & (x[:, 1] > lo[1]) & (x[:, 1] < hi[1])
                & (x[:, 2] > lo[2]) & (x[:, 2] < hi[2]))
        kk = kk[near]
        hit[s + np.unique(kk[solid.inside(x[near])])] = True
    return hit


def sample_antipodal(obj: CompoundObject, num_grasps: int = 2000, seed=0,
                     config: AntipodalConfig | None = None) -> GraspCandidates:
    """Up to `num_grasps` antipodal candidates on `obj` (fewer if the object has few
    graspable places within `config.max_rounds` rounds).

    Each round draws ``config.batch`` surface points, marches their rays, then the random
    frames of all antipodal pairs; the collision tests run 256 candidates at a time and stop
    once the round has given what is still missing (the candidates past `num_grasps` are
    never returned, so they are not tested)."""
    cfg = config or default_config()
    if num_grasps < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    rng = _as_rng(seed)
    surf = _Surface(obj)
    sdf = surf.sdf
    solid = BatchedSDF(sdf)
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
        one = len(p) == 1  # a one-point round: ObjectSDF's one-row calls
        dist, ok = _exit_points(solid, p, -n, cfg.max_width, cfg.min_step)
        ok &= dist >= cfg.min_width
        p, n, idx, dist = p[ok], n[ok], idx[ok], dist[ok]
        if not len(p):
            continue
        q = p - dist[:, None] * n
        nq = solid.normal(q, single=one)
        ok = np.einsum("ij,ij->i", nq, -n) >= cos_cone
        if not ok.any():
            continue
        p, q, n, nq, idx = p[ok], q[ok], n[ok], nq[ok], idx[ok]
        poses, depth = _random_frames(p, q, rng, cfg)
        if cfg.reject_collisions:
            keep, complete = _collision_free(solid, poses, coll_pts, cfg.collision_margin, num_grasps - have)
        else:
            keep, complete = np.arange(len(p)), True
        if not len(keep):
            continue
        # part of the exit point: the primitive whose surface it lies on
        per = solid.per_primitive(q[keep], single=complete and len(keep) == 1)
        q_part = sdf.part_of_primitive[np.abs(per).argmin(-1)]
        out["poses"].append(poses[keep])
        out["contacts"].append(np.stack([p[keep], q[keep]], 1))
        out["normals"].append(np.stack([n[keep], nq[keep]], 1))
        out["widths"].append(np.linalg.norm(q[keep] - p[keep], axis=-1))
        out["depth"].append(depth[keep])
        out["parts"].append(np.stack([sdf.part_of_primitive[idx[keep]], q_part], 1))
        have += len(keep)
    if have == 0:
        return GraspCandidates(np.zeros((0, 4, 4)), np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), np.zeros(0),
                               np.zeros(0), np.zeros((0, 2), np.int32), obj.parts)
    cat = {k: np.concatenate(v)[:num_grasps] for k, v in out.items()}
    return GraspCandidates(cat["poses"], cat["contacts"], cat["normals"], cat["widths"], cat["depth"],
                           cat["parts"].astype(np.int32), obj.parts)


def _collision_free(solid: BatchedSDF, poses, points, margin: float, wanted: int,
                    chunk: int = 256) -> tuple[np.ndarray, bool]:
    """Indices, in order, of the poses (K, 4, 4) whose open hand holds none of `points` and
    whose hand surface lies outside the object, tested `chunk` poses at a time until at
    least `wanted` (and two) are found -> (indices, whether every pose was tested)."""
    found, count = [], 0
    for s in range(0, len(poses), chunk):
        c = np.arange(s, min(s + chunk, len(poses)))
        c = c[~hand_contains(poses[c], points, margin)]
        if len(c):
            c = c[~_hand_penetrates(solid, poses[c])]
        found.append(c)
        count += len(c)
        if count >= max(wanted, 2) and s + chunk < len(poses):
            return np.concatenate(found), False
    return (np.concatenate(found) if found else np.zeros(0, int)), True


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
