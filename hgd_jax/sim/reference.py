"""Plain-MuJoCo (CPU, ``mujoco.mj_step``, float64) run of the same protocol, as the reference.

Same scene, same hand motion (:mod:`hgd_jax.sim.trajectory`), same thresholds as the
MJX check, one grasp at a time; the object is built without layout padding.  Finger
"touch" uses ``mujoco.mj_geomDistance`` between each finger's geoms and the object's.
MuJoCo's warnings (an unstable state, ...) go to the ``hgd_jax.sim.mujoco`` logger, not to the
console or ``MUJOCO_LOG.TXT``, and each grasp's count is its ``GraspResult.warnings``
(:mod:`hgd_jax.sim.mujoco_log`).
"""
from __future__ import annotations

import mujoco
import numpy as np

from hgd_jax.shapes import CompoundObject
from hgd_jax.sim import mujoco_log
from hgd_jax.sim.config import COLLISION, NO_CONTACT, SLIPPED, SUCCESS, UNSTABLE, GraspResult, SimConfig, default_config
from hgd_jax.sim.protocol import (SceneIndex, build_mj_model, gravity_dir_gripper, start_object_pose,
                                  validate_poses)
from hgd_jax.sim.trajectory import hand_motion, motion_time


def _quat_angle(q1, q2) -> float:
    return float(2.0 * np.arccos(np.clip(abs(np.dot(q1, q2)), 0.0, 1.0)))


def _finger_dist(m, d, geoms, obj_geoms, distmax) -> float:
    fromto = np.zeros(6)
    return min(mujoco.mj_geomDistance(m, d, int(g), int(o), distmax, fromto) for g in geoms for o in obj_geoms)


def _mat_to_quat(mat) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat).reshape(9))
    return q


def _run_one(m, d, idx: SceneIndex, cfg: SimConfig, pos, quat, gdir) -> dict:
    mujoco.mj_resetData(m, d)
    d.qpos[idx.obj_qpos:idx.obj_qpos + 3] = pos
    d.qpos[idx.obj_qpos + 3:idx.obj_qpos + 7] = quat
    d.qpos[idx.finger_qpos] = 0.04
    mujoco.mj_forward(m, d)
    pen = max(0.0, -min((d.contact.dist[i] for i in range(d.ncon)), default=np.inf))
    out = dict(outcome=COLLISION, displacement_closing=0.0, rotation_closing=0.0, displacement_shaking=0.0,
               rotation_shaking=0.0, penetration=pen, opening=0.08, warnings=0)
    if pen > cfg.collision_depth:
        return out
    com0, q0 = d.xipos[idx.obj_body].copy(), d.xquat[idx.obj_body].copy()
    mass = m.body_mass[idx.obj_body]
    distmax = 10 * cfg.touch_dist

    def touches():
        dl = _finger_dist(m, d, idx.left_geoms, idx.object_geoms, distmax)
        dr = _finger_dist(m, d, idx.right_geoms, idx.object_geoms, distmax)
        return dl < cfg.touch_dist and dr < cfg.touch_dist

    def rel():
        r_h, p_h = d.xmat[idx.hand_body].reshape(3, 3), d.xpos[idx.hand_body]
        return r_h.T @ (d.xipos[idx.obj_body] - p_h), _mat_to_quat(r_h.T @ d.xmat[idx.obj_body].reshape(3, 3))

    def phase(n_ticks, gravity_on) -> float:
        d.xfrc_applied[:] = 0.0
        if gravity_on:
            d.xfrc_applied[idx.obj_body, :3] = mass * cfg.gravity * gdir
        d.ctrl[:] = -1.0
        vmax, ever = 0.0, False
        fingers = set(idx.left_geoms.tolist()) | set(idx.right_geoms.tolist())
        for i in range(n_ticks):
            for k in range(cfg.substeps):
                t = (i * cfg.substeps + k) * cfg.timestep
                p, v = hand_motion(t, -gdir, cfg) if gravity_on else (np.zeros(6), np.zeros(6))
                d.qpos[idx.hand_qpos] = p
                d.qvel[idx.hand_dof] = v
                mujoco.mj_step(m, d)
            ever = ever or any(d.contact.dist[c] < 0 and (int(d.contact.geom1[c]) in fingers
                                                           or int(d.contact.geom2[c]) in fingers)
                               for c in range(d.ncon))
            sp = float(np.linalg.norm(d.qvel[idx.obj_dof:idx.obj_dof + 3]))
            # MuJoCo resets the state itself on a bad acceleration: treat that as unstable
            bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
            vmax = max(vmax, sp if (np.isfinite(sp) and not bad) else np.inf)
            if not np.isfinite(vmax):
                break
        mujoco.mj_forward(m, d)
        return vmax, ever

    v1, touched = phase(cfg.n_ticks(cfg.close_time), False)
    finite = np.all(np.isfinite(d.qpos))
    held_close = finite and touches()
    out["opening"] = float(np.sum(d.qpos[idx.finger_qpos]))
    out["displacement_closing"] = float(np.linalg.norm(d.xipos[idx.obj_body] - com0))
    out["rotation_closing"] = _quat_angle(q0, d.xquat[idx.obj_body])
    rc1, rq1 = rel()
    v2 = phase(cfg.n_ticks(motion_time(cfg)), True)[0] if finite else np.inf
    finite = finite and np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    held_end = finite and touches()
    rc2, rq2 = rel()
    out["displacement_shaking"] = float(np.linalg.norm(rc2 - rc1))
    out["rotation_shaking"] = _quat_angle(rq1, rq2)
    if not finite or max(v1, v2) > cfg.max_speed:
        out["outcome"] = UNSTABLE
    elif not held_close:
        out["outcome"] = SLIPPED if touched else NO_CONTACT
    else:
        kept = (held_end and out["displacement_shaking"] <= cfg.slip_distance
                and out["rotation_shaking"] <= cfg.slip_angle)
        out["outcome"] = SUCCESS if kept else SLIPPED
    return out


def reference_check(obj: CompoundObject, poses, config: SimConfig | None = None) -> GraspResult:
    """Outcomes of grasps ``poses`` (B, 4, 4; object frame, metres) on ``obj`` with plain MuJoCo."""
    cfg = config or default_config()
    p = validate_poses(poses)
    m = build_mj_model(obj, cfg, None)
    d = mujoco.MjData(m)
    idx = SceneIndex(m)
    pos, quat = start_object_pose(p)
    gdir = gravity_dir_gripper(p, cfg)
    rows = []
    with mujoco_log.routed() as count:
        for b in range(len(p)):
            before = count.n
            rows.append(_run_one(m, d, idx, cfg, pos[b], quat[b], gdir[b]))
            rows[-1]["warnings"] = count.n - before
    ints = ("outcome", "warnings")
    return GraspResult(**{k: np.array([r[k] for r in rows], np.int32 if k in ints else np.float64).reshape(len(rows))
                          for k in GraspResult._fields})
