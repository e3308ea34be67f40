"""The real-mesh validation set: object meshes that installable packages ship, never trained on.

61 watertight meshes of everyday and random parts (mugs, handles, knobs, rings, a hammer,
a nail, a thermos, ShadowHand finger links, dog bones) from metaworld 3.1.1 (MIT),
gymnasium-robotics 1.4.2 (MIT; its ShadowHand parts Apache-2.0) and dm-control 1.0.53
(Apache-2.0), copied byte for byte by ``python -m experiments.collect_real_meshes`` (which
says how they were chosen and scaled).  Nobody in this project made them; they stand in
for the meshes a user brings, and the training world never contains them (its split
"real_val" is this set).

Frames and units: :func:`load` returns the mesh in metres, centred on its bounding-box
centre, in the file's own axes, scaled as ``manifest.json`` records (file units to metres,
then the longest side into 3-20 cm).
"""
from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent / "assets" / "real_meshes"


@functools.lru_cache(maxsize=1)
def _manifest() -> tuple[dict, ...]:
    path = ROOT / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run python -m experiments.collect_real_meshes")
    return tuple(json.loads(path.read_text()))


def manifest() -> list[dict]:
    """One dict per mesh: name, package, version, licence, member (path in the package), sha256
    (of the file), scale (file units -> metres), faces, longest_m (longest side after scaling)."""
    return [dict(r) for r in _manifest()]


def names() -> tuple[str, ...]:
    """The meshes' names, sorted (e.g. 'mw_mug', 'gr_kettlehandle', 'dmc_bone_pelvis')."""
    return tuple(r["name"] for r in _manifest())


def path(name: str) -> Path:
    """The mesh file of ``name`` (STL, the package's units)."""
    rows = {r["name"]: r for r in _manifest()}
    if name not in rows:
        raise ValueError(f"unknown real mesh {name!r}; known: {', '.join(names())}")
    return ROOT / "meshes" / f"{name}.stl"


def load(name: str, verify: bool = True):
    """The mesh ``name`` as a trimesh.Trimesh: metres, centred on its bounding-box centre,
    watertight with outward normals.  ``verify``: check the file's sha256 against the manifest."""
    import trimesh

    row = {r["name"]: r for r in _manifest()}.get(name)
    f = path(name)
    data = f.read_bytes()
    if verify and hashlib.sha256(data).hexdigest() != row["sha256"]:
        raise ValueError(f"{f}: content does not match the manifest's sha256")
    mesh = trimesh.load(f, file_type="stl", force="mesh")
    mesh.apply_scale(float(row["scale"]))
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2)
    if mesh.volume < 0:
        mesh.invert()
    mesh.metadata["name"] = name
    return mesh


def load_all(verify: bool = True) -> dict:
    """name -> mesh for the whole set (see :func:`load`)."""
    return {n: load(n, verify) for n in names()}


def longest_sides() -> np.ndarray:
    """(N,) longest bounding-box side of each mesh after scaling, metres, in :func:`names` order."""
    return np.array([r["longest_m"] for r in _manifest()])
