"""Synthetic human grasp demonstrations: a hand placed on the part a task uses, fingers closed.

For an object (:class:`~hgd_jax.shapes.CompoundObject`, object frame, metres), a task
(``use | hold | liftup | handover``) and the part the task implies for its category
(:mod:`hgd_jax.demos.tasks`), :func:`generate_demo` imitates what a person does:

1. **Where.**  A dense surface cloud of the object with part labels; candidate contact
   points ``p`` on the part whose outward normal ``n`` fits the task's approach
   (``side`` / ``top`` / ``upper``).  The palm faces the part: palm normal ``a = -n``.
2. **How the hand is turned.**  A hand wraps its fingers across the part's thin
   direction.  Among 12 directions ``d`` in the plane perpendicular to ``a`` we measure
   the object's width along ``d`` through ``p`` (object points in a 2 cm slab around the
   line ``p + s d`` and within ``depth_window`` behind the surface) and keep the
   narrowest one that a hand (and a parallel gripper, 8 cm) can span.  The wrist->finger
   axis is ``+-d`` (random sign), so ``D_direct`` (gripper x = finger axis, z = palm
   normal, :mod:`hgd_jax.hand.targets`) closes across the part.
3. **Hand shape and pose noise.**  Random MANO betas (std ``shape_std``), wrist rotation
   noise (``rot_noise`` rad), palm position noise (``trans_noise`` m); the palm is put
   ``palm_gap`` from the surface.
4. **Closing the fingers.**  The 15 finger joints (one flexion angle each, about the axis
   that curls the bone towards the palm, within joint limits) and a small wrist offset
   are optimised with ``jax.grad`` + Adam on

       sum_f (ReLU(softmin_{v in finger f} sdf_part(v)) / 5 mm)^2  (every finger touches the part)
     + sum_v (ReLU(-sdf(v)) / 2 mm)^2 * w_pen                     (no penetration)
     + (ReLU(min_{palm} sdf_part - 5 mm) / 5 mm)^2 * w_palm + (|dt| / 5 mm)^2 * w_trans
     + sum_{palm side v} (ReLU(15 mm - sdf_other(v)) / 5 mm)^2 * w_other

   where the finger and palm terms use the distance to the demonstrated part only and
   ``sdf_other`` is the distance to the object's other parts (a person holding a mug by
   its handle keeps the palm off the body),

   with a differentiable SDF of the object (:mod:`hgd_jax.demos.sdf`).
5. **Check.**  ``P_region`` of the result (:func:`hgd_jax.hand.demo_to_target` on a
   1024-point cloud) must lie on the demonstrated part (its nearest cloud point carries
   the part's label) and the deepest penetration must stay under ``max_penetration``;
   otherwise the next candidate is tried (at most ``max_tries``), keeping the best.

The result is a :class:`Demo` whose ``params`` are OakInk ``hand_param.pkl`` values
(``pose`` (48,) axis-angle, flat hand mean; ``shape`` (10,); ``tsl`` (3,) = wrist
position; object frame), so :func:`hgd_jax.hand.oakink.save_hand_param` writes it and the
OakInk reader reads it back.  Deterministic: the same (object, task, seed, config, hand)
gives the same demo.  The built-in hand is used unless a MANO model is passed.
"""
from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hgd_jax import se3
from hgd_jax.demos import sdf as sdf_lib
from hgd_jax.demos.tasks import INTENT_CODES, task_part
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.targets import demo_to_target, hand_to_gripper_offset
from hgd_jax.objects.pointcloud import sample_surface
from hgd_jax.shapes import CompoundObject

GENERATOR_VERSION = 1

# per-joint flexion limits [rad], MANO joint order 1..15 (index, middle, pinky, ring, thumb)
_FINGER_LIMITS = ((0.0, 1.5), (0.0, 1.7), (0.0, 1.2))
_THUMB_LIMITS = ((0.0, 0.9), (0.0, 0.9), (0.0, 1.1))
_J16_TO_21 = np.argsort(np.asarray(mano_lib.JOINT21_ORDER))  # 16-joint index (and tips 16..20) -> 21 index
_TIP16 = {"thumb": 16, "index": 17, "middle": 18, "ring": 19, "pinky": 20}
_FINGERS = ("index", "middle", "pinky", "ring", "thumb")


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Static settings of the demonstration generator (metres, radians).

    num_cloud_points: surface samples for choosing the contact point; num_candidates:
    candidate points tried per demo (scored at once); num_directions: in-plane closing
    directions tested; min_width / max_width: the part width the hand may wrap (m);
    slab_half_width / depth_window: the width measurement's slab (m); shape_std: std of
    the betas; rot_noise: std of the wrist rotation noise (rad, per axis); trans_noise:
    std of the palm position noise (m); palm_gap: palm surface to object (m); steps / lr:
    Adam iterations and learning rate of the finger closing; w_pen, w_palm, w_trans, w_other:
    objective weights; max_penetration: accept threshold (m); max_tries: candidates
    optimised before giving up; target_points: cloud size for the P_region check;
    vertex_stride: every k-th hand vertex enters the penetration term (speed; the reported
    penetration uses all vertices).
    """

    num_cloud_points: int = 2048
    num_candidates: int = 64
    num_directions: int = 12
    min_width: float = 0.004
    max_width: float = 0.075
    slab_half_width: float = 0.01
    depth_window: float = 0.035
    shape_std: float = 0.8
    rot_noise: float = 0.08
    trans_noise: float = 0.003
    palm_gap: float = 0.004
    steps: int = 100
    lr: float = 0.06
    w_pen: float = 4.0
    w_palm: float = 0.3
    w_trans: float = 0.5
    w_other: float = 0.05
    max_penetration: float = 0.005
    max_tries: int = 16  # candidates per demonstration (``--max-tries 4`` rebuilds the validation set 72a939d72f74)
    target_points: int = 1024
    vertex_stride: int = 2


@dataclasses.dataclass(frozen=True)
class Demo:
    """One demonstration, object frame, metres.

    params: :class:`ManoParams` (numpy float32: pose (48,), shape (10,), trans (3,) wrist);
    category, object_name, task, intent (OakInk code), part (label), approach;
    seed: the generator seed; contact_point (3,) the chosen surface point; palm_normal (3,)
    the intended palm direction (into the object); closing_axis (3,) the wrist->finger
    axis; width: the object's width along it [m]; penetration: deepest hand vertex inside
    the object [m]; region_point (3,): P_region; region_on_part: whether P_region's
    nearest cloud point carries ``part``; num_contacts: hand-object contacts; tries: how
    many candidates were optimised.
    """

    params: mano_lib.ManoParams
    category: str
    object_name: str
    task: str
    intent: str
    part: str
    approach: str
    seed: int
    contact_point: np.ndarray
    palm_normal: np.ndarray
    closing_axis: np.ndarray
    width: float
    penetration: float
    region_point: np.ndarray
    region_on_part: bool
    num_contacts: int
    tries: int

    def hand_param(self) -> dict:
        """OakInk's ``hand_param.pkl`` dict: pose (48,), shape (10,), tsl (3,) float32."""
        return {"pose": np.asarray(self.params.pose, np.float32), "shape": np.asarray(self.params.shape, np.float32),
                "tsl": np.asarray(self.params.trans, np.float32)}

    def metadata(self) -> dict:
        """JSON-friendly description (no arrays of the hand)."""
        f = lambda a: [round(float(x), 6) for x in np.asarray(a).ravel()]  # noqa: E731
        return {"category": self.category, "object": self.object_name, "task": self.task, "intent": self.intent,
                "part": self.part, "approach": self.approach, "seed": int(self.seed),
                "contact_point": f(self.contact_point), "palm_normal": f(self.palm_normal),
                "closing_axis": f(self.closing_axis), "width": round(float(self.width), 6),
                "penetration": round(float(self.penetration), 6), "region_point": f(self.region_point),
                "region_on_part": bool(self.region_on_part), "num_contacts": int(self.num_contacts),
                "tries": int(self.tries)}


# --------------------------------------------------------------------------- contact point choice


def _approach_ok(normals: np.ndarray, approach: str) -> np.ndarray:
    nz = normals[:, 2]
    if approach == "side":
        return np.abs(nz) < 0.5
    if approach == "top":
        return nz > 0.6
    if approach == "upper":
        return nz > -0.3
    raise ValueError(f"unknown approach {approach!r}")


def _plane_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) perpendicular to unit vectors a (K, 3) and to each other."""
    ref = np.where(np.abs(a[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(a, ref)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(a, e1)


def closing_widths(points: np.ndarray, p: np.ndarray, a: np.ndarray, num_directions: int,
                   slab_half_width: float, depth_window: float) -> tuple[np.ndarray, np.ndarray]:
    """Object width [m] through each candidate along in-plane directions.

    points (N, 3) object surface; p (K, 3) candidate points; a (K, 3) palm normals (into
    the object).  Returns directions (K, D, 3) (unit, perpendicular to a) and widths
    (K, D): the extent along d of the points within ``slab_half_width`` of the plane
    spanned by (a, d) through p and at depth -5 mm .. depth_window along a (inf if none).
    """
    e1, e2 = _plane_basis(a)
    phi = np.pi * np.arange(num_directions) / num_directions
    d = np.cos(phi)[None, :, None] * e1[:, None] + np.sin(phi)[None, :, None] * e2[:, None]  # (K, D, 3)
    e = np.cross(a[:, None], d)  # (K, D, 3)
    rel = points[None] - p[:, None]  # (K, N, 3)
    depth = np.einsum("knc,kc->kn", rel, a)
    win = (depth > -0.005) & (depth < depth_window)  # (K, N)
    along = np.einsum("knc,kdc->kdn", rel, d)  # (K, D, N)
    off = np.abs(np.einsum("knc,kdc->kdn", rel, e))
    m = win[:, None] & (off < slab_half_width)
    hi = np.where(m, along, -np.inf).max(-1)
    lo = np.where(m, along, np.inf).min(-1)
    w = hi - lo
    return d, np.where(np.isfinite(w), w, np.inf)


# --------------------------------------------------------------------------- finger closing


class _HandSetup(NamedTuple):
    axes: jax.Array  # (15, 3) flexion axes in the rest frame
    lo: jax.Array  # (15,)
    hi: jax.Array  # (15,)
    finger_masks: jax.Array  # (5, M) bool: palm-side vertices of each finger's outer two bones
    palm_vertices: jax.Array  # (M,) bool: palm-side vertices of the palm bone
    vertices: jax.Array  # (M,) int32: the hand vertices the objective looks at


def flexion_axes(model: mano_lib.HandModel, shape) -> np.ndarray:
    """Rest-frame axes (15, 3): rotating joint j (1..15) positively about axis j curls its
    bone towards the palm (the thumb towards the palm centre and the fingers)."""
    zero = mano_lib.ManoParams(jnp.zeros(48), jnp.asarray(shape, jnp.float32), jnp.zeros(3))
    out = mano_lib.forward(model, zero)
    j21 = np.asarray(out.joints, float)
    j = j21[_J16_TO_21]  # (21, 3): 16 joints then 5 tips in thumb, index, middle, ring, pinky order
    palm_n = np.asarray(model.palm_normal, float)
    palm_c = np.asarray(out.palm_centre, float)
    axes = np.zeros((15, 3))
    for name, chain in mano_lib.FINGER_JOINTS.items():
        nodes = list(chain) + [_TIP16[name]]
        for a, b in zip(nodes[:-1], nodes[1:]):
            u = j[b] - j[a]
            u /= np.linalg.norm(u)
            if name == "thumb":
                w = palm_c - j[a]
                w = palm_n + w / np.linalg.norm(w)
            else:
                w = palm_n
            k = np.cross(u, w)
            axes[a - 1] = k / np.linalg.norm(k)
    return axes


def _static_setup(model: mano_lib.HandModel):
    """NumPy constants of ``model`` for :func:`close_fingers`: per-finger palm-side masks
    (5, V) bool, palm-bone palm-side mask (V,) bool, flexion limits lo / hi (15,) rad.
    Cheap (a few vector ops over the vertices), so not cached; NumPy, so safe to build anywhere."""
    part = np.asarray(model.part)
    palm = np.asarray(model.palm_mask, bool)
    masks = []
    for name in _FINGERS:
        chain = mano_lib.FINGER_JOINTS[name]
        masks.append(palm & np.isin(part, chain[1:]))
    lo = np.zeros(15)
    hi = np.zeros(15)
    for name, chain in mano_lib.FINGER_JOINTS.items():
        lim = _THUMB_LIMITS if name == "thumb" else _FINGER_LIMITS
        for k, jt in enumerate(chain):
            lo[jt - 1], hi[jt - 1] = lim[k]
    return np.stack(masks), palm & (part == 0), lo.astype(np.float32), hi.astype(np.float32)


def _softmin(x, mask, tau):
    x = jnp.where(mask, x, 1e3)
    return -tau * jax.scipy.special.logsumexp(-x / tau)


@functools.partial(jax.jit, static_argnames=("steps",))
def close_fingers(model: mano_lib.HandModel, obj: sdf_lib.PackedObject, part_index: jax.Array, root: jax.Array,
                  shape: jax.Array, trans: jax.Array, setup: _HandSetup, weights: jax.Array, lr: jax.Array,
                  steps: int):
    """Optimise the 15 flexion angles and a wrist offset (see the module doc).

    part_index: the demonstrated part (index into the object's part names); root (3,)
    axis-angle, shape (10,), trans (3,) wrist [m]; weights (w_pen, w_palm, w_trans, w_other).  Returns (pose (48,), trans (3,), max penetration [m], loss history (steps,)).
    """
    span = setup.hi - setup.lo
    theta0 = setup.lo + 0.1 * span
    u0 = jnp.log(0.1 / 0.9) * jnp.ones(15)  # sigmoid(u0) = 0.1

    def unpack(x):
        theta = setup.lo + span * jax.nn.sigmoid(x["u"])
        pose = jnp.concatenate([root, (theta[:, None] * setup.axes).reshape(-1)])
        return pose, trans + 0.01 * x["v"]

    def loss_fn(x):
        pose, t = unpack(x)
        out = mano_lib.forward(model, mano_lib.ManoParams(pose, shape, t))
        sp = sdf_lib.per_primitive(obj, out.vertices[setup.vertices])  # (M, P)
        on = obj.part == part_index
        s = jnp.min(sp, -1)  # (M,) whole object
        s_part = jnp.min(jnp.where(on, sp, 1e3), -1)  # the demonstrated part
        s_other = jnp.min(jnp.where(on | (obj.part < 0), 1e3, sp), -1)  # every other part
        fmin = jax.vmap(lambda m: _softmin(s_part, m, 0.002))(setup.finger_masks)  # (5,)
        attract = jnp.sum(jnp.square(jax.nn.relu(fmin) / 0.005))
        pen = jnp.sum(jnp.square(jax.nn.relu(-s) / 0.002))
        pmin = _softmin(s_part, setup.palm_vertices, 0.002)
        palm = jnp.square(jax.nn.relu(pmin - 0.005) / 0.005)
        side = setup.finger_masks.any(0) | setup.palm_vertices
        other = jnp.sum(jnp.where(side, jnp.square(jax.nn.relu(0.015 - s_other) / 0.005), 0.0))
        reg = jnp.sum(jnp.square(0.01 * x["v"] / 0.005))
        return attract + weights[0] * pen + weights[1] * palm + weights[2] * reg + weights[3] * other

    opt = optax.adam(lr)
    x = {"u": u0, "v": jnp.zeros(3)}
    state = opt.init(x)

    def step(carry, _):
        x, state = carry
        val, g = jax.value_and_grad(loss_fn)(x)
        upd, state = opt.update(g, state, x)
        return (optax.apply_updates(x, upd), state), val

    (x, _), hist = jax.lax.scan(step, (x, state), None, length=steps)
    del theta0
    pose, t = unpack(x)
    out = mano_lib.forward(model, mano_lib.ManoParams(pose, shape, t))
    pen = jnp.max(jax.nn.relu(-sdf_lib.sdf(obj, out.vertices)))
    return pose, t, pen, hist


# --------------------------------------------------------------------------- the generator


def _rng(obj: CompoundObject, task: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(obj.name.encode()), zlib.crc32(task.encode()), int(seed), GENERATOR_VERSION])


def _choose_candidates(obj, cloud, part, approach, cfg: DemoConfig, rng):
    pidx = cloud.part_names.index(part)
    ok = (cloud.parts == pidx) & _approach_ok(cloud.normals, approach)
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:  # the approach rule finds nothing on this instance: any side of the part
        idx = np.nonzero(cloud.parts == pidx)[0]
    if len(idx) == 0:
        raise ValueError(f"{obj.name} has no surface points on part {part!r}")
    pick = rng.choice(idx, size=min(cfg.num_candidates, len(idx)), replace=False)
    p = cloud.points[pick].astype(float)
    a = -cloud.normals[pick].astype(float)
    d, w = closing_widths(cloud.points.astype(float), p, a, cfg.num_directions, cfg.slab_half_width,
                          cfg.depth_window)
    w_ok = np.where((w > cfg.min_width) & (w < cfg.max_width), w, np.inf)
    best = np.argmin(w_ok, -1)  # (K,)
    bw = w_ok[np.arange(len(p)), best]
    feasible = np.isfinite(bw)
    order = rng.permutation(len(p))
    order = np.concatenate([order[feasible[order]], order[~feasible[order]]])  # feasible first, random order
    if not feasible.any():  # nothing a hand can span: fall back to the narrowest direction
        best = np.argmin(w, -1)
        bw = w[np.arange(len(p)), best]
    return [(p[i], a[i], d[i, best[i]], float(bw[i])) for i in order]


def generate_demo(obj: CompoundObject, task: str, seed: int = 0, *, model: mano_lib.HandModel | None = None,
                  config: DemoConfig | None = None, part: str | None = None, approach: str | None = None) -> Demo:
    """A human-like grasp demonstration of `task` on `obj` (see the module doc).

    part / approach override the table (:func:`hgd_jax.demos.tasks.task_part`).
    model: hand model (default the built-in hand; a MANO model from
    :func:`hgd_jax.hand.hand_model` works the same).
    """
    cfg = DemoConfig() if config is None else config
    model = builtin_hand() if model is None else model
    tp = task_part(obj.category, task)
    part = tp.part if part is None else part
    approach = tp.approach if approach is None else approach
    if part not in obj.parts:
        raise ValueError(f"{obj.name} has no part {part!r} (parts: {obj.parts})")
    rng = _rng(obj, task, seed)
    cloud = sample_surface(obj, cfg.num_cloud_points, seed=rng)
    tcloud = sample_surface(obj, cfg.target_points, seed=rng)
    t_on_part = tcloud.parts == tcloud.part_names.index(part)
    packed = sdf_lib.pack_object(obj)
    cands = _choose_candidates(obj, cloud, part, approach, cfg, rng)
    finger_masks, palm_vertices, lo, hi = _static_setup(model)
    nv = int(model.v_template.shape[0])
    sel = np.nonzero((np.arange(nv) % max(1, cfg.vertex_stride) == 0) | np.asarray(finger_masks).any(0)
                     | np.asarray(palm_vertices))[0]
    sel_masks, sel_palm = finger_masks[:, sel], palm_vertices[sel]
    off = np.asarray(hand_to_gripper_offset(model.palm_normal, model.finger_axis), float)
    best = None
    for tries, (p, a, d, width) in enumerate(cands[:cfg.max_tries], start=1):
        d = d * (1.0 if rng.random() < 0.5 else -1.0)
        D = np.stack([d, np.cross(a, d), a], -1)  # wanted gripper frame = (finger axis, y, palm normal)
        noise = se3.so3_exp(jnp.asarray(rng.normal(0.0, cfg.rot_noise, 3), jnp.float32))
        R = np.asarray(noise, float) @ D @ off.T  # hand frame in the object frame
        root = np.asarray(se3.so3_log(jnp.asarray(R, jnp.float32)), np.float32)
        beta = np.clip(rng.normal(0.0, cfg.shape_std, 10), -2.5, 2.5).astype(np.float32)
        setup = _HandSetup(jnp.asarray(flexion_axes(model, beta), jnp.float32), lo, hi, sel_masks, sel_palm,
                           jnp.asarray(sel, jnp.int32))
        flat = mano_lib.forward(model, mano_lib.ManoParams(jnp.concatenate([jnp.asarray(root), jnp.zeros(45)]),
                                                           jnp.asarray(beta), jnp.zeros(3)))
        a_hand = np.asarray(flat.palm_normal, float)
        c0 = np.asarray(flat.palm_centre, float)
        pv = np.asarray(flat.vertices, float)[np.asarray(palm_vertices)]
        h = float(np.max((pv - c0) @ a_hand))
        tang = rng.normal(0.0, cfg.trans_noise, 3)
        tang -= a_hand * (tang @ a_hand)
        trans0 = p - a_hand * (h + cfg.palm_gap) - c0 + tang  # wrist position
        pose, trans, pen, _ = close_fingers(model, packed, jnp.int32(obj.parts.index(part)), jnp.asarray(root), jnp.asarray(beta),
                                            jnp.asarray(trans0, jnp.float32), setup,
                                            jnp.asarray([cfg.w_pen, cfg.w_palm, cfg.w_trans, cfg.w_other], jnp.float32),
                                            jnp.float32(cfg.lr), steps=cfg.steps)
        params = mano_lib.ManoParams(np.asarray(pose, np.float32), beta, np.asarray(trans, np.float32))
        tgt = demo_to_target(mano_lib.ManoParams(jnp.asarray(params.pose), jnp.asarray(beta),
                                                 jnp.asarray(params.trans)), jnp.asarray(tcloud.points), model=model)
        region = np.asarray(tgt.point, float)
        near = int(np.argmin(np.linalg.norm(tcloud.points - region, axis=-1)))
        on_part = bool(t_on_part[near])
        pen = float(pen)
        demo = Demo(params, obj.category, obj.name, task, INTENT_CODES[task], part, approach, int(seed),
                    p, a, d, width, pen, region, on_part, int(tgt.num_contacts), tries)
        score = (on_part and pen <= cfg.max_penetration, on_part, -pen)
        if best is None or score > best[0]:
            best = (score, demo)
        if score[0]:
            break
    return dataclasses.replace(best[1], tries=tries)
