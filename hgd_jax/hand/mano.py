"""MANO-style hand layer in pure JAX: linear blend skinning, readers, parameters.

Frames and units
----------------
Metres everywhere.  The *hand frame* is MANO's rest frame (right hand): fingers point
along -x (from the wrist to the fingertips), the palm faces -y, the thumb lies on the
+z side.  (Joint rest positions of ``MANO_RIGHT.pkl`` have the wrist at x = +0.096 and
the fingertips at x = -0.07; the left model is mirrored in x, so there the fingers point
along +x and the palm still faces -y.)  Rotations in ``pose`` are axis-angle vectors
expressed in the rest-frame axes, each about its own joint (MANO / SMPL convention);
``pose[:3]`` rotates the whole hand about the wrist joint.

Output frame: with ``center_on_wrist=True`` (OakInk's convention, the default) the posed
hand is shifted so that the wrist joint sits at the origin, then ``trans`` is added, so
``trans`` is the wrist position in the object frame.  With ``center_on_wrist=False`` the
output is plain MANO (``verts + trans``, wrist at ``R J_0 ... + trans``).

Kinematic tree (16 joints): parents ``PARENTS``; 0 wrist, 1-3 index, 4-6 middle,
7-9 pinky, 10-12 ring, 13-15 thumb.  21-joint output order (OakInk / manopth):
wrist, thumb (13, 14, 15, tip), index (1, 2, 3, tip), middle (4, 5, 6, tip),
ring (10, 11, 12, tip), pinky (7, 8, 9, tip).

The model is a :class:`HandModel` NamedTuple of arrays (a pytree), so the same
:func:`forward` drives the official MANO file (:func:`load_mano`) and the licence-free
built-in hand (:func:`hgd_jax.hand.builtin.builtin_hand`).
"""
from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import files, se3
from hgd_jax.validation import check_vector, concrete, shape_of

NUM_JOINTS = 16
NUM_BETAS = 10
POSE_DIM = 3 * NUM_JOINTS  # 48
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# MANO fingertip vertices, order (thumb, index, middle, ring, pinky)
MANO_TIP_VERTICES = (745, 317, 444, 556, 673)
# 16 joints + 5 tips (appended as 16..20 in thumb, index, middle, ring, pinky order) -> 21
JOINT21_ORDER = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
# indices into the 21-joint output
TIP21 = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}
FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9),
                 "ring": (10, 11, 12), "thumb": (13, 14, 15)}
THUMB_JOINTS = FINGER_JOINTS["thumb"]
INDEX_JOINTS = FINGER_JOINTS["index"]
# joints whose mean is the palm centre: wrist + the four finger MCPs
PALM_CENTRE_JOINTS = (0, 1, 4, 7, 10)
MANO_PALM_NORMAL = (0.0, -1.0, 0.0)  # rest frame, both sides
PALM_SIDE_COS = 0.3  # rest normal within ~72 deg of the palmar direction -> palm side

MANO_ENV_VAR = "HGD_MANO_PATH"


class HandModel(NamedTuple):
    """Arrays of a MANO-compatible hand model (rest pose in the hand frame, metres).

    v_template (V, 3); shapedirs (V, 3, 10); posedirs (V, 3, 135); j_regressor (16, V);
    weights (V, 16) skinning weights; faces (F, 3) int32 (outward, counter-clockwise);
    tip_vertices (5,) int32 (thumb, index, middle, ring, pinky); palm_mask (V,) bool,
    vertices on the palm side (palm, palmar finger surfaces, thumb pad); part (V,) int32,
    the joint that moves each vertex most; hands_components (45, 45), hands_mean (45,)
    finger-pose PCA basis; palm_normal (3,) and finger_axis (3,), unit rest-frame
    directions out of the palm and from the wrist to the fingers.
    """

    v_template: jax.Array
    shapedirs: jax.Array
    posedirs: jax.Array
    j_regressor: jax.Array
    weights: jax.Array
    faces: jax.Array
    tip_vertices: jax.Array
    palm_mask: jax.Array
    part: jax.Array
    hands_components: jax.Array
    hands_mean: jax.Array
    palm_normal: jax.Array
    finger_axis: jax.Array


class ManoParams(NamedTuple):
    """One hand (or a batch, leading axes): pose (48,) axis-angle [rad] (root 3 + 15
    joints x 3, flat hand mean), shape (10,) betas, trans (3,) metres (wrist position in
    the object frame under OakInk's wrist-centred convention)."""

    pose: jax.Array
    shape: jax.Array
    trans: jax.Array


_PARAM_KEYS = {"pose": "pose", "shape": "shape", "betas": "shape", "trans": "trans",
               "tsl": "trans", "transl": "trans"}


def mano_params(data: Mapping | None = None, *, pose=None, shape=None, trans=None,
                dtype=jnp.float32) -> ManoParams:
    """Build :class:`ManoParams` from keywords or a dict (OakInk keys ``pose``,
    ``shape``, ``tsl``; also ``betas``, ``trans``, ``transl``).

    ``pose`` is required; ``shape`` and ``trans`` default to zeros.  Leading batch axes
    are allowed.  Raises ValueError on unknown or duplicate keys, wrong lengths and
    non-finite values.
    """
    given = {"pose": pose, "shape": shape, "trans": trans}
    if data is not None:
        if not isinstance(data, Mapping):
            raise ValueError(f"data must be a dict, got {type(data).__name__}")
        unknown = sorted(str(k) for k in data if k not in _PARAM_KEYS)
        if unknown:
            raise ValueError(f"unknown hand parameter keys {unknown}; expected pose, shape, tsl")
        for k, v in data.items():
            field = _PARAM_KEYS[k]
            if given[field] is not None:
                raise ValueError(f"hand parameter {field!r} given twice (key {k!r})")
            given[field] = v
    if given["pose"] is None:
        raise ValueError("hand parameters need a pose (48 axis-angle values)")
    p = _as_array(given["pose"], dtype)
    check_vector(p, POSE_DIM, "pose")
    batch = p.shape[:-1]
    s = jnp.zeros((*batch, NUM_BETAS), dtype) if given["shape"] is None else _as_array(given["shape"], dtype)
    t = jnp.zeros((*batch, 3), dtype) if given["trans"] is None else _as_array(given["trans"], dtype)
    check_vector(s, NUM_BETAS, "shape")
    check_vector(t, 3, "trans (tsl)")
    return ManoParams(p, s, t)


def _as_array(x, dtype):
    if isinstance(x, jax.Array) and not concrete(x):
        return x.astype(dtype)
    a = np.asarray(x)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"hand parameter must be numeric, got dtype {a.dtype}")
    return jnp.asarray(a, dtype)


def check_params(params: ManoParams) -> ManoParams:
    """Shape / finiteness check of a single, unbatched :class:`ManoParams`."""
    if not isinstance(params, ManoParams):
        raise ValueError(f"expected ManoParams, got {type(params).__name__}")
    for x, n, name in ((params.pose, POSE_DIM, "pose"), (params.shape, NUM_BETAS, "shape"),
                       (params.trans, 3, "trans")):
        if len(shape_of(x)) != 1:
            raise ValueError(f"{name} must be 1-d ({n},) (vmap for batches), got {shape_of(x)}")
        check_vector(x, n, name)
    return params


class HandOutput(NamedTuple):
    """A posed hand (frame of ``trans``: the object frame for demonstrations; metres).

    vertices (V, 3); joints (21, 3) in :data:`JOINT21_ORDER`; normals (V, 3) unit,
    outward; palm_mask (V,) bool; part (V,) int32 (dominant joint, 0..15);
    root_rot (3, 3) rotation of the hand frame (``so3_exp(pose[:3])``); palm_centre (3,)
    mean of wrist and four MCP joints; palm_normal (3,) and finger_axis (3,) the model's
    rest directions rotated by ``root_rot``.
    """

    vertices: jax.Array
    joints: jax.Array
    normals: jax.Array
    palm_mask: jax.Array
    part: jax.Array
    root_rot: jax.Array
    palm_centre: jax.Array
    palm_normal: jax.Array
    finger_axis: jax.Array


def vertex_normals(vertices: jax.Array, faces: jax.Array) -> jax.Array:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (V, 3), (F, 3)."""
    tri = vertices[faces]  # (F, 3, 3)
    fn = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3), |fn| = 2 area
    vn = jnp.zeros_like(vertices)
    for k in range(3):
        vn = vn.at[faces[:, k]].add(fn)  # (V, 3)
    norm = jnp.linalg.norm(vn, axis=-1, keepdims=True)
    return vn / jnp.maximum(norm, 1e-12)


def pca_to_pose(model: HandModel, root: jax.Array, coeffs: jax.Array,
                flat_hand_mean: bool = True) -> jax.Array:
    """PCA finger coefficients (k,), k <= 45, plus root (3,) -> full axis-angle pose (48,).

    fingers = coeffs @ hands_components[:k] (+ hands_mean unless ``flat_hand_mean``).
    """
    k = shape_of(coeffs)[-1]
    if k < 1 or k > 45:
        raise ValueError(f"PCA coefficients must have 1..45 values, got {k}")
    check_vector(root, 3, "root rotation")
    fingers = coeffs @ model.hands_components[:k]  # (45,)
    if not flat_hand_mean:
        fingers = fingers + model.hands_mean
    return jnp.concatenate([root, fingers], -1)  # (48,)


def _joint_transforms(rots: jax.Array, joints: jax.Array) -> jax.Array:
    """World transforms (16, 4, 4) of the kinematic chain; rots (16,3,3), joints (16,3)."""
    g = [se3.make_pose(rots[0], joints[0])]
    for k in range(1, NUM_JOINTS):
        p = PARENTS[k]
        local = se3.make_pose(rots[k], joints[k] - joints[p])
        g.append(g[p] @ local)
    return jnp.stack(g)  # (16, 4, 4)


def forward(model: HandModel, params: ManoParams, center_on_wrist: bool = True) -> HandOutput:
    """MANO forward kinematics + linear blend skinning of one hand (vmap for batches).

    ``params.pose`` (48,) is used as given (``flat_hand_mean=True``, no PCA; see
    :func:`pca_to_pose`).  Jittable; ``center_on_wrist`` is static (see module doc).
    """
    check_params(params)
    pose, beta, trans = params
    dtype = model.v_template.dtype
    pose, beta, trans = pose.astype(dtype), beta.astype(dtype), trans.astype(dtype)
    v_shaped = model.v_template + jnp.einsum("vci,i->vc", model.shapedirs, beta)  # (V, 3)
    j_rest = model.j_regressor @ v_shaped  # (16, 3)
    rots = se3.so3_exp(pose.reshape(NUM_JOINTS, 3))  # (16, 3, 3)
    feat = (rots[1:] - jnp.eye(3, dtype=dtype)).reshape(-1)  # (135,)
    v_posed = v_shaped + jnp.einsum("vcp,p->vc", model.posedirs, feat)  # (V, 3)
    g = _joint_transforms(rots, j_rest)  # (16, 4, 4)
    g_rot = g[:, :3, :3]  # (16, 3, 3)
    g_t = g[:, :3, 3] - jnp.einsum("kij,kj->ki", g_rot, j_rest)  # (16, 3) rest offset removed
    t_rot = jnp.einsum("vk,kij->vij", model.weights, g_rot)  # (V, 3, 3)
    t_t = model.weights @ g_t  # (V, 3)
    verts = jnp.einsum("vij,vj->vi", t_rot, v_posed) + t_t  # (V, 3)
    joints16 = g[:, :3, 3]  # (16, 3)
    tips = verts[model.tip_vertices]  # (5, 3)
    joints = jnp.concatenate([joints16, tips], 0)[jnp.asarray(JOINT21_ORDER)]  # (21, 3)
    shift = trans - joints16[0] if center_on_wrist else trans  # (3,)
    verts = verts + shift
    joints = joints + shift
    normals = vertex_normals(verts, model.faces)  # (V, 3)
    palm_centre = jnp.mean(joints16[jnp.asarray(PALM_CENTRE_JOINTS)], 0) + shift  # (3,)
    return HandOutput(verts, joints, normals, model.palm_mask, model.part, rots[0], palm_centre,
                      rots[0] @ model.palm_normal, rots[0] @ model.finger_axis)


# --- palm side -------------------------------------------------------------------------

def thumb_palmar_direction(rest_joints16: np.ndarray, palm_normal: np.ndarray) -> np.ndarray:
    """Rest-frame direction (3,) the thumb pad faces: the mean of "out of the palm" and
    "towards the palm centre", both made perpendicular to the thumb axis (joint 13 -> 15)."""
    j = np.asarray(rest_joints16, np.float64)
    t = _unit(j[15] - j[13])
    centre = j[list(PALM_CENTRE_JOINTS)].mean(0)
    to_palm = centre - 0.5 * (j[13] + j[15])
    to_palm = _unit(to_palm - t * (to_palm @ t))
    down = np.asarray(palm_normal, np.float64)
    down = _unit(down - t * (down @ t))
    return _unit(to_palm + down)


def palm_side_mask(rest_normals: np.ndarray, part: np.ndarray, rest_joints16: np.ndarray,
                   palm_normal: np.ndarray, cos_min: float = PALM_SIDE_COS) -> np.ndarray:
    """Palm-side vertices (V,) bool from the rest pose: the vertex normal is within
    ``arccos(cos_min)`` of the palm normal (thumb vertices: of the thumb pad direction,
    and not facing the back of the hand)."""
    n = np.asarray(rest_normals, np.float64)
    pn = np.asarray(palm_normal, np.float64)
    thumb_dir = thumb_palmar_direction(rest_joints16, pn)
    is_thumb = np.isin(np.asarray(part), THUMB_JOINTS)
    target = np.where(is_thumb[:, None], thumb_dir[None], pn[None])  # (V, 3)
    # thumb vertices must not face the back of the hand either
    not_dorsal = ~is_thumb | (n @ pn > -0.1)
    return (np.sum(n * target, -1) > cos_min) & not_dorsal


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / max(np.linalg.norm(v), 1e-12)


# --- the official MANO pickle, read without chumpy ---------------------------------------

class _ChStandIn:
    """Stand-in for ``chumpy.ch.Ch`` (and other chumpy classes): keeps the pickled state."""

    def __init__(self, *args, **kwargs):
        self.state = {}

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {"_state": state}


class _CscStandIn:
    """Stand-in for ``scipy.sparse.csc.csc_matrix`` of old pickles."""

    def __init__(self, *args, **kwargs):
        self.state = {}

    def __setstate__(self, state):
        self.state = state


class _MANOUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChStandIn
        if module.startswith("scipy.sparse") and name in ("csc_matrix", "csr_matrix", "coo_matrix"):
            return _CscStandIn
        return super().find_class(module, name)


def _to_numpy(obj, key: str = "?"):
    """Resolve chumpy / sparse stand-ins to dense numpy arrays (recursively)."""
    if isinstance(obj, _ChStandIn):
        st = obj.state
        if "x" in st:
            return np.asarray(_to_numpy(st["x"], key))
        if "a" in st and "idxs" in st:  # chumpy.reordering.Select: a.ravel()[idxs]
            src = np.asarray(_to_numpy(st["a"], key)).ravel()
            out = src[np.asarray(st["idxs"]).ravel()]
            shape = st.get("preferred_shape")
            return out.reshape(shape) if shape is not None else out
        raise ValueError(f"MANO key {key!r}: cannot read chumpy object with state keys {sorted(st)}")
    if isinstance(obj, _CscStandIn):
        import scipy.sparse as sp
        st = obj.state
        shape = st.get("_shape", st.get("shape"))
        try:
            mat = sp.csc_matrix((st["data"], st["indices"], st["indptr"]), shape=shape)
        except KeyError as e:
            raise ValueError(f"MANO key {key!r}: sparse matrix state lacks {e}") from None
        return mat.toarray()
    if hasattr(obj, "toarray"):  # a real scipy sparse matrix
        return obj.toarray()
    return obj


MANO_WHAT = "MANO model pickle"
MANO_REQUIRED_KEYS = ("v_template", "f", "J_regressor", "weights", "kintree_table",
                      "posedirs", "shapedirs")


def resolve_mano_path(path: str | os.PathLike | None = None, side: str = "right") -> Path | None:
    """The MANO pickle to use: ``path`` if given, else ``$HGD_MANO_PATH``, else None.

    Either may name the ``.pkl`` or a folder holding ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``
    (``side`` picks).  Raises FileNotFoundError (with the path) when it is set but missing.
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if path is None:
        path = os.environ.get(MANO_ENV_VAR) or None
        if path is None:
            return None
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / f"MANO_{side.upper()}.pkl"
    if not p.is_file():
        raise FileNotFoundError(f"MANO model file not found: {p}")
    return p


def read_mano_pickle(path: str | os.PathLike) -> dict:
    """The MANO pickle as a dict of numpy arrays (chumpy / sparse objects resolved)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"MANO model file not found: {p}")
    raw = files.read_pickle(p, _MANOUnpickler, MANO_WHAT, encoding="latin1")
    if not isinstance(raw, dict):
        raise files.FileFormatError(p, MANO_WHAT, f"expected a dict pickle, got {type(raw).__name__}")
    try:
        return {k: _to_numpy(v, k) for k, v in raw.items()}
    except (TypeError, ValueError, AttributeError, KeyError, IndexError) as e:
        raise files.FileFormatError(p, MANO_WHAT, f"{type(e).__name__}: {e}") from None


def load_mano(path: str | os.PathLike | None = None, side: str = "right",
              dtype=jnp.float32) -> HandModel:
    """Load ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (no chumpy needed) as a :class:`HandModel`.

    ``path``: the .pkl or its folder; defaults to ``$HGD_MANO_PATH``.  The model's arrays
    are always concrete: when called inside a ``jax.jit`` / ``vmap`` / ``grad`` trace it is
    built eagerly (``jax.ensure_compile_time_eval``), so it may be cached and reused.
    """
    with jax.ensure_compile_time_eval():
        return _load_mano(path, side, dtype)


def _load_mano(path, side, dtype) -> HandModel:
    p = resolve_mano_path(path, side)
    if p is None:
        raise FileNotFoundError(f"no MANO path given and ${MANO_ENV_VAR} is not set")
    d = read_mano_pickle(p)
    try:
        return _hand_model(p, d, dtype)
    except files.FileFormatError:
        raise
    except (ValueError, TypeError, IndexError, KeyError, AttributeError) as e:
        raise files.FileFormatError(p, MANO_WHAT, f"{type(e).__name__}: {e}") from None


def _hand_model(p, d: dict, dtype) -> HandModel:
    """The HandModel of MANO arrays ``d`` read from ``p`` (shapes and tree checked)."""
    missing = [k for k in MANO_REQUIRED_KEYS if k not in d]
    if missing:
        raise files.FileFormatError(p, MANO_WHAT, f"MANO file lacks keys {missing}")
    v = np.asarray(d["v_template"], np.float64)
    nv = v.shape[0]
    expect = {"v_template": (nv, 3), "J_regressor": (NUM_JOINTS, nv), "weights": (nv, NUM_JOINTS),
              "posedirs": (nv, 3, 9 * (NUM_JOINTS - 1)), "kintree_table": (2, NUM_JOINTS)}
    for k, s in expect.items():
        if np.shape(d[k]) != s:
            raise files.FileFormatError(p, MANO_WHAT, f"MANO key {k!r} has shape {np.shape(d[k])}, expected {s}")
    shapedirs = np.asarray(d["shapedirs"], np.float64)
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != (nv, 3) or shapedirs.shape[2] < NUM_BETAS:
        raise files.FileFormatError(p, MANO_WHAT, f"shapedirs has shape {shapedirs.shape}, expected ({nv}, 3, >=10)")
    parents = np.asarray(d["kintree_table"])[0].astype(np.int64)
    parents = np.where(parents >= 2**31, -1, parents)
    if tuple(int(x) for x in parents) != PARENTS:
        raise files.FileFormatError(p, MANO_WHAT, f"kinematic tree {parents.tolist()} differs from MANO's {list(PARENTS)}")
    faces = np.asarray(d["f"]).astype(np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= nv:
        raise files.FileFormatError(p, MANO_WHAT, f"faces 'f' must be (F, 3) indices into {nv} vertices")
    if max(MANO_TIP_VERTICES) >= nv:
        raise files.FileFormatError(p, MANO_WHAT, f"{nv} vertices is too few for MANO's fingertip ids {MANO_TIP_VERTICES}")
    weights = np.asarray(d["weights"], np.float64)
    jreg = np.asarray(d["J_regressor"], np.float64)
    comps = np.asarray(d.get("hands_components", np.eye(45)), np.float64)
    mean = np.asarray(d.get("hands_mean", np.zeros(45)), np.float64)
    if comps.shape != (45, 45) or mean.shape != (45,):
        raise files.FileFormatError(p, MANO_WHAT, f"hands_components / hands_mean must be (45, 45) / (45,)")
    for k, a in (("v_template", v), ("shapedirs", shapedirs), ("posedirs", d["posedirs"]), ("J_regressor", jreg),
                 ("weights", weights), ("hands_components", comps), ("hands_mean", mean)):
        with np.errstate(over="ignore"):  # beyond float32's range is as bad as inf
            if not np.isfinite(np.asarray(a, np.float64).astype(np.float32)).all():
                raise files.FileFormatError(p, MANO_WHAT, f"MANO key {k!r} holds NaN, inf or values beyond float32")
    part = np.argmax(weights, 1)
    rest_j = jreg @ v
    finger_axis = np.array([np.sign(rest_j[4, 0] - rest_j[0, 0]) or -1.0, 0.0, 0.0])
    palm_normal = np.asarray(MANO_PALM_NORMAL)
    normals = np.asarray(vertex_normals(jnp.asarray(v), jnp.asarray(faces)))
    mask = palm_side_mask(normals, part, rest_j, palm_normal)
    return HandModel(
        v_template=jnp.asarray(v, dtype), shapedirs=jnp.asarray(shapedirs[:, :, :NUM_BETAS], dtype),
        posedirs=jnp.asarray(d["posedirs"], dtype), j_regressor=jnp.asarray(jreg, dtype),
        weights=jnp.asarray(weights, dtype), faces=jnp.asarray(faces, jnp.int32),
        tip_vertices=jnp.asarray(MANO_TIP_VERTICES, jnp.int32), palm_mask=jnp.asarray(mask),
        part=jnp.asarray(part, jnp.int32), hands_components=jnp.asarray(comps, dtype),
        hands_mean=jnp.asarray(mean, dtype), palm_normal=jnp.asarray(palm_normal, dtype),
        finger_axis=jnp.asarray(finger_axis, dtype))
