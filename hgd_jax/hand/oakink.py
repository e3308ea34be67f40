"""OakInk-Shape grasp files (``hand_param.pkl``) and OakInk's object-frame convention.

``shape/oakink_shape_v2/{cat}/{obj_id}/{grasp_id}/hand_param.pkl`` is a pickled dict
with ``pose`` (48,) axis-angle (root + 15 joints, flat hand mean), ``shape`` (10,) and
``tsl`` (3,), metres, in the object frame.  The object frame is the mesh's own frame
shifted so that the centre of its axis-aligned bounding box, ``(min + max) / 2``, is the
origin.  The hand is MANO(pose, shape) centred on its wrist joint, plus ``tsl``
(``hgd_jax.hand.forward(..., center_on_wrist=True)``, the default).
"""
from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from hgd_jax import files
from hgd_jax.hand.mano import ManoParams, mano_params

HAND_PARAM_KEYS = ("pose", "shape", "tsl")
HAND_PARAM_WHAT = "OakInk hand_param pickle"


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays only (no arbitrary code)."""

    def find_class(self, module, name):
        if module.split(".")[0] == "numpy" or (module == "collections" and name == "OrderedDict"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"hand_param.pkl may hold numpy arrays only, found {module}.{name}")


def load_hand_param(path: str | os.PathLike, strict: bool = True) -> ManoParams:
    """Read an OakInk-Shape ``hand_param.pkl`` -> :class:`ManoParams` (pose, shape, trans).

    Leading singleton axes ((1, 48) ...) are dropped.  ``strict`` rejects keys other than
    pose / shape / tsl; ``strict=False`` ignores them.  FileNotFoundError if missing,
    :class:`hgd_jax.files.FileFormatError` (a ValueError naming the file) for a malformed one.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"hand_param file not found: {p}")
    data = files.read_pickle(p, _ArrayUnpickler, HAND_PARAM_WHAT, encoding="latin1")
    if not isinstance(data, dict):
        raise files.FileFormatError(p, HAND_PARAM_WHAT, f"expected a dict with keys {HAND_PARAM_KEYS}, got {type(data).__name__}")
    if not strict:
        data = {k: v for k, v in data.items() if k in HAND_PARAM_KEYS}
    missing = [k for k in HAND_PARAM_KEYS if k not in data]
    if missing:
        raise files.FileFormatError(p, HAND_PARAM_WHAT, f"lacks keys {missing}")
    arrays = {}
    for k, v in data.items():
        a = np.asarray(v)
        while a.ndim > 1 and a.shape[0] == 1:
            a = a[0]
        arrays[k] = a
    try:
        return mano_params(arrays)
    except (ValueError, TypeError) as e:
        raise files.FileFormatError(p, HAND_PARAM_WHAT, str(e)) from None


def save_hand_param(path: str | os.PathLike, params: ManoParams | dict) -> Path:
    """Write ``params`` as an OakInk-style ``hand_param.pkl`` (dict of float32 arrays
    ``pose`` (48,), ``shape`` (10,), ``tsl`` (3,)); creates parent folders."""
    if not isinstance(params, ManoParams):
        params = mano_params(params)
    else:
        params = mano_params(pose=params.pose, shape=params.shape, trans=params.trans)
    if np.ndim(params.pose) != 1:
        raise ValueError("save_hand_param writes one hand; got a batch")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    out = {"pose": np.asarray(params.pose, np.float32), "shape": np.asarray(params.shape, np.float32),
           "tsl": np.asarray(params.trans, np.float32)}
    with open(p, "wb") as fh:
        pickle.dump(out, fh, protocol=4)
    return p


def bbox_centre(vertices) -> np.ndarray:
    """Centre (3,) of the axis-aligned bounding box, ``(min + max) / 2``, of (N, 3) points."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"vertices must have shape (N, 3) with N >= 1, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain NaN or inf")
    return 0.5 * (v.min(0) + v.max(0))


def to_object_frame(vertices) -> tuple[np.ndarray, np.ndarray]:
    """Mesh vertices (N, 3) -> (vertices in OakInk's object frame, offset (3,)): the
    bounding-box centre is moved to the origin; ``original = centred + offset``."""
    c = bbox_centre(vertices)
    return np.asarray(vertices, np.float64) - c, c


def load_object_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read an object mesh (any format trimesh reads) into OakInk's object frame:
    (vertices (N, 3) metres, faces (F, 3), offset (3,) that was subtracted)."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"object mesh not found: {p}")
    mesh = trimesh.load(p, force="mesh", process=False)
    v, off = to_object_frame(np.asarray(mesh.vertices))
    return v, np.asarray(mesh.faces), off
