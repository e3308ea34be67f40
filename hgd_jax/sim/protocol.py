"""Batched grasp-success check in MuJoCo MJX (the protocol; see docs/sim.md).

Protocol per grasp H (gripper -> object frame, metres):
1. World = gripper frame at H: the open hand (fingers at 0.04 m) at the identity, the
   object at rest at H^-1, gravity off.  If the hand penetrates the object by more than
   ``collision_depth`` -> COLLISION.
2. Close: both fingers push with ``grip_force`` N for ``close_time`` s (gravity off).
   Unless both fingers touch the object (distance < ``touch_dist``) at the end: if no
   finger ever penetrated it during closing -> NO_CONTACT, else (pushed / squeezed out
   while closing) -> SLIPPED.
3. Gravity on (``gravity_dir`` in the object frame, applied to the object's centre of
   mass), lift by ``lift_height`` against gravity, shake (translation along the lift
   axis and rotation about the gripper y axis through the grasp centre), hold still.
4. Both fingers still touch the object and it moved (relative to the hand) at most
   ``slip_distance`` / turned at most ``slip_angle`` -> SUCCESS, else SLIPPED.  Non-finite states or
   an object faster than ``max_speed`` -> UNSTABLE (checked before 2-4's codes).

Two entry points share one traced function (:func:`_check_core`):

- :func:`make_check_fn` -> ``check(obj_index, poses) -> GraspResult``: pure JAX, no host
  work per call, callable inside ``jax.jit`` / ``jax.vmap`` / ``lax`` code; no value checks
  (a traced function cannot raise on values: out-of-range indices are clamped by JAX's
  gather, non-rigid poses simulate whatever they describe).
- :class:`GraspChecker` (``make_checker``): validates with NumPy, then runs the same function
  jitted in padded chunks on the host (``check``), optionally skipping collisions.

The per-object model fields are stacked (same-structure models,
:class:`hgd_jax.sim.objects.Layout`) and gathered per grasp by ``obj_index``, so one
compilation checks many objects x grasps.  MJX internals: :mod:`hgd_jax.sim.mjx_adapter` only.
"""
from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hgd_jax import se3
from hgd_jax.shapes import CompoundObject
from hgd_jax.sim import cpu_deadlock, mjcf, mjx_adapter, mujoco_log, objects
from hgd_jax.sim.config import (COLLISION, NO_CONTACT, SLIPPED, SUCCESS, UNSTABLE, GraspResult, SimConfig,
                                default_config)
from hgd_jax.sim.mjx_adapter import mjx
from hgd_jax.sim.trajectory import hand_motion, motion_time


# --- input checks ------------------------------------------------------------------------

def validate_poses(poses) -> np.ndarray:
    """(B, 4, 4) finite rigid transforms -> float64 numpy array, else ValueError."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 2 and p.shape == (4, 4):
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (B, 4, 4), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.where(~np.all(np.isfinite(p), axis=(1, 2)))[0]
        raise ValueError(f"poses contain NaN/inf (grasps {bad[:10].tolist()})")
    rigid = np.asarray(se3.is_rigid(jnp.asarray(p), atol=1e-3))
    if not np.all(rigid):
        bad = np.where(~rigid)[0]
        raise ValueError(f"poses must be rigid transforms (orthonormal R, det +1, last row 0 0 0 1); "
                         f"grasps {bad[:10].tolist()} are not")
    return p


def validate_obj_index(obj_index, n_grasps: int, n_objects: int) -> np.ndarray:
    """``obj_index`` (B,) ints in [0, n_objects) (a scalar: every grasp) -> int numpy array, else ValueError."""
    oi = np.asarray(obj_index)
    if oi.ndim == 0:
        oi = np.full(n_grasps, oi)
    if oi.shape != (n_grasps,) or not np.issubdtype(oi.dtype, np.integer):
        raise ValueError(f"obj_index must be an int array of shape ({n_grasps},), got {oi.shape} {oi.dtype}")
    if np.any((oi < 0) | (oi >= n_objects)):
        raise ValueError(f"obj_index must lie in [0, {n_objects})")
    return oi


def start_object_pose(poses, xp=np):
    """Object position (..., 3) m and quaternion wxyz (..., 4) in the start gripper frame (H^-1)
    of poses H (..., 4, 4); ``xp`` numpy (float64 out) or jax.numpy (traceable)."""
    r, t = poses[..., :3, :3], poses[..., :3, 3]
    rt = xp.swapaxes(r, -1, -2)
    pos = -xp.einsum("...ij,...j->...i", rt, t)
    quat = se3.matrix_to_quat(jnp.asarray(rt)) if xp is jnp else np.asarray(se3.matrix_to_quat(jnp.asarray(rt)),
                                                                            np.float64)
    return pos, quat


def gravity_dir_gripper(poses, cfg: SimConfig, xp=np):
    """Unit gravity direction (..., 3) in the start gripper frame: R^T g_obj."""
    return xp.einsum("...ji,j->...i", poses[..., :3, :3], xp.asarray(cfg.gravity_dir, poses.dtype))


# --- model building ----------------------------------------------------------------------

def build_mj_model(obj: CompoundObject, cfg: SimConfig, layout: objects.Layout | None = None) -> mujoco.MjModel:
    """Compile the scene (hand + ``obj``) as a plain MuJoCo model (compiler warnings go to
    :mod:`hgd_jax.sim.mujoco_log`'s logger)."""
    assets, body = objects.object_xml(obj, cfg, layout)
    with mujoco_log.routed():
        return mujoco.MjModel.from_xml_string(mjcf.scene_xml(cfg, assets, body))


class SceneIndex:
    """Addresses (qpos / dof / body / geom ids) shared by every model of one layout."""

    def __init__(self, m: mujoco.MjModel):
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
        self.hand_qpos = np.array([m.jnt_qposadr[jid(n)] for n in mjcf.HAND_JOINTS])
        self.hand_dof = np.array([m.jnt_dofadr[jid(n)] for n in mjcf.HAND_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[jid(n)] for n in mjcf.FINGER_JOINTS])
        self.finger_dof = np.array([m.jnt_dofadr[jid(n)] for n in mjcf.FINGER_JOINTS])
        self.obj_qpos = int(m.jnt_qposadr[jid("object")])
        self.obj_dof = int(m.jnt_dofadr[jid("object")])
        self.obj_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self.hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.left_geoms = np.array([gid(n) for n in mjcf.LEFT_GEOMS])
        self.right_geoms = np.array([gid(n) for n in mjcf.RIGHT_GEOMS])
        self.hand_geoms = np.array([gid(n) for n in mjcf.HAND_GEOMS])
        self.object_geoms = np.where(m.geom_bodyid == self.obj_body)[0]


def stack_models(mx_list: list) -> tuple[object, object]:
    """Stack same-structure MJX models: (stacked model, per-leaf bool 'varies' pytree).

    Convex-hull arrays are padded with duplicates to common shapes first
    (:func:`hgd_jax.sim.mjx_adapter.pad_convex_meshes`); leaves equal across all models stay
    unstacked.  Static (numpy) fields are taken from the first model - they agree for one
    layout except for mesh data that MJX only reads at put_model.
    """
    mx_list = mjx_adapter.pad_convex_meshes(mx_list)
    leaves0, treedef = jax.tree_util.tree_flatten(mx_list[0])
    all_leaves = [jax.tree_util.tree_leaves(m) for m in mx_list]
    if any(len(lv) != len(leaves0) for lv in all_leaves):
        raise ValueError("models do not share one structure (different geom layouts?)")
    stacked, varies = [], []
    for j, l0 in enumerate(leaves0):
        col = [np.asarray(lv[j]) for lv in all_leaves]
        if any(c.shape != col[0].shape or c.dtype != col[0].dtype for c in col):
            raise ValueError(f"model leaf {j} differs in shape across objects: {[c.shape for c in col][:4]}")
        same = all(np.array_equal(c, col[0]) for c in col[1:])
        stacked.append(l0 if same else jnp.asarray(np.stack(col)))
        varies.append(not same)
    return jax.tree_util.tree_unflatten(treedef, stacked), jax.tree_util.tree_unflatten(treedef, varies)


# --- the simulation of one grasp (traced) ----------------------------------------------------

def _quat_angle(q1, q2):
    dot = jnp.abs(jnp.sum(q1 * q2, -1))
    return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


FINGER_OPEN = 0.04  # m, each finger's joint position with the hand open (the Franka's maximum)


def _object_model(model, varies, i):
    """Object i's model from the stacked one: the per-object leaves indexed, the rest shared."""
    return jax.tree_util.tree_map(lambda x, v: x[i] if v else x, model, varies)


def _start_state(m, d0, idx: SceneIndex, obj_pos, obj_quat):
    """The start state (fingers open, object at H^-1) after ``mjx.forward``, and its
    deepest hand-object penetration [m] (>= 0)."""
    qpos = d0.qpos.at[idx.obj_qpos:idx.obj_qpos + 3].set(obj_pos)
    qpos = qpos.at[idx.obj_qpos + 3:idx.obj_qpos + 7].set(obj_quat)
    qpos = qpos.at[jnp.asarray(idx.finger_qpos)].set(FINGER_OPEN)
    d = mjx.forward(m, d0.replace(qpos=qpos, ctrl=jnp.zeros_like(d0.ctrl)))
    return d, jnp.maximum(-jnp.min(mjx_adapter.contact_dist(d)), 0.0)


def _simulate_one(m, d0, idx: SceneIndex, cfg: SimConfig, masks, obj_pos, obj_quat, gdir):
    """Run the protocol for one grasp; returns the per-grasp result fields (traced).

    One ``lax.scan`` over every substep of both phases (closing, then lift / shake / hold
    with gravity on) and one more, so the traced program holds a single ``mjx.step``
    (compiled once; no separate ``mjx.forward``).  ``mjx.step`` runs the forward pass
    (kinematics, contacts) of the state it starts from before integrating, so the data it
    returns carry the contacts and body poses of that start state: the start, the end of
    closing and the end state are read from the steps that start there (the last step's
    integration is discarded).  The hand joints are set to their trajectory before every
    step, as in the plain-MuJoCo reference (:mod:`hgd_jax.sim.reference`)."""
    capped = cfg.max_geom_pairs != -1 or cfg.max_contact_points != -1

    def finger_masks(d):
        """Which contact slots are the left / right finger's: fixed per model, unless a contact
        cap picks the slots' geom pairs anew at every step."""
        if not capped:
            return masks
        geom = mjx_adapter.contact_geom(d)  # (ncon, 2)
        return (jnp.isin(geom, jnp.asarray(idx.left_geoms)).any(1),
                jnp.isin(geom, jnp.asarray(idx.right_geoms)).any(1))

    hq, hd = jnp.asarray(idx.hand_qpos), jnp.asarray(idx.hand_dof)
    fq = jnp.asarray(idx.finger_qpos)
    qpos = d0.qpos.at[idx.obj_qpos:idx.obj_qpos + 3].set(obj_pos)
    qpos = qpos.at[idx.obj_qpos + 3:idx.obj_qpos + 7].set(obj_quat)
    d = d0.replace(qpos=qpos.at[fq].set(FINGER_OPEN), ctrl=-jnp.ones_like(d0.ctrl))
    mass = m.body_mass[idx.obj_body]
    sub = cfg.substeps
    k_close = cfg.n_ticks(cfg.close_time) * sub  # the first substep with gravity on
    k_end = k_close + cfg.n_ticks(motion_time(cfg)) * sub  # one past the last substep

    def touches(d):
        dist = mjx_adapter.contact_dist(d)
        left_mask, right_mask = finger_masks(d)
        dl = jnp.min(jnp.where(left_mask, dist, jnp.inf))
        dr = jnp.min(jnp.where(right_mask, dist, jnp.inf))
        return (dl < cfg.touch_dist) & (dr < cfg.touch_dist)

    def finger_contact(d):
        """Any finger geom in penetrating contact with the object (the step's start contacts)."""
        left_mask, right_mask = finger_masks(d)
        return jnp.any((left_mask | right_mask) & (mjx_adapter.contact_dist(d) < 0.0))

    def rel(d):
        r_h, p_h = d.xmat[idx.hand_body], d.xpos[idx.hand_body]
        com = r_h.T @ (d.xipos[idx.obj_body] - p_h)
        q = se3.matrix_to_quat(r_h.T @ d.xmat[idx.obj_body])
        return com, q

    def read(d, qpos, qvel):
        """What the protocol reads at a state: contacts and poses of ``d`` (as forwarded by
        the step starting there), the finger opening and finiteness of the state it started from."""
        com, q = rel(d)
        return dict(com=d.xipos[idx.obj_body], quat=d.xquat[idx.obj_body], rel_com=com, rel_quat=q,
                    touches=touches(d), opening=jnp.sum(qpos[fq]),
                    finite=jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)),
                    penetration=jnp.maximum(-jnp.min(mjx_adapter.contact_dist(d)), 0.0))

    def obj_speed(d):
        return jnp.linalg.norm(d.qvel[idx.obj_dof:idx.obj_dof + 3])

    def substep(carry, k):
        d, vmax, ever, snaps = carry
        on = k >= k_close  # gravity and the hand's lift / shake / hold trajectory
        pos, vel = hand_motion(jnp.maximum(k - k_close, 0) * cfg.timestep, -gdir, cfg, xp=jnp)
        xfrc = jnp.zeros_like(d.xfrc_applied).at[idx.obj_body, :3].set(jnp.where(on, mass * cfg.gravity, 0.0) * gdir)
        d = d.replace(qpos=d.qpos.at[hq].set(jnp.where(on, pos, 0.0)), qvel=d.qvel.at[hd].set(jnp.where(on, vel, 0.0)),
                      xfrc_applied=xfrc)
        qpos, qvel = d.qpos, d.qvel
        d = mjx.step(m, d)  # (B,) data: contacts and poses of the state it started from
        now = read(d, qpos, qvel)
        snaps = tuple(jax.tree_util.tree_map(lambda new, old, at=at: jnp.where(k == at, new, old), now, snap)
                      for snap, at in zip(snaps, (0, k_close, k_end)))
        tick_end = (k % sub == sub - 1) & (k < k_end)
        vmax = jnp.where(tick_end, jnp.maximum(vmax, obj_speed(d)), vmax)
        ever = ever | (tick_end & (k < k_close) & finger_contact(d))
        return (d, vmax, ever, snaps), None

    blank = jax.tree_util.tree_map(lambda v: jnp.zeros(v.shape, v.dtype), jax.eval_shape(read, d, d.qpos, d.qvel))
    carry = (d, jnp.zeros(()), jnp.zeros((), bool), (blank, blank, blank))
    (_, vmax, touched, (s0, s1, s2)), _ = jax.lax.scan(substep, carry, jnp.arange(k_end + 1))
    penetration, held_close, held_end = s0["penetration"], s1["touches"], s2["touches"]
    finite = s1["finite"] & s2["finite"]
    fast = vmax > cfg.max_speed
    disp_shake, rot_shake = jnp.linalg.norm(s2["rel_com"] - s1["rel_com"]), _quat_angle(s1["rel_quat"], s2["rel_quat"])
    kept = held_end & (disp_shake <= cfg.slip_distance) & (rot_shake <= cfg.slip_angle)
    outcome = jnp.where(
        penetration > cfg.collision_depth, COLLISION,
        jnp.where(~finite | fast, UNSTABLE,
                  jnp.where(~held_close, jnp.where(touched, SLIPPED, NO_CONTACT), jnp.where(kept, SUCCESS, SLIPPED))))
    com0, quat0, com1, quat1, opening = s0["com"], s0["quat"], s1["com"], s1["quat"], s1["opening"]
    sim = lambda x: jnp.where(outcome == COLLISION, 0.0, x)  # collisions are not simulated further
    return dict(
        outcome=outcome.astype(jnp.int32),
        displacement_closing=sim(jnp.linalg.norm(com1 - com0)),
        rotation_closing=sim(_quat_angle(quat0, quat1)),
        displacement_shaking=sim(disp_shake),
        rotation_shaking=sim(rot_shake),
        penetration=penetration,
        opening=jnp.where(outcome == COLLISION, 2 * FINGER_OPEN, opening),
        warnings=jnp.zeros((), jnp.int32),  # MJX raises no MuJoCo warnings
    )


@jax.jit  # one jit object: its cache serves every scene
def _forward(m, d):
    return mjx.forward(m, d)


class _ChunkStatic:
    """The static part of a check's traced function (config, scene addresses, which model
    leaves vary per object), hashable by value: checkers of objects with one layout share one
    compiled function (``_chunk``'s jit cache) instead of compiling their own."""

    def __init__(self, cfg: SimConfig, idx: SceneIndex, varies: tuple):
        self.cfg, self.idx, self.varies = cfg, idx, varies
        addr = tuple((k, tuple(np.asarray(v).ravel().tolist())) for k, v in sorted(vars(idx).items()))
        self._key = (cfg, addr, varies)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _ChunkStatic) and self._key == other._key


def _start_from_poses(cfg: SimConfig, poses):
    """Start object position (B, 3), quaternion (B, 4) and gravity direction (B, 3), all in the
    start gripper frame, from grasp poses (B, 4, 4) (traced)."""
    pos, quat = start_object_pose(poses, xp=jnp)
    return pos, quat, gravity_dir_gripper(poses, cfg, xp=jnp)


def _check_core(static: _ChunkStatic, model, d0, masks, obj_index, poses) -> GraspResult:
    """The protocol for grasps ``poses`` (B, 4, 4) float32 on objects ``obj_index`` (B,) int32 of
    the stacked ``model`` (traced; vmapped over the grasps)."""
    varies = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(model), static.varies)
    pos, quat, gdir = _start_from_poses(static.cfg, poses)

    def one(i, p, q, g):
        return _simulate_one(_object_model(model, varies, i), d0, static.idx, static.cfg, masks, p, q, g)

    with mjx_adapter.midpoint_contacts(static.cfg.contact_midpoint):  # read while this traces
        return GraspResult(**jax.vmap(one)(obj_index, pos, quat, gdir))


def _penetration_core(static: _ChunkStatic, model, d0, obj_index, poses):
    """Start penetrations (B,) m: one ``mjx.forward`` per grasp, no stepping (traced)."""
    varies = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(model), static.varies)
    pos, quat, _ = _start_from_poses(static.cfg, poses)

    def one(i, p, q):
        return _start_state(_object_model(model, varies, i), d0, static.idx, p, q)[1]

    with mjx_adapter.midpoint_contacts(static.cfg.contact_midpoint):
        return jax.vmap(one)(obj_index, pos, quat)


def _chunked_core(static: _ChunkStatic, model, d0, masks, obj_index, poses) -> GraspResult:
    """:func:`_check_core` over B grasps in chunks of at most ``static.cfg.chunk_size``, one after
    another (``lax.map``), so memory is that of one chunk: B > chunk_size runs as
    ``ceil(B / chunk_size)`` chunks of ``chunk_size`` (the last padded with its last grasp, the
    padding dropped).  Each grasp is its own simulation, so the chunks change no result beyond
    float32 rounding."""
    n, chunk = poses.shape[0], int(static.cfg.chunk_size)
    if n <= chunk:
        return _check_core(static, model, d0, masks, obj_index, poses)
    k = -(-n // chunk)
    pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], k * chunk - n, 0)]).reshape(k, chunk, *x.shape[1:])
    out = jax.lax.map(lambda a: _check_core(static, model, d0, masks, *a), (pad(obj_index), pad(poses)))
    return jax.tree_util.tree_map(lambda x: x.reshape(k * chunk, *x.shape[2:])[:n], out)


_chunk = jax.jit(_check_core, static_argnums=0)
_start_penetration = jax.jit(_penetration_core, static_argnums=0)


# --- scenes: the host-side build shared by make_check_fn and GraspChecker ----------------------------

class _Scene:
    """Everything built on the host for a set of objects: plain MuJoCo models, scene addresses,
    the stacked MJX model, the start data and the finger contact-slot masks."""

    def __init__(self, objs: Sequence[CompoundObject], config: SimConfig | None):
        mjx_adapter.require_known_version()
        objs = tuple(objs)
        if len(objs) == 0:
            raise ValueError("the MJX check needs at least one object")
        if not all(isinstance(o, CompoundObject) for o in objs):
            raise ValueError(f"objects must be CompoundObjects, got {sorted({type(o).__name__ for o in objs})}")
        self.config = cfg = config or default_config()
        if not isinstance(cfg, SimConfig):
            raise ValueError(f"config must be a SimConfig (hgd_jax.sim.default_config), got {type(cfg).__name__}")
        self.objects = objs
        self.layout = objects.Layout.union(objs)
        self.mj_models = [build_mj_model(o, cfg, self.layout) for o in objs]
        self.index = SceneIndex(self.mj_models[0])
        mx = [mjx_adapter.put_model(m) for m in self.mj_models]
        self.model, varies = stack_models(mx)
        # d0 only seeds _start_state (which sets qpos and ctrl and runs forward with each object's
        # own model), so any model of the layout serves; the last one, because a labeller's
        # checkers all end with the same padding object (label_shards.PaddedSimLabeller), whose
        # static model fields then hit the compiled forward instead of compiling it per checker.
        template = mx[-1]
        d0 = _forward(template, mjx_adapter.make_data(template))
        geom = np.asarray(mjx_adapter.contact_geom(d0))
        self.n_contacts = geom.shape[0]
        in_l = np.isin(geom, self.index.left_geoms).any(1)
        in_r = np.isin(geom, self.index.right_geoms).any(1)
        self.masks = (jnp.asarray(in_l), jnp.asarray(in_r))
        self.d0 = d0
        self.static = _ChunkStatic(cfg, self.index, tuple(jax.tree_util.tree_leaves(varies)))

    def bind(self) -> Callable[..., GraspResult]:
        """The pure check function over this scene (see :func:`make_check_fn`)."""
        static, model, d0, masks, n = self.static, self.model, self.d0, self.masks, len(self.objects)

        def check(obj_index, poses) -> GraspResult:
            """Simulated outcomes of grasps ``poses`` (..., 4, 4; gripper -> object frame, metres) on
            objects ``obj_index`` (int, broadcast to the poses' batch shape ...): GraspResult of
            arrays of shape (...).  Pure JAX, callable inside jit / vmap / lax control flow; shapes
            and dtypes are checked, values are not (indices outside [0, n_objects) are clamped)."""
            poses = jnp.asarray(poses)
            obj_index = jnp.asarray(obj_index)
            if poses.ndim < 2 or poses.shape[-2:] != (4, 4):
                raise ValueError(f"poses must have shape (..., 4, 4), got {poses.shape}")
            if not jnp.issubdtype(obj_index.dtype, jnp.integer):
                raise ValueError(f"obj_index must be integer, got dtype {obj_index.dtype}")
            batch = poses.shape[:-2]
            try:
                obj_index = jnp.broadcast_to(obj_index, batch)
            except ValueError:
                raise ValueError(f"obj_index of shape {obj_index.shape} does not broadcast to the poses' "
                                 f"batch shape {batch}") from None
            flat = _chunked_core(static, model, d0, masks, obj_index.reshape(-1).astype(jnp.int32),
                                 poses.reshape(-1, 4, 4).astype(jnp.float32))
            return jax.tree_util.tree_map(lambda x: x.reshape(batch), flat)

        check.n_objects = n
        check.config = self.config
        return check


def make_check_fn(objs: Sequence[CompoundObject], config: SimConfig | None = None) -> Callable[..., GraspResult]:
    """A pure, jittable, vmappable MJX grasp check over ``objs``.

    Builds the stacked models on the host once (the objects padded to one layout, see
    :class:`hgd_jax.sim.objects.Layout`; call it outside traced code, as one builds a model's
    parameters before jitting its apply) and returns ``check(obj_index, poses) -> GraspResult``:
    ``poses`` (..., 4, 4) float (gripper -> object frame, ``p_obj = R p_grip + t``, metres),
    ``obj_index`` int broadcastable to ``...`` (which of ``objs`` each grasp is on); every
    GraspResult field has shape ``...`` (``warnings`` is always 0: MJX raises none).  More
    grasps than ``config.chunk_size`` run in chunks of that size one after another inside the
    call (``lax.map``), so memory is that of one chunk whatever the batch.  ``check``
    does no host work, so it can be called inside ``jax.jit``, ``jax.vmap`` and ``lax`` control
    flow of other JAX code; it runs every grasp through the whole protocol (there is no
    collision prescreen under tracing) and does not check values: validate poses (finite, rigid)
    and indices (in range; out-of-range ones are clamped) first, or use
    :class:`GraspChecker`, which validates and chunks.  ``check.n_objects`` / ``check.config``
    say what it was built with.  Raises :class:`hgd_jax.sim.mjx_adapter.UnsupportedMJXError`
    on a mujoco-mjx version whose internals are not known.
    """
    return _Scene(objs, config).bind()


def _chunks(n: int, chunk_size: int) -> int:
    """The chunk length for n grasps: the next power of two >= n, at most chunk_size."""
    return min(chunk_size, 1 << max(n - 1, 0).bit_length())


TAIL_FLOOR = 8  # a remainder chunk is padded to at least chunk / TAIL_FLOOR grasps
MIN_CHUNK = 8  # GraspChecker.check pads every chunk to at least this many grasps (or the chunk size)


def _chunk_lengths(n: int, chunk_size: int, min_length: int = 1) -> list[int]:
    """Padded lengths of the chunks that run n grasps: full chunks of ``_chunks(n, chunk_size)``,
    then the remainder padded to the next power of two, at least a ``TAIL_FLOOR``-th of a chunk;
    every length at least ``min(min_length, chunk_size)``.

    So a batch just over one chunk (common after the prescreen drops the collisions) costs one
    chunk and a small one, not two, while the compiled shapes stay few: the chunk and at most
    log2(TAIL_FLOOR) smaller powers of two below it; with ``min_length`` the small batches of
    1 .. min_length grasps share one shape too."""
    floor = min(int(min_length), int(chunk_size))
    c = max(_chunks(n, chunk_size), floor)
    full, rem = divmod(n, c)
    return [c] * full + ([min(c, max(_chunks(rem, c), c // TAIL_FLOOR, floor))] if rem else [])


def run_chunks(fn, arrays, chunk_size: int, min_length: int = 1) -> dict:
    """``fn(*arrays)`` (-> dict of arrays) over chunks of ``arrays`` (numpy, leading axis n) of the
    lengths :func:`_chunk_lengths` gives, a short one padded with its last grasp; -> dict of numpy
    arrays (n, ...)."""
    dtypes = (jnp.int32,) + (jnp.float32,) * (len(arrays) - 1)
    lengths = _chunk_lengths(len(arrays[0]), chunk_size, min_length)
    cpu_deadlock.warn_if_unsafe(max(lengths, default=0))  # large chunks can hang jaxlib 0.10's CPU LAPACK
    outs, s = [], 0
    for c in lengths:
        sl = slice(s, min(s + c, len(arrays[0])))
        k, s = sl.stop - sl.start, s + c
        pad = lambda x: np.concatenate([x[sl], np.repeat(x[sl][-1:], c - k, 0)]) if k < c else x[sl]
        r = fn(*(jnp.asarray(pad(x), dt) for x, dt in zip(arrays, dtypes)))
        outs.append({key: np.asarray(v)[:k] for key, v in r.items()})
    return {key: np.concatenate([o[key] for o in outs]) for key in outs[0]}


_INT_FIELDS = ("outcome", "warnings")


def _empty_result(n: int) -> dict:
    return {k: np.zeros(n, np.int32 if k in _INT_FIELDS else np.float32) for k in GraspResult._fields}


class GraspChecker:
    """Stacked same-structure MJX models of several objects and a jitted batched check.

    ``check(obj_index (B,), poses (B, 4, 4))`` -> :class:`GraspResult` (numpy arrays): validates
    on the host, then runs the traced function of :func:`make_check_fn` jitted, in chunks.
    ``check_fn`` is that pure function over this checker's objects.
    """

    def __init__(self, objs: Sequence[CompoundObject], config: SimConfig | None = None):
        scene = _Scene(objs, config)
        self._scene = scene
        self.config, self.objects, self.layout = scene.config, scene.objects, scene.layout
        self.mj_models, self.index, self.model, self.n_contacts = (scene.mj_models, scene.index, scene.model,
                                                                   scene.n_contacts)
        self.check_fn = scene.bind()

    def _fn(self, obj_index, poses) -> dict:
        """The jitted protocol on one chunk: obj_index (c,) int32, poses (c, 4, 4) float32."""
        s = self._scene
        return _chunk(s.static, s.model, s.d0, s.masks, obj_index, poses)._asdict()

    def _penetration(self, obj_index, poses) -> dict:
        s = self._scene
        return {"penetration": _start_penetration(s.static, s.model, s.d0, obj_index, poses)}

    def check(self, obj_index, poses, chunk_size: int | None = None, prescreen: bool = True) -> GraspResult:
        """Outcomes of grasps ``poses`` (B, 4, 4; object frame, metres) on objects ``obj_index`` (B,).

        Runs in chunks of ``chunk_size`` (default ``config.chunk_size``) grasps; the remainder
        runs as one more chunk padded to the next power of two (at least an eighth of a chunk),
        so a few chunk sizes compile once each.  Fewer grasps than a chunk run
        as one chunk padded to the next power of two, at least :data:`MIN_CHUNK` (8) and at
        most ``chunk_size``, so calls with varying small batch sizes share a few compiled
        shapes (8, 16, 32, ...) instead of one per size; the padding repeats the last grasp
        and changes no real grasp's result.  Poses and indices are validated first.

        ``prescreen`` (default): a first pass computes every grasp's start penetration (one
        ``mjx.forward`` each) and only the grasps that are not collisions run the protocol,
        packed into full chunks; collisions get their fields from the first pass.  Same
        results as ``prescreen=False`` (every grasp through the whole protocol, as
        ``check_fn`` does), less work when many grasps collide.
        """
        p = validate_poses(poses)
        oi = validate_obj_index(obj_index, len(p), len(self.objects))
        chunk = int(chunk_size or self.config.chunk_size)
        if chunk < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
        if len(p) == 0:
            return GraspResult(**_empty_result(0))
        if not prescreen:
            return GraspResult(**run_chunks(self._fn, (oi, p), chunk, MIN_CHUNK))
        pen = run_chunks(self._penetration, (oi, p), chunk, MIN_CHUNK)["penetration"]
        free = np.flatnonzero(~(pen > self.config.collision_depth))  # NaN-safe: same test as the protocol's
        out = _empty_result(len(p))
        out["outcome"][:] = COLLISION
        out["penetration"] = pen.astype(np.float32)
        out["opening"][:] = 2 * FINGER_OPEN  # fingers stay open
        if len(free):
            r = run_chunks(self._fn, (oi[free], p[free]), chunk, MIN_CHUNK)
            for k, v in r.items():
                out[k] = out[k].astype(v.dtype)
                out[k][free] = v
        return GraspResult(**out)

    __call__ = check


def make_checker(objs: Sequence[CompoundObject], config: SimConfig | None = None) -> GraspChecker:
    """A :class:`GraspChecker` for ``objs`` (padded to one layout, one compiled function)."""
    return GraspChecker(objs, config)


def check_grasps(obj: CompoundObject, poses, config: SimConfig | None = None) -> GraspResult:
    """Check grasps (B, 4, 4) on one object (builds a checker; compiles only for a new layout).

    The poses are validated (ValueError) before anything is built or compiled."""
    p = validate_poses(poses)
    return make_checker([obj], config).check(np.zeros(len(p), np.int64), p)
