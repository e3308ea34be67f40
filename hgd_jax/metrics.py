"""Task-oriented grasp success: simulated stability x task compliance.

A grasp is a **task-oriented success** when

1. the simulated check holds (:mod:`hgd_jax.sim` outcome ``SUCCESS``), and
2. it is **task-compliant**: (a) both finger pads touch the demonstrated part and (b) its
   approach axis (gripper +z) is within ``max_angle`` (45 deg) of the demonstrated wrist
   approach (the z column of D_direct, :mod:`hgd_jax.hand.targets`).

(a) uses the object's part labels (the primitives of the
:class:`~hgd_jax.shapes.CompoundObject`), not the guidance loss: each pad's inner face
(a grid of points over the Franka pad, |y| <= 8.75 mm, z 95.4..111.9 mm in the gripper
frame, as in :mod:`hgd_jax.sim.mjcf`) sweeps from the open position (|x| = 40 mm) towards
the grasp centre in ``sweep_step`` steps; the primitive it reaches first (signed distance
below ``contact_tol``) is the one that pad touches when the fingers close.  A pad that
reaches the centre without touching anything touches no part.  The parallel jaw looks
the same after a half turn about its approach axis: the half turn swaps the two pads and
keeps z, so neither (a) nor (b) changes (the verdict is symmetric by construction).

Report the two parts separately and their product (:func:`summarize`).

:func:`region_criterion` is the looser check of the authors' evaluation (the authors'
public code: evaluation thresholds angle < pi/4 and distance < 5 cm): the grasp centre
within 5 cm of P_region and the approach within 45 deg, no part labels.
Benchmarks report it next to the part-label metric, so our numbers can be set beside the
paper's (which used that criterion); it is not the task-oriented success of this module.

Units: metres, radians, object frame; poses (G, 4, 4) map gripper-frame points to
object-frame points.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from hgd_jax import gripper
from hgd_jax.objects.geometry import ObjectSDF
from hgd_jax.shapes import CompoundObject

PAD_OPEN_X = 0.04  # m, inner pad face when open (per finger)
PAD_HALF_Y = 0.00875  # m
PAD_Z = (0.0954, 0.1119)  # m, pad extent along the approach axis


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """max_angle: approach tolerance [rad] (45 deg, the authors' threshold); max_distance:
    grasp centre to P_region for :func:`region_criterion` [m] (5 cm, the authors'); contact_tol:
    a pad touches a primitive when its signed distance falls below this [m]; sweep_step:
    closing resolution [m]; pad_grid: (ny, nz) points over each pad face."""

    max_angle: float = float(np.pi / 4)
    max_distance: float = 0.05
    contact_tol: float = 0.001
    sweep_step: float = 0.001
    pad_grid: tuple[int, int] = (3, 5)


class Compliance(NamedTuple):
    """Per grasp (G,): pad_parts (G, 2) int part index touched by the +x and -x pad (-1:
    none); pads_on_part bool; angle [rad] between approach and demonstrated approach;
    approach_ok bool; compliant bool (pads_on_part & approach_ok)."""

    pad_parts: np.ndarray
    pads_on_part: np.ndarray
    angle: np.ndarray
    approach_ok: np.ndarray
    compliant: np.ndarray


def _pad_face(cfg: MetricConfig) -> np.ndarray:
    ny, nz = cfg.pad_grid
    y, z = np.meshgrid(np.linspace(-PAD_HALF_Y, PAD_HALF_Y, ny), np.linspace(*PAD_Z, nz), indexing="ij")
    return np.stack([y.ravel(), z.ravel()], -1)  # (ny * nz, 2)


def pad_contact_parts(obj: CompoundObject, poses, config: MetricConfig | None = None,
                      sdf: ObjectSDF | None = None) -> np.ndarray:
    """Part index (G, 2) each pad (+x finger, -x finger) touches first while closing
    (index into ``obj.parts``; -1 when it touches nothing)."""
    cfg = MetricConfig() if config is None else config
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    sdf = ObjectSDF(obj) if sdf is None else sdf
    face = _pad_face(cfg)  # (K, 2)
    q = np.arange(PAD_OPEN_X, -1e-9, -cfg.sweep_step)  # (S,) from open to the centre
    out = np.full((len(poses), 2), -1, np.int64)
    for side, sgn in enumerate((1.0, -1.0)):
        local = np.zeros((len(q), len(face), 3))
        local[..., 0] = sgn * q[:, None]
        local[..., 1:] = face[None]
        pts = np.einsum("gij,skj->gski", poses[:, :3, :3], local) + poses[:, None, None, :3, 3]  # (G, S, K, 3)
        d = sdf.per_primitive(pts.reshape(-1, 3)).reshape(len(poses), len(q), len(face), -1)  # (G, S, K, P)
        dmin = d.min(axis=(2, 3))  # (G, S)
        hit = dmin < cfg.contact_tol
        first = np.argmax(hit, 1)  # (G,)
        any_hit = hit.any(1)
        g = np.arange(len(poses))
        at = d[g, first].reshape(len(poses), -1)  # (G, K * P)
        prim = at.argmin(-1) % d.shape[-1]
        out[:, side] = np.where(any_hit, sdf.part_of_primitive[prim], -1)
    return out


def approach_angle(poses, demo_rot) -> np.ndarray:
    """Angle [rad] (G,) between each grasp's approach (+z) and the demonstration's (the z
    column of D_direct (3, 3)).  Unchanged by the gripper's half turn about z."""
    z = np.asarray(poses, float).reshape(-1, 4, 4)[:, :3, 2]
    zd = np.asarray(demo_rot, float)[:, 2]
    c = np.clip(z @ zd / (np.linalg.norm(z, axis=-1) * np.linalg.norm(zd)), -1.0, 1.0)
    return np.arccos(c)


def task_compliance(obj: CompoundObject, poses, part: str, demo_rot, config: MetricConfig | None = None,
                    sdf: ObjectSDF | None = None) -> Compliance:
    """Task compliance of grasps (G, 4, 4) on `obj` for the demonstrated `part` (label) and
    wrist orientation `demo_rot` (3, 3) D_direct (see the module doc)."""
    cfg = MetricConfig() if config is None else config
    if part not in obj.parts:
        raise ValueError(f"{obj.name} has no part {part!r} (parts: {obj.parts})")
    pads = pad_contact_parts(obj, poses, cfg, sdf)
    on = np.all(pads == obj.parts.index(part), -1)
    ang = approach_angle(poses, demo_rot)
    ok = ang <= cfg.max_angle
    return Compliance(pads, on, ang, ok, on & ok)


def region_criterion(poses, point, demo_rot, config: MetricConfig | None = None) -> np.ndarray:
    """The authors' compliance check (G,) bool for grasps (G, 4, 4): grasp centre (between
    the pads, 0.1034 m along +z) within ``max_distance`` of `point` (3,) P_region and the
    approach within ``max_angle`` of `demo_rot`'s (D_direct (3, 3)).  No part labels."""
    cfg = MetricConfig() if config is None else config
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    centre = np.asarray(gripper.grasp_center(poses), float)  # (G, 3)
    dist = np.linalg.norm(centre - np.asarray(point, float), axis=-1)
    return (dist <= cfg.max_distance) & (approach_angle(poses, demo_rot) <= cfg.max_angle)


def task_success(sim_success, compliant) -> np.ndarray:
    """Task-oriented success (G,) bool = simulated success and task compliance."""
    return np.asarray(sim_success, bool) & np.asarray(compliant, bool)


def summarize(sim_success, compliant, groups=None) -> dict:
    """Rates [%] over grasps: ``sim`` (stable in simulation), ``compliant`` (task-compliant),
    ``success`` (both, the task-oriented success rate), ``n``; with `groups` (G,) labels
    (e.g. categories) also ``per_group``: {label: the same dict}."""
    s = np.asarray(sim_success, bool).ravel()
    c = np.asarray(compliant, bool).ravel()
    if s.shape != c.shape:
        raise ValueError(f"sim_success and compliant differ in length: {s.shape} vs {c.shape}")

    def rates(m):
        n = int(m.sum())
        if n == 0:
            return {"n": 0, "sim": float("nan"), "compliant": float("nan"), "success": float("nan")}
        return {"n": n, "sim": 100.0 * float(s[m].mean()), "compliant": 100.0 * float(c[m].mean()),
                "success": 100.0 * float((s & c)[m].mean())}

    out = rates(np.ones_like(s))
    if groups is not None:
        g = np.asarray(groups).ravel()
        if g.shape != s.shape:
            raise ValueError("groups must have one label per grasp")
        out["per_group"] = {str(k): rates(g == k) for k in sorted(set(g.tolist()))}
    return out
