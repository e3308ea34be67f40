"""How well a convex decomposition stands in for its mesh: volume, overlap, grasp outcomes.

Per mesh (watertight trimesh.Trimesh, object frame, metres) and decomposition (a list of
hull vertex arrays, :func:`hgd_jax.sim.decomposition.decompose`):

- :func:`volume_ratio`: volume of the union of the hulls (exact, a manifold3d boolean
  union) / the mesh's volume.  1 is ideal; > 1: the hulls fill holes or bulge out, < 1:
  they miss material.
- :func:`voxel_iou`: intersection over union of the hull union and the mesh on a grid of
  ``resolution``^3 cell centres over the mesh's bounding box.  A point is inside the mesh by
  the parity of a +z ray's crossings of its triangles, inside the union when it passes the
  half-space tests of any hull.
- :func:`grasp_agreement`: the fraction of grasps whose success / failure is the same on two
  decompositions of one mesh in plain MuJoCo (:func:`hgd_jax.sim.reference_check`, CPU).
- :func:`measure`: all three for the MJX-sized decomposition (:func:`decomposition.default_config`)
  against the fine reference (:func:`decomposition.reference_config`), on antipodal candidates
  sampled on the reference decomposition (:func:`hgd_jax.objects.sample_antipodal`).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from hgd_jax.shapes import CompoundObject, Primitive


class MeshFidelity(NamedTuple):
    """Fidelity of one mesh's decomposition against the mesh and the reference decomposition.

    hulls / max_vertices: the decomposition's hull count and largest hull's vertex count;
    reference_hulls / reference_max_vertices: the same for the reference;
    volume_ratio / iou: :func:`volume_ratio` and :func:`voxel_iou` of the decomposition,
    reference_volume_ratio / reference_iou: of the reference;
    grasps: number of grasps checked; agree: how many had the same success / failure on both;
    outcomes / reference_outcomes: the outcome codes (grasps,) on each.
    """

    hulls: int
    max_vertices: int
    reference_hulls: int
    reference_max_vertices: int
    volume_ratio: float
    iou: float
    reference_volume_ratio: float
    reference_iou: float
    grasps: int
    agree: int
    outcomes: np.ndarray
    reference_outcomes: np.ndarray


def hulls_object(hulls: Sequence[np.ndarray], name: str = "mesh", category: str = "mesh", density: float = 150.0,
                 friction: float = 1.0, part: str = "body") -> CompoundObject:
    """A CompoundObject with one 'convex' primitive per hull vertex array (object frame, m)."""
    if len(hulls) == 0:
        raise ValueError("hulls_object needs at least one hull")
    prims = tuple(Primitive("convex", (), (0.0, 0.0, 0.0), vertices=np.asarray(h, float), part=part) for h in hulls)
    return CompoundObject(name=name, category=category, primitives=prims, density=density, friction=friction)


def _check_mesh(mesh) -> None:
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if not mesh.is_watertight:
        raise ValueError("fidelity measures need a watertight mesh (its inside must be defined)")


def union_volume(hulls: Sequence[np.ndarray]) -> float:
    """Volume (m^3) of the union of the convex hulls of ``hulls`` (each (V_i, 3))."""
    import manifold3d

    parts = [manifold3d.Manifold.hull_points(np.asarray(h, np.float64)) for h in hulls]
    return float(manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add).volume())


def volume_ratio(mesh, hulls: Sequence[np.ndarray]) -> float:
    """Union volume of the hulls / volume of the (watertight) mesh."""
    _check_mesh(mesh)
    return union_volume(hulls) / abs(float(mesh.volume))


def grid_axes(bounds, resolution: int) -> list[np.ndarray]:
    """Cell-centre coordinates (resolution,) per axis over ``bounds`` (2, 3), each shifted by
    a small irrational fraction of a cell so rays miss mesh edges and vertices."""
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    lo, hi = np.asarray(bounds, float)
    return [lo[i] + (np.arange(resolution) + 0.5 + 1e-3 * np.pi * (i + 1)) / resolution * (hi[i] - lo[i])
            for i in range(3)]


def mesh_inside_grid(mesh, axes: Sequence[np.ndarray], chunk: int = 4_000_000) -> np.ndarray:
    """Inside-mesh mask (nx, ny, nz) of the grid ``axes`` (x, y, z coordinate arrays): a cell
    centre is inside when a ray from it along +z crosses the mesh's triangles an odd number
    of times (exact for a closed mesh)."""
    xs, ys, zs = (np.asarray(a, float) for a in axes)
    tri = np.asarray(mesh.triangles, float)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(det) > 1e-30  # triangles seen edge-on from +z are never crossed
    a, b, c, det = a[ok], b[ok], c[ok], det[ok]
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    cols = np.stack([X.ravel(), Y.ravel()], 1)
    counts = np.zeros((len(cols), len(zs)), np.int64)
    step = max(1, chunk // max(len(a), 1))
    for s in range(0, len(cols), step):
        px, py = cols[s:s + step, 0:1], cols[s:s + step, 1:2]
        l1 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / det
        l2 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / det
        l3 = 1.0 - l1 - l2
        hit = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
        rows, faces = np.nonzero(hit)
        z = l1[rows, faces] * a[faces, 2] + l2[rows, faces] * b[faces, 2] + l3[rows, faces] * c[faces, 2]
        # crossings above each cell centre: the ray from the centre goes up
        above = z[:, None] > zs[None, :]
        np.add.at(counts, s + rows, above.astype(np.int64))
    return (counts % 2 == 1).reshape(len(xs), len(ys), len(zs))


def hulls_inside(hulls: Sequence[np.ndarray], points) -> np.ndarray:
    """(N,) bool: ``points`` (N, 3) inside (or on) the convex hull of any of ``hulls``."""
    from scipy.spatial import ConvexHull

    p = np.asarray(points, float)
    inside = np.zeros(len(p), bool)
    for h in hulls:
        eq = ConvexHull(np.asarray(h, float)).equations  # (K, 4): n . x + d <= 0 inside
        lo, hi = np.min(h, 0), np.max(h, 0)
        cand = ~inside & np.all((p >= lo - 1e-12) & (p <= hi + 1e-12), axis=1)
        if cand.any():
            idx = np.nonzero(cand)[0]
            inside[idx] = np.all(p[idx] @ eq[:, :3].T + eq[:, 3] <= 1e-12, axis=1)
    return inside


def voxel_iou(mesh, hulls: Sequence[np.ndarray], resolution: int = 48) -> float:
    """IoU of the hull union and the (watertight) mesh on ``resolution``^3 cell centres over
    the mesh's bounding box (points of the union outside the box count as missed cells: the
    box is widened by one cell so hulls that overshoot are seen)."""
    _check_mesh(mesh)
    lo, hi = np.asarray(mesh.bounds, float)
    pad = (hi - lo) / resolution
    axes = grid_axes(np.stack([lo - pad, hi + pad]), resolution + 2)
    in_mesh = mesh_inside_grid(mesh, axes).ravel()
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    in_union = hulls_inside(hulls, grid)
    union = np.sum(in_mesh | in_union)
    return float(np.sum(in_mesh & in_union) / union) if union else 0.0


def grasp_agreement(obj_a: CompoundObject, obj_b: CompoundObject, poses, sim_config=None):
    """(outcomes_a (B,), outcomes_b (B,), agree (B,) bool): plain-MuJoCo outcomes of grasps
    ``poses`` (B, 4, 4; object frame, metres) on two objects, and whether each grasp
    succeeds on both or fails on both."""
    from hgd_jax.sim import SUCCESS, reference_check

    oa = np.asarray(reference_check(obj_a, poses, sim_config).outcome)
    ob = np.asarray(reference_check(obj_b, poses, sim_config).outcome)
    return oa, ob, (oa == SUCCESS) == (ob == SUCCESS)


def measure(mesh, config=None, reference=None, grasps: int = 24, seed: int = 0, cache_dir=None, sim_config=None,
            resolution: int = 48) -> MeshFidelity:
    """:class:`MeshFidelity` of ``mesh`` (watertight, object frame, metres) decomposed with
    ``config`` (default: :func:`decomposition.default_config`) against ``reference`` (default:
    :func:`decomposition.reference_config`).  ``grasps`` antipodal candidates are sampled on
    the reference's object with ``seed`` (fewer when the object has few graspable places);
    ``cache_dir`` caches both decompositions."""
    from hgd_jax.objects.antipodal import sample_antipodal
    from hgd_jax.sim import decomposition

    _check_mesh(mesh)
    if grasps < 1:
        raise ValueError(f"grasps must be >= 1, got {grasps}")
    cfg = config or decomposition.default_config()
    ref_cfg = reference or decomposition.reference_config()
    hulls = decomposition.decompose(mesh, cfg, cache_dir=cache_dir)
    ref_hulls = decomposition.decompose(mesh, ref_cfg, cache_dir=cache_dir)
    obj, ref_obj = hulls_object(hulls), hulls_object(ref_hulls)
    poses = sample_antipodal(ref_obj, grasps, seed=seed).poses
    if len(poses):
        out, ref_out, agree = grasp_agreement(obj, ref_obj, poses, sim_config)
    else:
        out = ref_out = np.zeros(0, np.int32)
        agree = np.zeros(0, bool)
    return MeshFidelity(hulls=len(hulls), max_vertices=max(len(h) for h in hulls), reference_hulls=len(ref_hulls),
                        reference_max_vertices=max(len(h) for h in ref_hulls),
                        volume_ratio=volume_ratio(mesh, hulls), iou=voxel_iou(mesh, hulls, resolution),
                        reference_volume_ratio=volume_ratio(mesh, ref_hulls),
                        reference_iou=voxel_iou(mesh, ref_hulls, resolution), grasps=int(len(poses)),
                        agree=int(agree.sum()), outcomes=out, reference_outcomes=ref_out)


def perturb_poses(poses, shift: float, angle: float, seed: int = 0) -> np.ndarray:
    """``poses`` (B, 4, 4) each moved by ``shift`` metres along a random direction and turned by
    ``angle`` radians about a random axis through the grasp centre (gripper frame (0, 0, 0.1034))."""
    from scipy.spatial.transform import Rotation

    from hgd_jax import gripper

    poses = np.asarray(poses, float)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(len(poses), 3))
    d *= shift / np.linalg.norm(d, axis=1, keepdims=True)
    axis = rng.normal(size=(len(poses), 3))
    axis *= angle / np.linalg.norm(axis, axis=1, keepdims=True)
    turn = Rotation.from_rotvec(axis).as_matrix()  # (B, 3, 3), in the object frame
    centre = poses[:, :3, :3] @ np.asarray(gripper.GRASP_CENTER, float) + poses[:, :3, 3]  # (B, 3)
    out = poses.copy()
    out[:, :3, :3] = turn @ poses[:, :3, :3]
    out[:, :3, 3] = np.einsum("bij,bj->bi", turn, poses[:, :3, 3] - centre) + centre + d
    return out


def outcome_floor(obj: CompoundObject, poses, outcomes, shift: float = 5e-4, angle: float = np.deg2rad(0.5),
                  seed: int = 0, sim_config=None) -> np.ndarray:
    """(B,) bool: does each grasp keep its success / failure (``outcomes``, on ``obj``) when its
    pose is perturbed by ``shift`` metres and ``angle`` radians (:func:`perturb_poses`)?

    The agreement that the simulator protocol itself allows: two decompositions that differ by
    less than this perturbation cannot be expected to agree more often."""
    from hgd_jax.sim import SUCCESS, reference_check

    moved = np.asarray(reference_check(obj, perturb_poses(poses, shift, angle, seed), sim_config).outcome)
    return (moved == SUCCESS) == (np.asarray(outcomes) == SUCCESS)
