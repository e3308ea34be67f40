"""Reader for ACRONYM grasp files (``<Category>_<id>_<scale>.h5``) and their meshes.

ACRONYM layout (h5): ``grasps/transforms`` (N, 4, 4) gripper poses in the frame of the
*scaled* mesh file (metres); ``grasps/qualities/flex/object_in_gripper`` (N,) 0/1
success; ``object/file`` mesh path relative to the mesh root; ``object/scale``,
``object/mass``, ``object/com``, ``object/density``, ``object/friction``;
``gripper/type`` ('panda').  The gripper frame is the one of :mod:`hgd_jax.gripper`.

:func:`load_acronym_record` moves everything into this project's object frame: the
mesh is scaled by ``object/scale`` and centred on its bounding-box centre (OakInk), and
the grasps are translated with it.  h5py is an optional dependency (``pip install
'hgd-jax[acronym]'``).
"""
from __future__ import annotations

import dataclasses
import glob
import os
from typing import Sequence

import numpy as np

from hgd_jax import files
from hgd_jax.data.dataset import GraspDataset, ObjectRecord
from hgd_jax.objects.mesh_io import load_mesh
from hgd_jax.objects.pointcloud import sample_mesh_surface

SUCCESS_KEY = "grasps/qualities/flex/object_in_gripper"


def _h5py():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("reading ACRONYM files needs h5py: pip install 'hgd-jax[acronym]'") from e
    return h5py


@dataclasses.dataclass(frozen=True)
class AcronymFile:
    """Contents of one ACRONYM .h5 file (grasps in the scaled mesh file's frame, metres)."""

    path: str
    category: str
    object_id: str
    transforms: np.ndarray  # (N, 4, 4) float64
    success: np.ndarray  # (N,) bool
    mesh_file: str
    scale: float
    mass: float | None = None
    com: np.ndarray | None = None
    density: float = 150.0
    friction: float = 1.0
    gripper_type: str = "panda"
    qualities: dict = dataclasses.field(default_factory=dict)


def parse_acronym_name(path) -> tuple[str, str, float | None]:
    """('Mug', '10f6e0...', 0.0109) from '.../Mug_10f6e0..._0.0109.h5' (scale None if absent)."""
    stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    parts = stem.rsplit("_", 2)
    if len(parts) == 3:
        try:
            return parts[0], parts[1], float(parts[2])
        except ValueError:
            pass
    cat, _, rest = stem.partition("_")
    return cat, rest, None


def _dataset(f, key: str, path, kinds: str):
    """``f[key]`` when it is a dataset whose numpy dtype kind is one of ``kinds`` ('S' also takes
    HDF5 variable-length strings); :class:`FileFormatError` otherwise.  Checked before any read:
    HDF5 converts the stored bytes by the file's own type message, and a damaged one (a
    variable-length string turned into a byte sequence) crashes the interpreter on reading."""
    h5py = _h5py()
    d = f[key]
    if not isinstance(d, h5py.Dataset):
        raise files.FileFormatError(path, ACRONYM_WHAT, f"'{key}' is not a dataset")
    dt = d.dtype
    ok = dt.kind in kinds or ("S" in kinds and h5py.check_string_dtype(dt) is not None)
    if not ok:
        inner = h5py.check_vlen_dtype(dt)
        held = f"variable-length sequences of {inner}" if inner is not None else f"dtype {dt}"
        raise files.FileFormatError(path, ACRONYM_WHAT,
                                    f"'{key}' holds {held}, not {'a string' if 'S' in kinds else 'numbers'}")
    return d


NUMBER = "fiub"  # the dtype kinds of a numeric dataset


def _str(v) -> str:
    v = v[()] if hasattr(v, "shape") else v
    if isinstance(v, np.ndarray):
        v = v.reshape(-1)[0] if v.size else b""
    return v.decode() if isinstance(v, (bytes, np.bytes_)) else str(v)


ACRONYM_WHAT = "ACRONYM grasp file"
REQUIRED_KEYS = ("grasps/transforms", SUCCESS_KEY, "object/file", "object/scale")


def read_acronym(path, *, timeout: float = 60.0) -> AcronymFile:
    """Read one ACRONYM grasp file.

    FileNotFoundError when missing; :class:`hgd_jax.files.FileFormatError` naming the file when
    it is not HDF5 (truncated, random bytes, another format), lacks a required key, or holds a
    field of the wrong shape or type, or non-finite transforms.

    HDF5 runs in a child process (:class:`hgd_jax.files.IsolatedReader`, started on the first
    call and reused): on some damaged files it crashes the process or never returns, and that
    becomes a FileFormatError too (no answer within ``timeout`` seconds)."""
    return _ISOLATED(path, timeout)


def _read_acronym_here(path: str) -> AcronymFile:
    """:func:`read_acronym` in this process (the child's work)."""
    h5py = _h5py()
    cat, oid, _ = parse_acronym_name(path)
    try:
        f = h5py.File(path, "r")
    except Exception as e:  # noqa: BLE001 - HDF5 reports a damaged file as OSError, and others
        raise files.FileFormatError(path, ACRONYM_WHAT, f"not an HDF5 file: {files.describe(e)}") from None
    with f:
        def build() -> AcronymFile:
            for key in REQUIRED_KEYS:
                if key not in f:
                    raise files.FileFormatError(path, ACRONYM_WHAT, f"missing '{key}'")
            tf = np.asarray(_dataset(f, "grasps/transforms", path, NUMBER), np.float64)
            if tf.ndim != 3 or tf.shape[1:] != (4, 4):
                raise files.FileFormatError(path, ACRONYM_WHAT, f"grasps/transforms must be (N, 4, 4), got {tf.shape}")
            if not np.all(np.isfinite(tf)):
                raise files.FileFormatError(path, ACRONYM_WHAT, "grasps/transforms holds NaN or inf")
            ok = np.asarray(_dataset(f, SUCCESS_KEY, path, NUMBER), np.float64).reshape(-1)
            if ok.shape != (len(tf),):
                raise files.FileFormatError(path, ACRONYM_WHAT,
                                            f"{SUCCESS_KEY} has {ok.shape[0]} entries for {len(tf)} grasps")
            qual = {}
            if "grasps/qualities/flex" in f:
                for k in f["grasps/qualities/flex"]:
                    qual[k] = np.asarray(_dataset(f, f"grasps/qualities/flex/{k}", path, NUMBER))
            get = lambda k, d=None: _dataset(f, k, path, NUMBER)[()] if k in f else d  # noqa: E731
            scale = float(np.asarray(get("object/scale"), np.float64).reshape(-1)[0])
            if not (np.isfinite(scale) and scale > 0):
                raise files.FileFormatError(path, ACRONYM_WHAT, f"object/scale must be finite and > 0, got {scale}")
            return AcronymFile(
                path=path, category=cat, object_id=oid, transforms=tf, success=ok > 0.5,
                mesh_file=_str(_dataset(f, "object/file", path, "SU")), scale=scale,
                mass=None if get("object/mass") is None else float(np.asarray(get("object/mass")).reshape(-1)[0]),
                com=None if get("object/com") is None else np.asarray(get("object/com"), float),
                density=float(np.asarray(get("object/density", 150.0)).reshape(-1)[0]),
                friction=float(np.asarray(get("object/friction", 1.0)).reshape(-1)[0]),
                gripper_type=_str(_dataset(f, "gripper/type", path, "SU")) if "gripper/type" in f else "panda", qualities=qual)

        try:
            return files.interpret(path, ACRONYM_WHAT, build)
        except RuntimeError as e:  # h5py reports damaged chunks and headers while reading as these too
            raise files.FileFormatError(path, ACRONYM_WHAT, files.describe(e)) from None


_ISOLATED = files.IsolatedReader(_read_acronym_here, ACRONYM_WHAT)


def resolve_mesh(mesh_file: str, mesh_root) -> str:
    """Path of an ACRONYM mesh: mesh_root / object/file (also tried without its leading folder)."""
    root = os.fspath(mesh_root)
    cands = [os.path.join(root, mesh_file), os.path.join(root, mesh_file.split("/", 1)[-1]),
             os.path.join(root, os.path.basename(mesh_file))]
    for c in cands:
        if os.path.isfile(c):
            return c
    raise FileNotFoundError(f"mesh {mesh_file!r} not found under {root} (tried {', '.join(cands)})")


def load_acronym_record(h5_path, mesh_root, cloud_points: int = 2048, seed=0, split: str = "train"):
    """(ObjectRecord, centred mesh) of one ACRONYM object in the bounding-box-centred frame."""
    a = read_acronym(h5_path)
    mesh, T = load_mesh(resolve_mesh(a.mesh_file, mesh_root), scale=a.scale)
    grasps = a.transforms.copy()
    grasps[:, :3, 3] += T[:3, 3]  # grasps are in the scaled file frame: only the centring shift remains
    pc = sample_mesh_surface(mesh, cloud_points, seed=seed)
    name = os.path.splitext(os.path.basename(a.path))[0]
    rec = ObjectRecord(name=name, category=a.category, cloud=pc.points, grasps=grasps.astype(np.float32),
                       success=a.success, cloud_normals=pc.normals, cloud_parts=pc.parts, part_names=pc.part_names,
                       outcome=np.where(a.success, 0, 1).astype(np.int8), outcome_names=("success", "failure"),
                       source="acronym", split=split, scale=a.scale, density=a.density, friction=a.friction)
    return rec, mesh


def acronym_files(path) -> list[str]:
    """Sorted .h5 files of a directory (or the single file given)."""
    path = os.fspath(path)
    if os.path.isfile(path):
        return [path]
    if not os.path.isdir(path):
        raise FileNotFoundError(f"ACRONYM grasp directory not found: {path}")
    return sorted(glob.glob(os.path.join(path, "*.h5")))


def load_acronym(h5_paths, mesh_root, cloud_points: int = 2048, seed: int = 0,
                 split: str = "train") -> GraspDataset:
    """GraspDataset of ACRONYM objects (a directory, one file, or a list of .h5 files)."""
    paths: Sequence[str] = (acronym_files(h5_paths) if isinstance(h5_paths, (str, os.PathLike))
                            else [os.fspath(p) for p in h5_paths])
    if not paths:
        raise ValueError(f"no .h5 files in {h5_paths}")
    recs = [load_acronym_record(p, mesh_root, cloud_points, seed=[seed, i], split=split)[0]
            for i, p in enumerate(paths)]
    return GraspDataset(recs)
