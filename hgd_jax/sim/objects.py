"""CompoundObject -> MJCF free body; trimesh -> CompoundObject (convex hulls from CoACD).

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
from hgd_jax.sim import mujoco_log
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
    with mujoco_log.routed():  # compiler warnings to logging, not MUJOCO_LOG.TXT in the working directory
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
    """Convex-hull vertices of ``points`` (V, 3), reduced to <= max_vertices.

    The reduction is greedy in the distance to the shape: start from four far-apart hull
    vertices (a tetrahedron), then repeatedly add the vertex that lies farthest outside the
    hull of those chosen so far.  The result is a subset of the hull's vertices, so the
    reduced hull lies inside the full one (holes between hulls never close), and its
    largest deviation from the full hull shrinks with every vertex added.
    """
    from scipy.spatial import ConvexHull

    v = np.asarray(ConvexHull(np.asarray(points, float)).points, float)
    v = v[ConvexHull(v).vertices]
    if len(v) <= max_vertices:
        return v
    c = v.mean(0)
    chosen = [int(np.argmax(np.linalg.norm(v - c, axis=1)))]
    chosen.append(int(np.argmax(np.linalg.norm(v - v[chosen[0]], axis=1))))
    a, b = v[chosen[0]], v[chosen[1]]
    u = (b - a) / np.linalg.norm(b - a)
    off = (v - a) - np.outer((v - a) @ u, u)
    chosen.append(int(np.argmax(np.linalg.norm(off, axis=1))))
    n = np.cross(b - a, v[chosen[2]] - a)
    chosen.append(int(np.argmax(np.abs((v - a) @ n))))
    while len(chosen) < max_vertices:
        eq = ConvexHull(v[chosen]).equations  # (K, 4): n . x + d <= 0 inside
        out = np.max(v @ eq[:, :3].T + eq[:, 3], axis=1)
        out[chosen] = -np.inf
        j = int(np.argmax(out))
        if out[j] <= 0:
            break
        chosen.append(j)
    w = v[chosen]
    return w[ConvexHull(w).vertices]


def from_trimesh(mesh, name: str = "mesh", category: str = "mesh", max_hulls: int = 16, max_vertices: int = 32,
                 concavity: float = 0.05, density: float = 150.0, friction: float = 1.0,
                 part: str = "body", cache_dir=None) -> CompoundObject:
    """Any trimesh.Trimesh (metres, object frame) -> CompoundObject of convex hulls.

    The hulls come from :func:`hgd_jax.sim.decomposition.decompose` (CoACD with concavity
    threshold ``concavity``, seed 0): at most ``max_hulls`` hulls (1: the mesh's convex
    hull), each with at most ``max_vertices`` vertices (farthest-point sampled, so hulls
    stay small enough for MJX); each hull becomes one 'convex' primitive of part ``part``.
    Holes and concavities (a torus's hole, a cup's inside) stay open.  Meshes that are not
    watertight are remeshed by CoACD's preprocessing first.  ``cache_dir``: a folder where
    the hulls are cached by mesh content and settings.  Raises ValueError for a mesh with
    < 4 finite vertices, bad faces or zero volume.
    """
    import trimesh

    from hgd_jax.sim import decomposition

    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"from_trimesh expects a trimesh.Trimesh, got {type(mesh).__name__}")
    cfg = decomposition.default_config(max_hulls=max_hulls, max_vertices=max_vertices, threshold=concavity)
    hulls = decomposition.decompose(mesh, cfg, cache_dir=cache_dir)
    prims = tuple(Primitive("convex", (), (0.0, 0.0, 0.0), vertices=hv, part=part) for hv in hulls)
    return CompoundObject(name=name, category=category, primitives=prims, density=density, friction=friction)
