"""SO(3) / SE(3) maths in pure JAX.

Conventions (used everywhere in hgd_jax):
- A rotation is a (..., 3, 3) matrix acting on column vectors.
- A pose is a (..., 4, 4) homogeneous matrix ``[[R, t], [0, 0, 0, 1]]`` mapping points
  of the child frame (e.g. the gripper frame) into the parent frame (e.g. the object
  frame): ``p_parent = R @ p_child + t``.  Translations are in metres unless a docstring
  says otherwise.
- Quaternions are scalar-first ``(w, x, y, z)`` (MuJoCo's order; scipy uses ``(x, y, z, w)``).
- A twist / tangent 6-vector is ``(v, omega)``: translation part first, rotation part last.
- All functions broadcast over leading batch dimensions and are jit/vmap/grad friendly
  (gradients stay finite at the identity and near a half turn).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS_SMALL = 1e-6  # below this angle (rad) Taylor series are used


def hat(omega: jax.Array) -> jax.Array:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with ``hat(a) @ b == cross(a, b)``."""
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def vee(mat: jax.Array) -> jax.Array:
    """(..., 3, 3) skew part -> (..., 3); inverse of :func:`hat` on skew matrices."""
    return 0.5 * jnp.stack(
        [mat[..., 2, 1] - mat[..., 1, 2], mat[..., 0, 2] - mat[..., 2, 0], mat[..., 1, 0] - mat[..., 0, 1]],
        -1,
    )


def _safe_norm(x: jax.Array, axis=-1) -> tuple[jax.Array, jax.Array]:
    """Norm with a finite gradient at zero. Returns (norm, is_small)."""
    sq = jnp.sum(x * x, axis=axis)
    small = sq < _EPS_SMALL**2
    safe_sq = jnp.where(small, 1.0, sq)
    return jnp.where(small, 0.0, jnp.sqrt(safe_sq)), small


def so3_exp(omega: jax.Array) -> jax.Array:
    """Rodrigues' formula: axis-angle (..., 3) [rad] -> rotation matrix (..., 3, 3)."""
    theta, small = _safe_norm(omega)
    theta2 = theta * theta
    safe_theta = jnp.where(small, 1.0, theta)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(safe_theta) / safe_theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(safe_theta)) / (safe_theta * safe_theta))
    k = hat(omega)
    eye = jnp.eye(3, dtype=omega.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: jax.Array) -> jax.Array:
    """Rotation matrix (..., 3, 3) -> axis-angle (..., 3) with angle in [0, pi].

    Goes through the quaternion, which is well conditioned everywhere, including at the
    identity and at a half turn (where the trace formula loses the axis).
    """
    return quat_to_axis_angle(matrix_to_quat(rot))


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """Unit quaternion (..., 4) wxyz -> axis-angle (..., 3), angle in [0, pi]."""
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0 picks the angle <= pi
    w = jnp.clip(q[..., 0], -1.0, 1.0)
    xyz = q[..., 1:]
    s, small = _safe_norm(xyz)
    angle = 2.0 * jnp.arctan2(s, w)
    safe_s = jnp.where(small, 1.0, s)
    # near identity: angle/s -> 2/w (1 + s^2/(3 w^2)); w ~ 1 there
    factor = jnp.where(small, 2.0 / jnp.maximum(w, 1e-6), angle / safe_s)
    return factor[..., None] * xyz


def axis_angle_to_quat(omega: jax.Array) -> jax.Array:
    """Axis-angle (..., 3) -> unit quaternion (..., 4) wxyz."""
    theta, small = _safe_norm(omega)
    safe_theta = jnp.where(small, 1.0, theta)
    half = 0.5 * theta
    k = jnp.where(small, 0.5 - theta * theta / 48.0, jnp.sin(0.5 * safe_theta) / safe_theta)
    return jnp.concatenate([jnp.cos(half)[..., None], k[..., None] * omega], -1)


def quat_to_matrix(q: jax.Array) -> jax.Array:
    """Quaternion (..., 4) wxyz (normalised here) -> rotation matrix (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(rot: jax.Array) -> jax.Array:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) wxyz with w >= 0.

    Shepperd's method: of the four candidate formulas the one with the largest
    denominator is chosen, so it is accurate for every rotation.
    """
    m = rot
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
            jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4); candidate i has 4 q_i^2 at index i
    diag = jnp.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr, 1 + 2 * m[..., 2, 2] - tr], -1)
    idx = jnp.argmax(diag, axis=-1)
    best = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    q = best / jnp.linalg.norm(best, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def quat_multiply(q1: jax.Array, q2: jax.Array) -> jax.Array:
    """Hamilton product of wxyz quaternions: rotation q1 after q2."""
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def geodesic_distance(r1: jax.Array, r2: jax.Array) -> jax.Array:
    """Angle [rad] of the rotation taking r1 to r2, in [0, pi]; (..., 3, 3) x2 -> (...).

    atan2(|vee(rel)|, (tr(rel) - 1) / 2) = atan2(sin a, cos a) of rel = r1^T r2: accurate over
    the whole range (about 1e-6 rad in float32) and, unlike the quaternion of rel, no branches,
    which keeps the guidance gradient that differentiates it short."""
    rel = jnp.swapaxes(r1, -1, -2) @ r2
    s, _ = _safe_norm(vee(rel))
    c = 0.5 * (jnp.trace(rel, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(s, c)


def random_rotation(key: jax.Array, shape: tuple[int, ...] = (), dtype=jnp.float32) -> jax.Array:
    """Rotations drawn uniformly (Haar measure) on SO(3): normalised Gaussian quaternions."""
    q = jax.random.normal(key, (*shape, 4), dtype)
    return quat_to_matrix(q)


# --- poses -----------------------------------------------------------------------------

def make_pose(rot: jax.Array, trans: jax.Array) -> jax.Array:
    """(..., 3, 3), (..., 3) -> (..., 4, 4) homogeneous pose."""
    batch = jnp.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    rot = jnp.broadcast_to(rot, (*batch, 3, 3))
    trans = jnp.broadcast_to(trans, (*batch, 3))
    top = jnp.concatenate([rot, trans[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), (*batch, 1, 4))
    return jnp.concatenate([top, bottom], -2)


def pose_rot(pose: jax.Array) -> jax.Array:
    return pose[..., :3, :3]


def pose_trans(pose: jax.Array) -> jax.Array:
    return pose[..., :3, 3]


def compose(a: jax.Array, b: jax.Array) -> jax.Array:
    """Pose a after pose b (``a @ b``), (..., 4, 4)."""
    ra, ta = pose_rot(a), pose_trans(a)
    rb, tb = pose_rot(b), pose_trans(b)
    return make_pose(ra @ rb, jnp.einsum("...ij,...j->...i", ra, tb) + ta)


def invert(pose: jax.Array) -> jax.Array:
    """Inverse of a rigid pose without a general matrix inverse."""
    r, t = pose_rot(pose), pose_trans(pose)
    rt = jnp.swapaxes(r, -1, -2)
    return make_pose(rt, -jnp.einsum("...ij,...j->...i", rt, t))


def transform_points(pose: jax.Array, points: jax.Array) -> jax.Array:
    """Apply pose (..., 4, 4) to points (..., P, 3) -> (..., P, 3)."""
    return jnp.einsum("...ij,...pj->...pi", pose_rot(pose), points) + pose_trans(pose)[..., None, :]


def _left_jacobian_coeffs(theta, small):
    safe = jnp.where(small, 1.0, theta)
    t2 = theta * theta
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(safe)) / (safe * safe))
    c = jnp.where(small, 1.0 / 6.0 - t2 / 120.0, (safe - jnp.sin(safe)) / (safe * safe * safe))
    return b, c


def se3_exp(xi: jax.Array) -> jax.Array:
    """Exponential map of se(3): twist (..., 6) = (v, omega) -> pose (..., 4, 4)."""
    v, omega = xi[..., :3], xi[..., 3:]
    theta, small = _safe_norm(omega)
    b, c = _left_jacobian_coeffs(theta, small)
    k = hat(omega)
    eye = jnp.eye(3, dtype=xi.dtype)
    jac = eye + b[..., None, None] * k + c[..., None, None] * (k @ k)
    return make_pose(so3_exp(omega), jnp.einsum("...ij,...j->...i", jac, v))


def se3_log(pose: jax.Array) -> jax.Array:
    """Logarithm of SE(3): pose (..., 4, 4) -> twist (..., 6) = (v, omega)."""
    omega = so3_log(pose_rot(pose))
    theta, small = _safe_norm(omega)
    safe = jnp.where(small, 1.0, theta)
    half = 0.5 * safe
    # V^{-1} = I - K/2 + d K^2, d = (1 - theta/2 cot(theta/2)) / theta^2
    d = jnp.where(small, 1.0 / 12.0 + theta * theta / 720.0, (1.0 - half / jnp.tan(half)) / (safe * safe))
    k = hat(omega)
    eye = jnp.eye(3, dtype=pose.dtype)
    vinv = eye - 0.5 * k + d[..., None, None] * (k @ k)
    v = jnp.einsum("...ij,...j->...i", vinv, pose_trans(pose))
    return jnp.concatenate([v, omega], -1)


def is_rigid(pose: jax.Array, atol: float = 1e-4) -> jax.Array:
    """True where pose is a finite rigid transform: orthonormal R, det +1, last row 0 0 0 1."""
    r = pose_rot(pose)
    eye = jnp.eye(3, dtype=pose.dtype)
    ortho = jnp.all(jnp.abs(jnp.swapaxes(r, -1, -2) @ r - eye) < atol, axis=(-1, -2))
    det_ok = jnp.abs(jnp.linalg.det(r) - 1.0) < atol
    row_ok = jnp.all(jnp.abs(pose[..., 3, :] - jnp.array([0.0, 0.0, 0.0, 1.0], pose.dtype)) < atol, axis=-1)
    finite = jnp.all(jnp.isfinite(pose), axis=(-1, -2))
    return ortho & det_ok & row_ok & finite
