"""User meshes (OBJ / STL / PLY / GLB / OFF ...) through trimesh: loading, scaling to metres, centring.

Centring follows OakInk: the object frame's origin is the centre of the axis-aligned
bounding box, ((min + max) / 2).  ``load_mesh`` returns the applied transform too, so
grasps given in the file's frame (e.g. ACRONYM) can be moved into the centred frame.
"""
from __future__ import annotations

import os

import numpy as np
import trimesh

from hgd_jax import files
from hgd_jax.shapes import CompoundObject

UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def load_mesh(path, scale: float | None = None, units: str | None = None, centre: bool = True,
              target_size: float | None = None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Load a mesh file as one Trimesh in metres, centred on its bounding-box centre.

    Scaling: `scale` (a multiplier, e.g. ACRONYM's object/scale), or `units` ('m', 'cm',
    'mm', 'in'), or `target_size` (the largest bounding-box edge becomes this many metres);
    at most one of them.  Scenes (GLB, multi-object OBJ) are merged into one mesh.
    Returns (mesh, T) with T (4, 4) mapping file coordinates to the returned mesh's frame:
    ``x_mesh = T[:3, :3] @ x_file + T[:3, 3]`` (a uniform scale and a translation).
    Raises FileNotFoundError if `path` does not exist, :class:`hgd_jax.files.FileFormatError`
    (a ValueError) naming the file when it is not a readable mesh (see :func:`read_mesh`).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    if sum(v is not None for v in (scale, units, target_size)) > 1:
        raise ValueError("give at most one of scale, units, target_size")
    loaded = read_mesh(path)
    return prepare_mesh(loaded, scale=scale, units=units, centre=centre, target_size=target_size, name=path)


MESH_WHAT = "mesh file"


def read_mesh(path) -> trimesh.Trimesh:
    """The triangles of a mesh file as one Trimesh, in the file's own units and frame.

    FileNotFoundError when missing; :class:`hgd_jax.files.FileFormatError` naming the file
    when trimesh cannot read it, or it holds no triangles, non-finite vertices or faces that
    index past its vertices."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
        if isinstance(loaded, trimesh.Scene):  # force='mesh' may still give an empty scene
            geoms = list(loaded.dump()) if len(loaded.geometry) else []
            loaded = trimesh.util.concatenate(geoms) if geoms else None
    except Exception as e:  # noqa: BLE001 - trimesh and its loaders raise many types on bad files
        raise files.FileFormatError(path, MESH_WHAT, files.describe(e)) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise files.FileFormatError(path, MESH_WHAT, "no triangles")
    v, f = np.asarray(loaded.vertices), np.asarray(loaded.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise files.FileFormatError(path, MESH_WHAT, f"vertices of shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise files.FileFormatError(path, MESH_WHAT, "NaN or inf vertices")
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
        raise files.FileFormatError(path, MESH_WHAT, f"faces that index outside its {len(v)} vertices")
    return loaded


def prepare_mesh(mesh: trimesh.Trimesh, scale: float | None = None, units: str | None = None, centre: bool = True,
                 target_size: float | None = None, name: str = "mesh") -> tuple[trimesh.Trimesh, np.ndarray]:
    """Scale and centre an in-memory mesh (see :func:`load_mesh`); returns a copy and T (4, 4)."""
    v = np.asarray(mesh.vertices, float)
    if v.ndim != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"mesh {name} needs finite vertices")
    s = 1.0
    if scale is not None:
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        s = float(scale)
    elif units is not None:
        if units not in UNIT_SCALE:
            raise ValueError(f"units must be one of {sorted(UNIT_SCALE)}, got {units!r}")
        s = UNIT_SCALE[units]
    elif target_size is not None:
        ext = float((v.max(0) - v.min(0)).max())
        if target_size <= 0 or ext <= 0:
            raise ValueError("target_size and the mesh extent must be > 0")
        s = target_size / ext
    used = np.unique(np.asarray(mesh.faces).ravel())
    vs = v * s
    c = (vs[used].min(0) + vs[used].max(0)) / 2 if centre else np.zeros(3)
    out = trimesh.Trimesh(vs - c, np.asarray(mesh.faces), process=False)
    out.metadata.update(dict(mesh.metadata))
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = -c
    return out, T


def mesh_to_object(mesh: trimesh.Trimesh, name: str = "mesh", category: str = "mesh", **kwargs) -> CompoundObject:
    """A CompoundObject of <= 16 small convex hulls approximating `mesh` (object frame,
    metres; CoACD, holes kept open), for the simulator; kwargs go to
    :func:`hgd_jax.sim.from_trimesh` (max_hulls, max_vertices, concavity, density, friction,
    part, cache_dir)."""
    from hgd_jax.sim import from_trimesh  # the simulator owns the decomposition

    return from_trimesh(mesh, name=name, category=category, **kwargs)


def load_object(path, name: str | None = None, category: str = "mesh", scale: float | None = None,
                units: str | None = None, target_size: float | None = None, **kwargs) -> CompoundObject:
    """Load a mesh file straight into a centred CompoundObject (see load_mesh / mesh_to_object)."""
    mesh, _ = load_mesh(path, scale=scale, units=units, target_size=target_size)
    name = name or os.path.splitext(os.path.basename(os.fspath(path)))[0]
    return mesh_to_object(mesh, name=name, category=category, **kwargs)
