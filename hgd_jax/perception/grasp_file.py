"""Grasp files: Franka grasps written for a robot, as JSON or npz, in a named frame.

Format ``hgd_jax.grasps`` version 1.  One file holds N grasps of one object in one frame
(``"object"``, ``"camera"`` or ``"base"``, :mod:`hgd_jax.perception.frames`).  Units: metres.

Gripper frame (Franka / panda hand, ACRONYM convention, :mod:`hgd_jax.gripper`): origin
at the hand base (the flange side of the hand), +z the approach direction, the fingers
close along x, y = z x x; the grasp centre between the finger pads is 0.1034 m along +z.
The hand is symmetric under a half turn about its approach axis.

Per grasp (JSON: one object per grasp in ``"grasps"``; npz: one array per field, first axis N):

====================  =========  =================================================================
field                 shape      meaning
====================  =========  =================================================================
position              (3,)       gripper origin (hand base) in the file's frame [m]
quaternion_wxyz       (4,)       gripper orientation in the file's frame: unit quaternion, scalar
                                 first (w, x, y, z), Hamilton convention, w >= 0; it rotates
                                 gripper-frame vectors into the file's frame
approach_axis         (3,)       gripper +z in the file's frame (unit): the direction of motion
                                 onto the object
closing_axis          (3,)       gripper +x in the file's frame (unit): the line the fingers
                                 close along (its sign is free: the hand's half-turn symmetry)
grasp_center          (3,)       point between the finger pads: position + 0.1034 m * approach [m]
opening_width         ()         jaw opening to command before closing [m] (0 .. 0.08)
pregrasp_offset       ()         distance to back off along -approach for the pre-grasp [m]
pregrasp_position     (3,)       position - pregrasp_offset * approach_axis [m]
score                 ()         the sampler's guidance loss (lower is better; NaN: none)
outcome               ()         simulated outcome: "success", "collision", "no_contact",
                                 "slipped", "unstable" (:mod:`hgd_jax.sim`) or "unchecked"
====================  =========  =================================================================

The header (JSON top level; npz member ``header``, a JSON string) holds ``format``,
``version``, ``frame``, ``units`` ("m"), ``quaternion`` ("wxyz"), ``gripper``, ``object``
(a name or null), ``score`` (what the score means) and ``frame_from_object`` (the (4, 4)
transform from the object frame into the file's frame, or null).

:func:`read_grasps` validates every field (shapes, finite values, unit quaternions, axes
that agree with the quaternion, derived fields that agree with the pose, known frame and
outcomes) and raises :class:`hgd_jax.files.FileFormatError` naming the file.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from hgd_jax import files, gripper, se3
from hgd_jax.atomic import atomic_write, atomic_write_text
from hgd_jax.perception.frames import FRAMES

FORMAT = "hgd_jax.grasps"
VERSION = 1
WHAT = "grasp file (hgd_jax.grasps)"
UNCHECKED = "unchecked"
OUTCOMES = ("success", "collision", "no_contact", "slipped", "unstable", UNCHECKED)  # sim's codes 0..4, then none
DEFAULT_PREGRASP_OFFSET = 0.1  # m
SCORE_MEANING = "guidance loss of hgd_jax.sample (lower is better)"
GRIPPER = "franka_panda (ACRONYM frame: origin at the hand base, +z approach, fingers close along x)"
FIELDS = ("position", "quaternion_wxyz", "approach_axis", "closing_axis", "grasp_center", "opening_width",
          "pregrasp_offset", "pregrasp_position", "score", "outcome")
_TOL = 1e-4  # agreement of derived fields, unit norms (m or unitless)


class GraspSet(NamedTuple):
    """Grasps as read from (or to be written to) a file; N grasps, NumPy arrays.

    poses (N, 4, 4): gripper -> ``frame``, metres.  frame: the frame's name.
    opening_width (N,) [m]; pregrasp_offset (N,) [m]; score (N,) (NaN: none);
    outcome (N,) str; object: name or None; frame_from_object (4, 4) or None.
    """

    poses: np.ndarray
    frame: str
    opening_width: np.ndarray
    pregrasp_offset: np.ndarray
    score: np.ndarray
    outcome: np.ndarray
    object: str | None = None
    frame_from_object: np.ndarray | None = None

    @property
    def pregrasp_poses(self) -> np.ndarray:
        """(N, 4, 4) the poses moved back by pregrasp_offset along their approach axes."""
        p = self.poses.copy()
        p[:, :3, 3] -= self.pregrasp_offset[:, None] * p[:, :3, 2]
        return p


def outcome_names(codes) -> np.ndarray:
    """Simulator outcome codes (N,) int (:data:`hgd_jax.sim.SUCCESS` ...) -> names (N,) str."""
    codes = np.asarray(codes)
    if codes.size and (codes.min() < 0 or codes.max() >= len(OUTCOMES) - 1):
        raise ValueError(f"outcome codes must be in 0..{len(OUTCOMES) - 2}, got {sorted(set(codes.tolist()))}")
    return np.asarray(OUTCOMES, dtype=object)[codes.astype(int)].astype(str)


def grasp_set(poses, frame: str, *, opening_width=gripper.MAX_OPENING, pregrasp_offset=DEFAULT_PREGRASP_OFFSET,
              score=None, outcome=None, object_name: str | None = None, frame_from_object=None) -> GraspSet:
    """A checked :class:`GraspSet`.  poses (N, 4, 4) gripper -> ``frame`` [m]; opening_width and
    pregrasp_offset scalars or (N,) [m]; score (N,) or None; outcome (N,) names, int codes of
    :mod:`hgd_jax.sim`, or None (all "unchecked").  ValueError on bad input."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {poses.shape}")
    n = len(poses)
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if n and not np.all(np.asarray(se3.is_rigid(jnp.asarray(poses, jnp.float32), atol=1e-3))):
        raise ValueError("poses must be finite rigid transforms")
    width = np.broadcast_to(np.asarray(opening_width, np.float64), (n,)).copy()
    offset = np.broadcast_to(np.asarray(pregrasp_offset, np.float64), (n,)).copy()
    if not (np.all(np.isfinite(width)) and np.all(width >= 0) and np.all(width <= gripper.MAX_OPENING + 1e-9)):
        raise ValueError(f"opening_width must be in [0, {gripper.MAX_OPENING}] m")
    if not (np.all(np.isfinite(offset)) and np.all(offset >= 0)):
        raise ValueError("pregrasp_offset must be finite and >= 0 m")
    score = np.full(n, np.nan) if score is None else np.asarray(score, np.float64).reshape(-1)
    if score.shape != (n,):
        raise ValueError(f"score must have shape ({n},), got {score.shape}")
    if outcome is None:
        outcome = np.full(n, UNCHECKED)
    else:
        outcome = np.asarray(outcome)
        outcome = outcome_names(outcome) if np.issubdtype(outcome.dtype, np.integer) else outcome.astype(str)
    if outcome.shape != (n,) or not set(outcome.tolist()) <= set(OUTCOMES):
        raise ValueError(f"outcome must be ({n},) names from {OUTCOMES} or sim codes")
    ffo = None if frame_from_object is None else np.asarray(frame_from_object, np.float64)
    if ffo is not None and (ffo.shape != (4, 4) or not bool(se3.is_rigid(jnp.asarray(ffo, jnp.float32), 1e-3))):
        raise ValueError("frame_from_object must be a rigid (4, 4) transform")
    return GraspSet(poses, frame, width, offset, score, outcome, object_name, ffo)


def _matrix_to_wxyz(rot: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 4) unit quaternions wxyz with w >= 0, float64."""
    if len(rot) == 0:
        return np.zeros((0, 4))
    xyzw = Rotation.from_matrix(rot).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    if len(q) == 0:
        return np.zeros((0, 3, 3))
    return Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], -1)).as_matrix()


def _fields(gs: GraspSet) -> dict[str, np.ndarray]:
    pos = gs.poses[:, :3, 3]
    quat = _matrix_to_wxyz(gs.poses[:, :3, :3])
    rot = _wxyz_to_matrix(quat)  # the nearest rotation: every field agrees with the quaternion exactly
    approach, closing = rot[:, :, 2], rot[:, :, 0]
    return {"position": pos, "quaternion_wxyz": quat, "approach_axis": approach, "closing_axis": closing,
            "grasp_center": pos + gripper.GRASP_CENTER[2] * approach, "opening_width": gs.opening_width,
            "pregrasp_offset": gs.pregrasp_offset, "pregrasp_position": pos - gs.pregrasp_offset[:, None] * approach,
            "score": gs.score, "outcome": gs.outcome}


def _header(gs: GraspSet) -> dict:
    return {"format": FORMAT, "version": VERSION, "frame": gs.frame, "units": "m", "quaternion": "wxyz",
            "gripper": GRIPPER, "grasp_center_offset": float(gripper.GRASP_CENTER[2]), "object": gs.object,
            "score": SCORE_MEANING,
            "frame_from_object": None if gs.frame_from_object is None else gs.frame_from_object.tolist(),
            "num_grasps": len(gs.poses)}


def _kind(path) -> str:
    suffix = Path(os.fspath(path)).suffix.lower()
    if suffix not in (".json", ".npz"):
        raise ValueError(f"grasp files end in .json or .npz, got {os.fspath(path)!r}")
    return suffix[1:]


def write_grasps(path, grasps: GraspSet) -> str:
    """Write ``grasps`` (a :class:`GraspSet`, see :func:`grasp_set`) to ``path`` (.json or .npz),
    atomically.  Returns the path."""
    if not isinstance(grasps, GraspSet):
        raise ValueError(f"grasps must be a GraspSet (see grasp_set), got {type(grasps).__name__}")
    kind = _kind(path)
    fields = _fields(grasps)
    header = _header(grasps)
    if kind == "json":
        def value(k, i):
            v = fields[k][i]
            if k == "outcome":
                return str(v)
            if k == "score":
                return None if not np.isfinite(v) else float(v)
            return float(v) if np.ndim(v) == 0 else [float(x) for x in v]
        rows = [{k: value(k, i) for k in FIELDS} for i in range(len(grasps.poses))]
        return atomic_write_text(path, json.dumps({**header, "grasps": rows}, indent=1) + "\n")
    arrays = {k: (v.astype("U16") if k == "outcome" else np.asarray(v, np.float64)) for k, v in fields.items()}
    arrays["header"] = np.asarray(json.dumps(header))

    def write(f):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        f.write(buf.getvalue())
    return atomic_write(path, write)


def _bad(path, problem: str):
    return files.FileFormatError(path, WHAT, problem)


def _array(path, raw, key: str, shape: tuple) -> np.ndarray:
    try:
        a = np.asarray(raw, np.float64)
    except (TypeError, ValueError):
        raise _bad(path, f"field {key!r} is not numeric") from None
    if a.size == 0 and shape[0] == 0:
        a = a.reshape(shape)
    if a.shape != shape:
        raise _bad(path, f"field {key!r} has shape {a.shape}, expected {shape}")
    return a


def read_grasps(path) -> GraspSet:
    """Read and validate a grasp file (.json or .npz): a :class:`GraspSet` in the file's frame.

    FileNotFoundError when missing; :class:`hgd_jax.files.FileFormatError` (naming the file)
    when it is not a valid ``hgd_jax.grasps`` file."""
    kind = _kind(path)
    if kind == "json":
        doc = files.read_json(path, WHAT)
        if not isinstance(doc, dict):
            raise _bad(path, "the top level is not an object")
        header = doc
        rows = doc.get("grasps")
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise _bad(path, "no list of grasp objects under 'grasps'")
        for i, r in enumerate(rows):
            missing = [k for k in FIELDS if k not in r]
            if missing:
                raise _bad(path, f"grasp {i} has no field {missing[0]!r}")
        raw = {k: [r[k] for r in rows] for k in FIELDS}
        raw["score"] = [np.nan if v is None else v for v in raw["score"]]
    else:
        arrays = files.read_npz(path, WHAT)
        if "header" not in arrays:
            raise _bad(path, "no field 'header'")
        try:
            header = json.loads(str(arrays["header"]))
        except (ValueError, TypeError) as e:
            raise _bad(path, f"header is not JSON ({e})") from None
        if not isinstance(header, dict):
            raise _bad(path, "header is not a JSON object")
        raw = {k: files.field(arrays, k, path, WHAT) for k in FIELDS}
    if header.get("format") != FORMAT:
        raise _bad(path, f"format is {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("version") != VERSION:
        raise _bad(path, f"version {header.get('version')!r} is not supported (this reader reads {VERSION})")
    frame = header.get("frame")
    if frame not in FRAMES:
        raise _bad(path, f"frame {frame!r} is not one of {FRAMES}")
    if header.get("quaternion") != "wxyz" or header.get("units") != "m":
        raise _bad(path, "quaternion convention must be 'wxyz' and units 'm'")
    n = len(raw["position"]) if hasattr(raw["position"], "__len__") else -1
    if n < 0 or header.get("num_grasps", n) != n:
        raise _bad(path, f"num_grasps {header.get('num_grasps')!r} differs from the {n} grasps stored")
    vec = {k: _array(path, raw[k], k, (n, 3)) for k in ("position", "approach_axis", "closing_axis", "grasp_center",
                                                        "pregrasp_position")}
    quat = _array(path, raw["quaternion_wxyz"], "quaternion_wxyz", (n, 4))
    scal = {k: _array(path, raw[k], k, (n,)) for k in ("opening_width", "pregrasp_offset", "score")}
    for k, a in {**vec, "quaternion_wxyz": quat, "opening_width": scal["opening_width"],
                 "pregrasp_offset": scal["pregrasp_offset"]}.items():
        if not np.all(np.isfinite(a)):
            raise _bad(path, f"field {k!r} holds NaN or inf")
    if np.any(np.isinf(scal["score"])):
        raise _bad(path, "field 'score' holds inf")
    outcome = np.asarray(raw["outcome"]).astype(str) if n else np.zeros(0, "U16")
    if outcome.shape != (n,) or not set(outcome.tolist()) <= set(OUTCOMES):
        raise _bad(path, f"field 'outcome' must hold {n} names from {OUTCOMES}")
    if n and np.abs(np.linalg.norm(quat, axis=-1) - 1).max() > _TOL:
        raise _bad(path, "quaternion_wxyz is not a unit quaternion")
    rot = _wxyz_to_matrix(quat)
    poses = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    poses[:, :3, :3], poses[:, :3, 3] = rot, vec["position"]
    checks = (("approach_axis", rot[:, :, 2]), ("closing_axis", rot[:, :, 0]),
              ("grasp_center", vec["position"] + gripper.GRASP_CENTER[2] * rot[:, :, 2]),
              ("pregrasp_position", vec["position"] - scal["pregrasp_offset"][:, None] * rot[:, :, 2]))
    for k, want in checks:
        if n and np.abs(vec[k] - want).max() > _TOL:
            raise _bad(path, f"field {k!r} disagrees with position and quaternion_wxyz")
    if np.any(scal["opening_width"] < 0) or np.any(scal["opening_width"] > gripper.MAX_OPENING + 1e-6):
        raise _bad(path, f"opening_width outside [0, {gripper.MAX_OPENING}] m")
    if np.any(scal["pregrasp_offset"] < 0):
        raise _bad(path, "pregrasp_offset is negative")
    ffo = header.get("frame_from_object")
    if ffo is not None:
        ffo = _array(path, ffo, "frame_from_object", (4, 4))
        if not np.all(np.isfinite(ffo)) or not bool(se3.is_rigid(jnp.asarray(ffo, jnp.float32), 1e-3)):
            raise _bad(path, "frame_from_object is not a rigid (4, 4) transform")
    name = header.get("object")
    if name is not None and not isinstance(name, str):
        raise _bad(path, "object must be a name or null")
    return GraspSet(poses, frame, scal["opening_width"], scal["pregrasp_offset"], scal["score"], outcome, name, ffo)
