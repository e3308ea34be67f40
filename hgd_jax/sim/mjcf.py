"""MJCF of the floating Franka hand in the ACRONYM gripper frame, and scene assembly.

Gripper frame (metres): origin at the hand base, +z approach, fingers close along x
(:mod:`hgd_jax.gripper`).  The scene's world frame is the gripper frame at the start
pose H, so the hand starts at the identity and the object starts at H^-1.

Hand (primitive boxes only, sized from the Franka hand's public description):
- palm: box x +-0.102, y +-0.024, z 0.004..0.056;
- each finger (body at z = 0.0584, prismatic joint along x, 0..0.04 m, 0.04 = open):
  pad box x q..q+0.0152, y +-0.00875, z 0.0954..0.1119 (pad centre z = 0.1037, the
  inner face at |x| = q, so 0.04 m when open, tips at 0.112); knuckle box
  x q+0.009..q+0.026, y +-0.011, z 0.0584..0.0944.
- six kinematic joints (3 slides along the gripper axes, then 3 hinges about the
  gripper axes through the grasp centre (0, 0, 0.1034)) that the protocol drives by
  setting their position and velocity every step (an infinitely stiff floating hand).
Finger actuation: a motor per finger pushing closed with ``grip_force`` N (bounded,
not teleporting); joint damping ``finger_damping`` N s/m limits the closing speed.
Contacts: only hand-object pairs (contype/conaffinity), condim 4 by default, pyramidal cone;
the hand's friction is low so each contact uses the object's friction (MuJoCo takes
the max of the two).
"""
from __future__ import annotations

from hgd_jax import gripper
from hgd_jax.sim.config import SimConfig

HAND_JOINTS = ("hand_x", "hand_y", "hand_z", "hand_rx", "hand_ry", "hand_rz")
FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_BODY_Z = 0.0584  # m
PALM_HALF = (0.102, 0.024, 0.026)  # m
PALM_POS = (0.0, 0.0, 0.030)
PAD_HALF = (0.0076, 0.00875, 0.00825)
PAD_POS = (0.00758, 0.0, 0.04525)  # in the finger body frame
KNUCKLE_HALF = (0.0085, 0.011, 0.018)
KNUCKLE_POS = (0.0175, 0.0, 0.018)
HAND_GEOMS = ("palm", "left_pad", "left_knuckle", "right_pad", "right_knuckle")
LEFT_GEOMS = ("left_pad", "left_knuckle")
RIGHT_GEOMS = ("right_pad", "right_knuckle")


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def hand_xml(cfg: SimConfig) -> str:
    """The hand's <body> element (gripper frame, metres)."""
    gc = _f(gripper.GRASP_CENTER)
    col = (f'contype="1" conaffinity="0" condim="{cfg.condim}" friction="0.01 0.0001 0.0001" '
           f'solref="{_f(cfg.contact_solref)}" solimp="{_f(cfg.contact_solimp)}"')
    fingers = []
    for side, quat in (("left", "1 0 0 0"), ("right", "0 0 0 1")):
        fingers.append(f"""
      <body name="{side}_finger" pos="0 0 {FINGER_BODY_Z}" quat="{quat}">
        <inertial mass="0.015" pos="0.01 0 0.03" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
        <joint name="finger_{side}" type="slide" axis="1 0 0" range="0 {gripper.FINGER_TRAVEL}" limited="true"
               damping="{cfg.finger_damping:.9g}" armature="{cfg.finger_armature:.9g}"
               solreflimit="{_f(cfg.contact_solref)}" solimplimit="{_f(cfg.contact_solimp)}"/>
        <geom name="{side}_pad" type="box" size="{_f(PAD_HALF)}" pos="{_f(PAD_POS)}" {col}/>
        <geom name="{side}_knuckle" type="box" size="{_f(KNUCKLE_HALF)}" pos="{_f(KNUCKLE_POS)}" {col}/>
      </body>""")
    arm = f'armature="{cfg.hand_armature:.9g}" damping="0" limited="false"'
    return f"""
    <body name="hand" pos="0 0 0">
      <inertial mass="0.73" pos="0 0 0.03" diaginertia="0.0025 0.001 0.0017"/>
      <joint name="hand_x" type="slide" axis="1 0 0" {arm}/>
      <joint name="hand_y" type="slide" axis="0 1 0" {arm}/>
      <joint name="hand_z" type="slide" axis="0 0 1" {arm}/>
      <joint name="hand_rx" type="hinge" axis="1 0 0" pos="{gc}" {arm}/>
      <joint name="hand_ry" type="hinge" axis="0 1 0" pos="{gc}" {arm}/>
      <joint name="hand_rz" type="hinge" axis="0 0 1" pos="{gc}" {arm}/>
      <geom name="palm" type="box" size="{_f(PALM_HALF)}" pos="{_f(PALM_POS)}" {col}/>{''.join(fingers)}
    </body>"""


def _contact_budget_xml(cfg: SimConfig) -> str:
    """MJX's contact caps as custom numerics (plain MuJoCo keeps them as data only)."""
    caps = [(k, int(getattr(cfg, k))) for k in ("max_geom_pairs", "max_contact_points") if getattr(cfg, k) != -1]
    if not caps:
        return ""
    rows = "".join(f'\n    <numeric name="{k}" data="{v}"/>' for k, v in caps)
    return f"\n  <custom>{rows}\n  </custom>"


def scene_xml(cfg: SimConfig, object_assets: str, object_body: str) -> str:
    """Full MJCF: options, hand, one free object body (gravity is applied by the protocol)."""
    return f"""<mujoco model="hgd_grasp_check">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep:.9g}" iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}"
          gravity="0 0 0" integrator="Euler" cone="pyramidal" solver="Newton" jacobian="dense">
    <flag warmstart="enable" multiccd="{'enable' if cfg.multiccd else 'disable'}"/>
  </option>
  <asset>{object_assets}
  </asset>{_contact_budget_xml(cfg)}
  <worldbody>{hand_xml(cfg)}{object_body}
  </worldbody>
  <actuator>
    <motor name="finger_left" joint="finger_left" gear="{cfg.grip_force:.9g}" ctrlrange="-1 1"/>
    <motor name="finger_right" joint="finger_right" gear="{cfg.grip_force:.9g}" ctrlrange="-1 1"/>
  </actuator>
</mujoco>"""
