"""CompoundObject -> MJCF free body; trimesh -> CompoundObject (convex parts).

An object is one free body in the object frame (metres).  Its mass, centre of mass
and inertia come from MuJoCo's own computation over the primitives with the object's
density (kg/m^3; ACRONYM: 150; overlapping primitives count twice - keep parts
disjoint or accept the error); friction defaults to the object's value (ACRONYM: 1.0).
``SimConfig.density`` / ``SimConfig.friction`` override them when set.  An object lighter
than ``SimConfig.min_mass`` (kg, default 20 g) is simulated at that mass: mass and inertia
scaled by one factor, as if its density were higher (see :class:`SimConfig`).

Same-structure models (for vmapping one compiled check over many objects): every
object is written with the same *layout* - the same number of box, sphere, capsule
and convex geoms, in that order - by padding with tiny dummy geoms parked 10 m from
the object (they never touch the hand and carry no mass: inertia is explicit).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim.config import SimConfig

KIND_ORDER = ("box", "sphere", "capsule", "convex")
_DUMMY = {
    "box": Primitive("box", (1e-3, 1e-3, 1e-3), (10.0, 0.0, 0.0)),
    "sphere": Primitive("sphere", (1e-3,), (0.0, 10.0, 0.0)),
    "capsule": Primitive("capsule", (1e-3, 1e-3), (0.0, 0.0, 10.0)),
    "convex": Primitive("convex", (), (-10.0, 0.0, 0.0),
                        vertices=1e-3 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)),
}


@dataclasses.dataclass(frozen=True)
class Layout:
    """Number of geoms of each kind (box, sphere, capsule, convex) of an object body."""

    counts: tuple[int, int, int, int]

    @staticmethod
    def of(obj: CompoundObject) -> "Layout":
        return Layout(tuple(sum(p.kind == k for p in obj.primitives) for k in KIND_ORDER))

    @staticmethod
    def union(objs: Sequence[CompoundObject]) -> "Layout":
        c = np.max([Layout.of(o).counts for o in objs], axis=0)
        return Layout(tuple(int(x) for x in c))


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def validate_object(obj: CompoundObject) -> None:
    """Raise ValueError for objects the simulator cannot take."""
    if not isinstance(obj, CompoundObject):
        raise ValueError(f"expected a CompoundObject, got {type(obj).__name__}")
    if not (np.isfinite(obj.density) and obj.density > 0):
        raise ValueError(f"object {obj.name!r}: density must be finite and > 0, got {obj.density}")
    if not (np.isfinite(obj.friction) and obj.friction > 0):
        raise ValueError(f"object {obj.name!r}: friction must be finite and > 0, got {obj.friction}")
    for p in obj.primitives:
        if not (np.all(np.isfinite(p.pos)) and np.all(np.isfinite(p.quat)) and np.linalg.norm(p.quat) > 1e-9):
            raise ValueError(f"object {obj.name!r}: primitive pose must be finite with a non-zero quaternion")


def _geoms_xml(prims: Sequence[Primitive], prefix: str, attrs: str, density: float | None) -> tuple[str, str]:
    assets, geoms = [], []
    dens = "" if density is None else f' density="{density:.9g}"'
    for i, p in enumerate(prims):
        pose = f'pos="{_f(p.pos)}" quat="{_f(p.quat)}"'
        if p.kind == "convex":
            mname = f"{prefix}hull{i}"
            assets.append(f'\n    <mesh name="{mname}" vertex="{_f(p.vertices)}"/>')
            geoms.append(f'\n      <geom name="{prefix}g{i}" type="mesh" mesh="{mname}" {pose} {attrs}{dens}/>')
        else:
            geoms.append(f'\n      <geom name="{prefix}g{i}" type="{p.kind}" size="{_f(p.size)}" {pose} {attrs}{dens}/>')
    return "".join(assets), "".join(geoms)


def mass_properties(obj: CompoundObject, cfg: SimConfig) -> dict:
    """Mass (kg), centre of mass (object frame, m), principal frame quat (wxyz) and inertia (kg m^2)
    as simulated, i.e. with ``cfg.min_mass`` applied; ``density_mass``: the mass from the density alone."""
    density = obj.density if cfg.density is None else cfg.density
    assets, geoms = _geoms_xml(obj.primitives, "m", 'contype="0" conaffinity="0"', density)
    xml = f"""<mujoco><asset>{assets}</asset><worldbody><body name="o"><freejoint/>{geoms}
      </body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    mass = float(m.body_mass[1])
    scale = max(1.0, cfg.min_mass / mass)  # uniform density scaled up: mass and inertia by one factor
    return dict(mass=mass * scale, com=np.array(m.body_ipos[1]), iquat=np.array(m.body_iquat[1]),
                inertia=np.array(m.body_inertia[1]) * scale, density_mass=mass)


def object_xml(obj: CompoundObject, cfg: SimConfig, layout: Layout | None = None) -> tuple[str, str]:
    """(asset xml, body xml) of ``obj`` as a free body named 'object' (object frame, metres).

    With ``layout`` the geoms are padded with dummies to that layout (same structure
    for every object); without it the object's own primitives are written, sorted by kind.
    """
    validate_object(obj)
    mp = mass_properties(obj, cfg)
    mu = obj.friction if cfg.friction is None else cfg.friction
    prims = []
    for k_i, kind in enumerate(KIND_ORDER):
        own = [p for p in obj.primitives if p.kind == kind]
        if layout is not None:
            if len(own) > layout.counts[k_i]:
                raise ValueError(f"object {obj.name!r} has more {kind} geoms than the layout {layout.counts}")
            own = own + [_DUMMY[kind]] * (layout.counts[k_i] - len(own))
        prims.extend(own)
    attrs = (f'contype="0" conaffinity="1" condim="{cfg.condim}" friction="{mu:.9g} {cfg.torsional_friction:.9g} 0.0001" '
             f'solref="{_f(cfg.contact_solref)}" solimp="{_f(cfg.contact_solimp)}" margin="0" gap="0"')
    assets, geoms = _geoms_xml(prims, "o", attrs, None)
    inertia = np.maximum(mp["inertia"], 1e-9)
    body = f"""
    <body name="object" pos="0 0 0">
      <freejoint name="object"/>
      <inertial mass="{mp['mass']:.9g}" pos="{_f(mp['com'])}" quat="{_f(mp['iquat'])}" diaginertia="{_f(inertia)}"/>{geoms}
    </body>"""
    return assets, body


# --- trimesh -> CompoundObject ---------------------------------------------------------

def simplify_hull(points: np.ndarray, max_vertices: int) -> np.ndarray:
    """Convex-hull vertices of ``points`` (V, 3), reduced to <= max_vertices by farthest-point sampling."""
    import trimesh

    hull = trimesh.convex.convex_hull(np.asarray(points, float))
    v = np.asarray(hull.vertices)
    if len(v) > max_vertices:
        c = v.mean(0)
        chosen = [int(np.argmax(np.linalg.norm(v - c, axis=1)))]
        d = np.linalg.norm(v - v[chosen[0]], axis=1)
        while len(chosen) < max_vertices:
            j = int(np.argmax(d))
            chosen.append(j)
            d = np.minimum(d, np.linalg.norm(v - v[j], axis=1))
        v = np.asarray(trimesh.convex.convex_hull(v[chosen]).vertices)
    return v


def _fill_ratio(idx: np.ndarray) -> float:
    """Occupied voxels / lattice points inside the convex hull of ``idx`` (N, 3) int voxel indices."""
    from scipy.spatial import ConvexHull, QhullError

    if len(idx) < 8:
        return 1.0
    try:
        hull = ConvexHull(idx.astype(float))
    except QhullError:  # flat part: it is its own hull
        return 1.0
    lo, hi = idx.min(0), idx.max(0)
    grid = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    inside = np.all(grid @ hull.equations[:, :3].T + hull.equations[:, 3] <= 1e-6, axis=1)
    return len(idx) / max(int(inside.sum()), 1)


def _decompose(mesh, max_parts: int, concavity: float, resolution: int = 24) -> list[np.ndarray]:
    """Split ``mesh`` into <= max_parts near-convex parts; returns each part's surface points.

    Voxelise (``resolution`` voxels along the longest side, filled inside), then halve
    the worst cell - the one whose voxels fill the least of their hull - along its
    longest axis until every cell fills >= 1 - concavity of its hull.  A part's hull is
    the hull of the (densely subdivided) mesh surface points inside its cell, so it
    follows the true surface to within one voxel.
    """
    import trimesh

    ext = float(np.max(mesh.bounds[1] - mesh.bounds[0]))
    pitch = ext / resolution
    vox = mesh.voxelized(pitch).fill()
    centres, vidx = np.asarray(vox.points), np.asarray(vox.sparse_indices)
    surf, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=pitch)
    cells = [(np.full(3, -np.inf), np.full(3, np.inf))]

    def members(cell, pts):
        lo, hi = cell
        return np.all((pts >= lo) & (pts < hi), axis=1)

    while len(cells) < max_parts:
        ratios = [_fill_ratio(vidx[members(c, centres)]) for c in cells]
        worst = int(np.argmin(ratios))
        if ratios[worst] >= 1.0 - concavity:
            break
        lo, hi = cells[worst]
        pts = centres[members(cells[worst], centres)]
        ax = int(np.argmax(pts.max(0) - pts.min(0)))
        cut = 0.5 * (pts[:, ax].min() + pts[:, ax].max())
        a_hi, b_lo = hi.copy(), lo.copy()
        a_hi[ax], b_lo[ax] = cut, cut
        cells[worst:worst + 1] = [(lo, a_hi), (b_lo, hi)]
    parts = []
    for c in cells:
        p = surf[members(c, surf)]
        if len(p) >= 4:
            parts.append(p)
    return parts


def from_trimesh(mesh, name: str = "mesh", category: str = "mesh", max_hulls: int = 8, max_vertices: int = 32,
                 concavity: float = 0.1, density: float = 150.0, friction: float = 1.0,
                 part: str = "body") -> CompoundObject:
    """Any trimesh.Trimesh (metres, object frame) -> CompoundObject of convex hulls.

    A simple decomposition (:func:`_decompose`): voxel cells are halved until each part
    fills >= (1 - concavity) of its hull or ``max_hulls`` parts exist; each part becomes
    one 'convex' primitive whose hull keeps <= ``max_vertices`` vertices (farthest-point
    sampled, so hulls stay small enough for MJX).  Meshes that are not watertight are
    voxelised as shells, so they tend to use all ``max_hulls`` parts.
    """
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"from_trimesh expects a trimesh.Trimesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, float)
    if v.ndim != 2 or v.shape[0] < 4 or not np.all(np.isfinite(v)):
        raise ValueError("from_trimesh: mesh needs >= 4 finite vertices")
    if max_hulls < 1 or max_vertices < 4:
        raise ValueError("from_trimesh: max_hulls >= 1 and max_vertices >= 4 required")
    parts = _decompose(mesh, max_hulls, concavity) if max_hulls > 1 else [v]
    prims = []
    for p in parts:
        hv = simplify_hull(p, max_vertices)
        if len(hv) < 4 or trimesh.convex.convex_hull(hv).volume < 1e-12:
            continue
        prims.append(Primitive("convex", (), (0.0, 0.0, 0.0), vertices=hv, part=part))
    if not prims:
        raise ValueError("from_trimesh: no non-degenerate convex part found")
    return CompoundObject(name=name, category=category, primitives=tuple(prims), density=density, friction=friction)
