"""The hand motion and phase timing of the protocol, shared by the MJX and plain-MuJoCo runs.

Time ``t`` (s) counts from the end of closing (when gravity turns on).  The hand's
six kinematic joints are (x, y, z slides along the start gripper axes; rx, ry, rz
hinges about the gripper axes through the grasp centre).  ``lift_dir`` is the unit
lift axis in the start gripper frame (= minus gravity).  Works with numpy or jax.numpy
(``xp``).
"""
from __future__ import annotations

import numpy as np

from hgd_jax.sim.config import SimConfig


def hand_motion(t, lift_dir, cfg: SimConfig, xp=np):
    """Positions (6,) and velocities (6,) of the hand joints at time t after closing."""
    tl, ts = cfg.lift_time, cfg.shake_time
    u = xp.asarray(lift_dir)
    in_lift = t < tl
    a = xp.pi * xp.clip(t, 0.0, tl) / tl
    h = xp.where(in_lift, 0.5 * cfg.lift_height * (1.0 - xp.cos(a)), cfg.lift_height)
    dh = xp.where(in_lift, 0.5 * cfg.lift_height * xp.pi / tl * xp.sin(a), 0.0)
    tau = xp.clip(t - tl, 0.0, ts)
    on = (t >= tl) & (t <= tl + ts)
    env, denv = xp.sin(xp.pi * tau / ts), xp.pi / ts * xp.cos(xp.pi * tau / ts)
    w = 2.0 * xp.pi * cfg.shake_frequency
    osc, dosc = xp.sin(w * tau), w * xp.cos(w * tau)
    s = xp.where(on, env * osc, 0.0)
    ds = xp.where(on, denv * osc + env * dosc, 0.0)
    trans = u * (h + cfg.shake_amplitude * s)
    dtrans = u * (dh + cfg.shake_amplitude * ds)
    zero = xp.zeros_like(s)
    rot = xp.stack([zero, cfg.shake_angle * s, zero])
    drot = xp.stack([zero, cfg.shake_angle * ds, zero])
    return xp.concatenate([trans, rot]), xp.concatenate([dtrans, drot])


def motion_time(cfg: SimConfig) -> float:
    """Seconds of lift + shake + hold (gravity on)."""
    return cfg.lift_time + cfg.shake_time + cfg.hold_time
