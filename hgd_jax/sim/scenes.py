"""Demo objects and perturbed antipodal test grasps for benchmarks and agreement runs.

Not a grasp planner: the grasps are spread on purpose over success, slip, no-contact
and collision outcomes so that MJX-vs-MuJoCo agreement is tested on all of them.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from hgd_jax import gripper
from hgd_jax.objects.antipodal import default_config as antipodal_config
from hgd_jax.objects.antipodal import sample_antipodal
from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim.objects import from_trimesh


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


_SPREAD_CONFIG = antipodal_config(cone_angle=float(np.deg2rad(60.0)), reject_collisions=False, max_rounds=8)


def spread_grasps(obj: CompoundObject, n: int, seed: int = 0, noise: float = 0.3, shift: float = 0.015) -> np.ndarray:
    """(n, 4, 4) test grasps on ``obj`` (gripper -> object, metres) spread over the check's
    outcomes: antipodal candidates (:func:`hgd_jax.objects.antipodal.sample_antipodal` with a
    60 deg cone, so that tapered objects have some; collisions kept), each turned about its
    grasp centre by a random rotation vector (object frame) of per-axis standard deviation
    ``noise / sqrt(3)`` rad and its centre moved by a random offset of per-axis standard
    deviation ``shift / sqrt(3)`` m.  Candidates repeat (with other perturbations) when the
    object has fewer than ``n``; on the mixed demo objects about a quarter succeed, half
    collide and a quarter slip (plain MuJoCo)."""
    rng = np.random.default_rng(seed)
    base = sample_antipodal(obj, n, seed=rng, config=_SPREAD_CONFIG).poses
    if len(base) == 0:
        raise ValueError(f"{obj.name}: no antipodal candidate to perturb")
    base = base[rng.permutation(np.arange(n) % len(base))]
    turn = Rotation.from_rotvec(noise / np.sqrt(3) * rng.normal(size=(n, 3))).as_matrix()
    move = shift / np.sqrt(3) * rng.normal(size=(n, 3))
    rot = turn @ base[:, :3, :3]
    centre = base[:, :3, 3] + np.einsum("nij,j->ni", base[:, :3, :3], gripper.GRASP_CENTER) + move
    poses = base.copy()
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = centre - np.einsum("nij,j->ni", rot, gripper.GRASP_CENTER)
    return poses
