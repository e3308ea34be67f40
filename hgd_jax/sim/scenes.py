"""Demo objects and a simple antipodal-ish grasp sampler for benchmarks and agreement runs.

Not a grasp planner: candidates are spread on purpose over success, slip, no-contact
and collision outcomes so that MJX-vs-MuJoCo agreement is tested on all of them.
"""
from __future__ import annotations

import numpy as np
import trimesh

from hgd_jax import gripper
from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim.objects import from_trimesh


def compound_to_trimesh(obj: CompoundObject) -> trimesh.Trimesh:
    """Surface mesh of a CompoundObject (object frame, metres); parts simply concatenated."""
    meshes = []
    for p in obj.primitives:
        if p.kind == "box":
            m = trimesh.creation.box(2 * np.asarray(p.size))
        elif p.kind == "sphere":
            m = trimesh.creation.icosphere(2, radius=p.size[0])
        elif p.kind == "capsule":
            m = trimesh.creation.capsule(height=2 * p.size[1], radius=p.size[0], count=[8, 8])
        else:
            m = trimesh.convex.convex_hull(p.vertices)
        t = trimesh.transformations.quaternion_matrix(p.quat)
        t[:3, 3] = p.pos
        m.apply_transform(t)
        meshes.append(m)
    return trimesh.util.concatenate(meshes)


def demo_objects(n: int = 6, seed: int = 0, kind: str = "mixed") -> list[CompoundObject]:
    """``n`` objects: 'mixed' cycles box, heavy bar, sphere, capsule, mug, convex mesh;
    'boxes' gives random boxes (one layout, the fast path); sizes vary with ``seed``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = rng.uniform(0.8, 1.25)
        k = i % 6 if kind == "mixed" else 0
        if kind == "boxes":
            half = rng.uniform([0.01, 0.01, 0.02], [0.035, 0.05, 0.08])
            prims = (Primitive("box", tuple(half)),)
            out.append(CompoundObject(f"box{i}", "box", prims, density=float(rng.uniform(100, 1000))))
            continue
        if k == 0:
            o = CompoundObject(f"box{i}", "box", (Primitive("box", (0.02 * s, 0.025 * s, 0.04 * s)),))
        elif k == 1:
            o = CompoundObject(f"bar{i}", "bar", (Primitive("box", (0.14 * s, 0.018, 0.018)),), density=2000.0)
        elif k == 2:
            o = CompoundObject(f"ball{i}", "ball", (Primitive("sphere", (0.03 * s,)),))
        elif k == 3:
            o = CompoundObject(f"can{i}", "can", (Primitive("capsule", (0.025 * s, 0.04 * s)),), density=400.0)
        elif k == 4:
            o = CompoundObject(f"mug{i}", "mug", (
                Primitive("box", (0.03 * s, 0.03 * s, 0.045 * s)),
                Primitive("capsule", (0.007, 0.025 * s), (0.04 * s, 0.0, 0.0), part="handle")), density=300.0)
        else:
            cone = trimesh.creation.cone(radius=0.03 * s, height=0.09 * s, sections=10)
            o = from_trimesh(cone, name=f"cone{i}", category="cone", max_hulls=1, max_vertices=16)
        out.append(o)
    return out


def sample_grasps(obj: CompoundObject, n: int, seed: int = 0, noise: float = 0.3) -> np.ndarray:
    """(n, 4, 4) grasp poses near ``obj``: closing axis near a surface normal (``noise`` rad),
    grasp centre 0.5-3.5 cm inside the surface along it, approach roughly towards the centroid."""
    rng = np.random.default_rng(seed)
    mesh = compound_to_trimesh(obj)
    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
    nrm = mesh.face_normals[fid]
    x = -nrm + noise * rng.normal(size=(n, 3)) / np.sqrt(3)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    centre = pts + x * rng.uniform(0.005, 0.035, size=(n, 1))
    # approach from outside: roughly towards the centroid, perpendicular to x
    a = (mesh.centroid - centre) + 0.03 * rng.normal(size=(n, 3))
    a = np.where(np.linalg.norm(a, axis=1, keepdims=True) < 1e-6, rng.normal(size=(n, 3)), a)
    z = a - np.sum(a * x, 1, keepdims=True) * x
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    rot = np.stack([x, y, z], -1)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = centre - np.einsum("nij,j->ni", rot, gripper.GRASP_CENTER)
    return poses
