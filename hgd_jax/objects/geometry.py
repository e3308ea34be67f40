"""Numpy geometry of :class:`hgd_jax.shapes.CompoundObject`: signed distances, bounds, meshes.

All coordinates are metres in the object frame unless a docstring says otherwise.  A
primitive's local frame is given by its ``pos`` and ``quat`` (wxyz): ``x_object =
R(quat) @ x_local + pos``.  Signed distances are negative inside.  The distance of a
convex hull is the largest signed distance to its face planes: exact inside and on the
surface, a lower bound outside, so ray marching with it never steps through a surface.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from hgd_jax.shapes import CompoundObject, Primitive

# --------------------------------------------------------------------------- quaternions
# Thin wrappers of scipy's Rotation in MuJoCo's scalar-first order (w, x, y, z); scipy's
# own order is (x, y, z, w).


def _rotation(q) -> Rotation:
    return Rotation.from_quat(np.roll(np.asarray(q, float), -1))


def _wxyz(r: Rotation) -> tuple[float, float, float, float]:
    return tuple(float(c) for c in np.roll(r.as_quat(), 1))


def quat_to_matrix(q) -> np.ndarray:
    """Quaternion wxyz (4,) (normalised here) -> rotation matrix (3, 3)."""
    return _rotation(q).as_matrix()


def quat_axis_angle(axis, angle: float) -> tuple[float, float, float, float]:
    """Quaternion wxyz of a rotation by `angle` (rad) about `axis` (3,)."""
    a = np.asarray(axis, float)
    return _wxyz(Rotation.from_rotvec(angle * a / np.linalg.norm(a)))


def quat_z_to(direction) -> tuple[float, float, float, float]:
    """Quaternion wxyz of the shortest rotation taking the local +z axis onto `direction`
    (a half turn about x when `direction` is -z)."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    c = float(d[2])
    if c > 1 - 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    if c < -1 + 1e-12:
        return (0.0, 1.0, 0.0, 0.0)
    return quat_axis_angle(np.cross([0.0, 0.0, 1.0], d), float(np.arccos(np.clip(c, -1, 1))))


def quat_multiply(q1, q2) -> tuple[float, float, float, float]:
    """Product q1 * q2 (wxyz): rotate by q2 first, then q1."""
    return _wxyz(_rotation(q1) * _rotation(q2))


# --------------------------------------------------------------------------- bounds


def primitive_points(p: Primitive) -> np.ndarray:
    """Points (M, 3) in the object frame whose bounding box is the primitive's exact one
    for boxes and hulls; spheres and capsules need :func:`primitive_bounds`."""
    rot, pos = quat_to_matrix(p.quat), np.asarray(p.pos, float)
    if p.kind == "box":
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
        local = corners * np.asarray(p.size)
    elif p.kind == "convex":
        local = np.asarray(p.vertices, float)
    elif p.kind == "sphere":
        local = np.zeros((1, 3))
    else:  # capsule: the two segment ends
        local = np.array([[0, 0, -p.size[1]], [0, 0, p.size[1]]])
    return local @ rot.T + pos


def primitive_bounds(p: Primitive) -> np.ndarray:
    """Exact axis-aligned bounds (2, 3) [min, max] of one primitive, object frame, metres."""
    pts = primitive_points(p)
    r = p.size[0] if p.kind in ("sphere", "capsule") else 0.0
    return np.stack([pts.min(0) - r, pts.max(0) + r])


def object_bounds(obj: CompoundObject) -> np.ndarray:
    """Exact axis-aligned bounds (2, 3) of the whole object, object frame, metres."""
    b = np.stack([primitive_bounds(p) for p in obj.primitives])
    return np.stack([b[:, 0].min(0), b[:, 1].max(0)])


# --------------------------------------------------------------------------- scaling


def scale_primitive(p: Primitive, factors) -> Primitive:
    """Primitive `p` under the object-frame map x -> diag(factors) @ x (factors (3,) > 0), exactly.

    Uniform factors scale every kind.  Per-axis factors keep a box a box when its axes are
    the object's axes (its rotation a signed permutation), turn a rotated box into the
    convex hull of its 8 corners and map a convex hull's vertices; spheres and capsules
    have no exact per-axis image, so they raise ValueError.
    """
    f = np.broadcast_to(np.asarray(factors, float), (3,))
    if not np.all(np.isfinite(f) & (f > 0)):
        raise ValueError(f"scale factors must be finite and > 0, got {f}")
    pos = tuple(float(c) for c in f * np.asarray(p.pos, float))
    if np.allclose(f, f[0], rtol=1e-12, atol=0):
        s = float(f[0])
        verts = None if p.vertices is None else np.asarray(p.vertices, float) * s
        return dataclasses.replace(p, size=tuple(float(v) * s for v in p.size), pos=pos, vertices=verts)
    rot = quat_to_matrix(p.quat)
    if p.kind in ("sphere", "capsule"):
        raise ValueError(f"a {p.kind} has no exact per-axis scaled image (factors {f})")
    if p.kind == "box":
        perm = np.abs(rot)
        if np.allclose(perm, np.round(perm), atol=1e-9):  # axis-aligned up to a signed permutation
            local = np.round(perm).T @ f  # the factor along each local axis
            return dataclasses.replace(p, size=tuple(float(h * k) for h, k in zip(p.size, local)), pos=pos)
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
        local_v = corners * np.asarray(p.size, float)
    else:
        local_v = np.asarray(p.vertices, float)
    verts = (local_v @ rot.T) * f  # object-frame offsets from the centre, scaled
    return Primitive("convex", (), pos, (1.0, 0.0, 0.0, 0.0), verts, part=p.part)


# --------------------------------------------------------------------------- meshes


def primitive_mesh(p: Primitive, sphere_subdivisions: int = 2, capsule_count: int = 16) -> trimesh.Trimesh:
    """Triangle mesh of one primitive in the object frame (convex, watertight)."""
    if p.kind == "box":
        m = trimesh.creation.box(extents=2 * np.asarray(p.size))
    elif p.kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=sphere_subdivisions, radius=p.size[0])
    elif p.kind == "capsule":
        m = trimesh.creation.capsule(height=2 * p.size[1], radius=p.size[0], count=[capsule_count, capsule_count])
    else:
        m = trimesh.convex.convex_hull(np.asarray(p.vertices, float))
    tf = np.eye(4)
    tf[:3, :3] = quat_to_matrix(p.quat)
    tf[:3, 3] = p.pos
    m.apply_transform(tf)
    return m


def concatenated_mesh(obj: CompoundObject) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The primitives' surfaces side by side (object frame, metres; faces inside other
    primitives remain) and each face's primitive index (F,)."""
    meshes = [primitive_mesh(p) for p in obj.primitives]
    verts, faces, prim, off = [], [], [], 0
    for i, m in enumerate(meshes):
        verts.append(m.vertices)
        faces.append(m.faces + off)
        prim.append(np.full(len(m.faces), i, np.int32))
        off += len(m.vertices)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    return mesh, np.concatenate(prim)


def union_mesh(obj: CompoundObject) -> trimesh.Trimesh:
    """Outer surface of the boolean union of the primitives' meshes (manifold3d): one
    watertight mesh, object frame, metres, with no faces inside the solid.  Raises
    ValueError when the union engine fails or returns a non-watertight or empty mesh."""
    meshes = [primitive_mesh(p) for p in obj.primitives]
    if len(meshes) == 1:
        return meshes[0]
    try:
        mesh = trimesh.boolean.union(meshes, engine="manifold")
    except Exception as e:  # the engine raises its own error types
        raise ValueError(f"object {obj.name!r}: boolean union failed: {e}") from e
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise ValueError(f"object {obj.name!r}: boolean union is empty or not watertight")
    return mesh


def to_trimesh(obj: CompoundObject) -> trimesh.Trimesh:
    """Outer surface of the object (object frame, metres) with per-face part labels.

    The mesh is the boolean union of the primitives' meshes (:func:`union_mesh`:
    watertight, no interior faces; spheres and capsules are tessellated, so their faces
    sit up to ~1 mm inside the exact surface).  Each face carries the part of the
    primitive nearest its centroid (smallest absolute signed distance, :class:`ObjectSDF`).
    Per-face labels: ``mesh.metadata['face_parts']`` (F,) int indices into
    ``mesh.metadata['part_names']`` (= ``obj.parts``), also ``mesh.face_attributes['part']``;
    ``mesh.metadata['union']`` is True.  If the union fails the primitives' surfaces are
    concatenated instead (interior faces remain; labelled by their own primitive), with a
    warning, and ``mesh.metadata['union']`` is False.
    """
    names = obj.parts
    sdf = ObjectSDF(obj)
    try:
        mesh = union_mesh(obj)
        union = True
        prim = np.abs(sdf.per_primitive(mesh.triangles_center)).argmin(-1)
    except ValueError as e:
        warnings.warn(f"{e}; to_trimesh concatenates the primitives' surfaces instead", RuntimeWarning,
                      stacklevel=2)
        mesh, prim = concatenated_mesh(obj)
        union = False
    face_parts = sdf.part_of_primitive[prim].astype(np.int32)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False,
                           face_attributes={"part": face_parts})
    mesh.metadata["part_names"] = names
    mesh.metadata["face_parts"] = face_parts
    mesh.metadata["name"] = obj.name
    mesh.metadata["union"] = union
    return mesh


# --------------------------------------------------------------------------- distances


class ObjectSDF:
    """Vectorised signed distance of a :class:`CompoundObject` (object frame, metres).

    ``per_primitive(x)`` -> (N, P); ``__call__(x)`` -> (N,) union distance (min over
    primitives); ``normal(x)`` -> (N, 3) unit gradient by central differences.
    """

    def __init__(self, obj: CompoundObject):
        self.obj = obj
        self.rots = np.stack([quat_to_matrix(p.quat) for p in obj.primitives])  # (P, 3, 3)
        self.pos = np.stack([np.asarray(p.pos, float) for p in obj.primitives])  # (P, 3)
        self.kinds = [p.kind for p in obj.primitives]
        self.sizes = [np.asarray(p.size, float) for p in obj.primitives]
        self.planes = []
        for p in obj.primitives:
            if p.kind == "convex":
                hull = ConvexHull(np.asarray(p.vertices, float))
                self.planes.append(hull.equations)  # (F, 4): n . x + d <= 0 inside, |n| = 1
            else:
                self.planes.append(None)
        names = obj.parts
        self.part_of_primitive = np.array([names.index(p.part) for p in obj.primitives])
        self.bounds = object_bounds(obj)  # (2, 3) exact axis-aligned bounds

    def _local(self, x: np.ndarray, i: int) -> np.ndarray:
        return (x - self.pos[i]) @ self.rots[i]

    def primitive(self, x: np.ndarray, i: int) -> np.ndarray:
        """Signed distance (N,) of points x (N, 3) to primitive i."""
        q = self._local(np.asarray(x, float), i)
        kind, s = self.kinds[i], self.sizes[i]
        if kind == "box":
            d = np.abs(q) - s
            return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
        if kind == "sphere":
            return np.linalg.norm(q, axis=-1) - s[0]
        if kind == "capsule":
            z = np.clip(q[:, 2], -s[1], s[1])
            return np.linalg.norm(q - np.stack([0 * z, 0 * z, z], -1), axis=-1) - s[0]
        eq = self.planes[i]
        return (q @ eq[:, :3].T + eq[:, 3]).max(-1)

    def per_primitive(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float).reshape(-1, 3)
        return np.stack([self.primitive(x, i) for i in range(len(self.kinds))], -1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.per_primitive(x).min(-1)

    def normal(self, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
        x = np.asarray(x, float).reshape(-1, 3)
        g = np.stack([self(x + h * e) - self(x - h * e) for e in np.eye(3)], -1)
        return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)

    def project(self, x: np.ndarray, i: int) -> np.ndarray:
        """Project points onto the exact surface of sphere/capsule primitive i (others unchanged)."""
        kind, s = self.kinds[i], self.sizes[i]
        if kind not in ("sphere", "capsule"):
            return x
        q = self._local(x, i)
        if kind == "sphere":
            c = np.zeros_like(q)
        else:
            c = np.zeros_like(q)
            c[:, 2] = np.clip(q[:, 2], -s[1], s[1])
        d = q - c
        d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        return (c + s[0] * d) @ self.rots[i].T + self.pos[i]
