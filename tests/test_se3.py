"""SE(3)/SO(3) maths against scipy.spatial.transform and scipy.linalg.expm."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from hgd_jax import se3

jax.config.update("jax_enable_x64", False)


def _rng(seed):
    return np.random.default_rng(seed)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-4, np.pi])
def test_exp_log_match_scipy(angle):
    rng = _rng(0)
    axis = rng.normal(size=(16, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    rv = axis * angle
    ours = np.asarray(se3.so3_exp(jnp.asarray(rv, jnp.float32)))
    ref = Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(ours, ref, atol=2e-6)
    back = np.asarray(se3.so3_log(jnp.asarray(ref, jnp.float32)))
    # the log is unique up to the sign ambiguity at exactly pi
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), ref, atol=2e-5)
    assert np.all(np.linalg.norm(back, axis=-1) <= np.pi + 1e-5)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(back, rv, atol=2e-5)


def test_quaternion_roundtrip_and_scipy_order():
    rots = Rotation.random(64, random_state=1)
    q_xyzw = rots.as_quat()
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], -1)
    np.testing.assert_allclose(se3.quat_to_matrix(jnp.asarray(q_wxyz, jnp.float32)), rots.as_matrix(), atol=2e-6)
    q = np.asarray(se3.matrix_to_quat(jnp.asarray(rots.as_matrix(), jnp.float32)))
    sign = np.sign(q[:, :1] * q_wxyz[:, :1])
    np.testing.assert_allclose(q * sign, q_wxyz, atol=2e-6)
    aa = se3.quat_to_axis_angle(se3.axis_angle_to_quat(jnp.asarray(rots.as_rotvec(), jnp.float32)))
    np.testing.assert_allclose(aa, rots.as_rotvec(), atol=3e-5)


def test_quat_multiply_matches_matrix_product():
    a, b = Rotation.random(2, random_state=3)
    qa = jnp.asarray(np.roll(a.as_quat(), 1), jnp.float32)
    qb = jnp.asarray(np.roll(b.as_quat(), 1), jnp.float32)
    np.testing.assert_allclose(se3.quat_to_matrix(se3.quat_multiply(qa, qb)), (a * b).as_matrix(), atol=2e-6)


def test_geodesic_distance_matches_scipy():
    r1, r2 = Rotation.random(50, random_state=4), Rotation.random(50, random_state=5)
    ref = (r1.inv() * r2).magnitude()
    ours = se3.geodesic_distance(jnp.asarray(r1.as_matrix(), jnp.float32), jnp.asarray(r2.as_matrix(), jnp.float32))
    np.testing.assert_allclose(ours, ref, atol=5e-5)


def test_random_rotation_is_uniform():
    r = np.asarray(se3.random_rotation(jax.random.PRNGKey(0), (20000,)))
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    # Haar measure: E[R] = 0 and the angle density is (1 - cos a) / pi, mean angle pi/2 + 2/pi
    assert np.abs(r.mean(0)).max() < 0.03
    ang = Rotation.from_matrix(r.astype(np.float64)).magnitude()
    assert abs(ang.mean() - (np.pi / 2 + 2 / np.pi)) < 0.02


def test_se3_exp_log_vs_expm():
    rng = _rng(6)
    for scale in [1e-8, 0.3, 3.0]:
        xi = rng.normal(size=(8, 6)) * scale
        xi[:, 3:] = np.clip(xi[:, 3:], -1.5, 1.5)
        ref = np.stack([scipy.linalg.expm(np.block([[_hat(w), v[:, None]], [np.zeros((1, 4))]]))
                        for v, w in zip(xi[:, :3], xi[:, 3:])])
        ours = np.asarray(se3.se3_exp(jnp.asarray(xi, jnp.float32)))
        np.testing.assert_allclose(ours, ref, atol=2e-5)
        np.testing.assert_allclose(se3.se3_log(jnp.asarray(ref, jnp.float32)), xi, atol=5e-5)


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_compose_invert_transform():
    rng = _rng(7)
    rots = Rotation.random(10, random_state=8).as_matrix()
    a = np.tile(np.eye(4), (10, 1, 1)); a[:, :3, :3] = rots; a[:, :3, 3] = rng.normal(size=(10, 3))
    b = np.roll(a, 1, axis=0)
    np.testing.assert_allclose(se3.compose(jnp.asarray(a), jnp.asarray(b)), a @ b, atol=1e-5)
    np.testing.assert_allclose(se3.invert(jnp.asarray(a)), np.linalg.inv(a), atol=1e-5)
    pts = rng.normal(size=(10, 5, 3))
    ref = np.einsum("bij,bpj->bpi", a[:, :3, :3], pts) + a[:, None, :3, 3]
    np.testing.assert_allclose(se3.transform_points(jnp.asarray(a), jnp.asarray(pts)), ref, atol=1e-5)
    assert bool(jnp.all(se3.is_rigid(jnp.asarray(a, jnp.float32))))
    bad = a.copy(); bad[0, 0, 0] = 2.0
    assert not bool(se3.is_rigid(jnp.asarray(bad, jnp.float32))[0])


@pytest.mark.parametrize("angle", [0.0, 1e-7, np.pi - 1e-3])
def test_gradients_finite_at_singular_points(angle):
    w = jnp.array([angle, 0.0, 0.0], jnp.float32)
    g1 = jax.grad(lambda x: jnp.sum(se3.so3_exp(x) * jnp.arange(9.0).reshape(3, 3)))(w)
    g2 = jax.jacobian(lambda x: se3.so3_log(se3.so3_exp(x)))(w)
    assert np.all(np.isfinite(g1)) and np.all(np.isfinite(g2))
    if angle < 1.0:  # the log inverts the exp: its Jacobian at a small angle is the identity
        np.testing.assert_allclose(g2, np.eye(3), atol=1e-3)


@pytest.mark.parametrize("angle", [0.0, 1e-4, 0.3, np.pi / 2, np.pi - 1e-3, np.pi])
def test_geodesic_distance_at_small_and_half_turn_angles(angle):
    axes = np.random.default_rng(2).normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    r1 = Rotation.random(200, random_state=6)
    r2 = r1 * Rotation.from_rotvec(axes * angle)
    ours = se3.geodesic_distance(jnp.asarray(r1.as_matrix(), jnp.float32), jnp.asarray(r2.as_matrix(), jnp.float32))
    np.testing.assert_allclose(ours, angle, atol=2e-6)
    grad = jax.grad(lambda r: jnp.sum(se3.geodesic_distance(r, jnp.asarray(r2.as_matrix(), jnp.float32))))
    assert bool(jnp.all(jnp.isfinite(grad(jnp.asarray(r1.as_matrix(), jnp.float32)))))
