"""Depth images: back-projection, the ray-cast renderer on shapes with known depth, noise options."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from hgd_jax import se3
from hgd_jax.perception import depth

H, W = 48, 64
K = depth.intrinsics_from_fov(W, H, 60.0)


def _at(z, x=0.0, y=0.0):
    return np.asarray(se3.make_pose(jnp.eye(3), jnp.array([x, y, z])))


@pytest.fixture(scope="module")
def sphere_view():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    return mesh, depth.render_depth(mesh, _at(0.4), K, H, W)


def test_back_projection_inverts_projection():
    rng = np.random.default_rng(0)
    z = rng.uniform(0.3, 1.0, (H, W)).astype(np.float32)
    pts, valid = depth.depth_to_cloud(z, K)
    assert bool(valid.all()) and pts.shape == (H * W, 3)
    u = K.fx * pts[:, 0] / pts[:, 2] + K.cx
    v = K.fy * pts[:, 1] / pts[:, 2] + K.cy
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    np.testing.assert_allclose(u, uu.reshape(-1), atol=1e-3)
    np.testing.assert_allclose(v, vv.reshape(-1), atol=1e-3)
    np.testing.assert_allclose(pts[:, 2], z.reshape(-1), rtol=1e-6)
    mask = rng.random((H, W)) < 0.5
    z[0, 0], z[0, 1] = 0.0, np.nan
    _, valid = depth.depth_to_cloud(z, K, mask)
    want = (mask & (z > 0) & np.isfinite(z)).reshape(-1)
    np.testing.assert_array_equal(valid, want)
    with pytest.raises(ValueError, match="mask shape"):
        depth.depth_to_cloud(z, K, mask[:, :3])


def test_depth_to_cloud_jit_vmap():
    z = jnp.full((2, H, W), 0.5)
    pts, valid = jax.jit(jax.vmap(lambda d: depth.depth_to_cloud(d, K)))(z)
    assert pts.shape == (2, H * W, 3) and bool(valid.all())


def test_plane_depth_is_exact():
    box = trimesh.creation.box((0.2, 0.2, 0.01))  # face at z = -0.005 in its frame
    img = depth.render_depth(box, _at(0.5), K, H, W)
    d = np.asarray(img.depth)[np.asarray(img.mask)]
    assert len(d) > 0.1 * H * W
    np.testing.assert_allclose(d, 0.495, atol=1e-5)


def test_sphere_points_lie_on_the_sphere(sphere_view):
    mesh, img = sphere_view
    pts = depth.cloud_points(img.depth, K, img.mask)
    r = np.linalg.norm(pts - np.array([0.0, 0.0, 0.4]), axis=1)
    assert len(pts) > 50
    assert np.all(r < 0.0501) and np.all(r > 0.0485)  # the icosphere's faces sit up to 1.5 mm inside
    assert np.all(pts[:, 2] < 0.4 + 1e-3)  # only the near half is seen
    v, u = np.nonzero(np.asarray(img.mask))  # centred on the principal point
    assert abs(u.mean() - float(K.cx)) < 0.5 and abs(v.mean() - float(K.cy)) < 0.5


def test_occluder_hides_the_object(sphere_view):
    mesh, full = sphere_view
    occ = trimesh.creation.box((0.05, 0.2, 0.01))
    occ.apply_translation([0.03, 0.0, 0.3])  # camera frame: a bar in front of the sphere's right side
    img = depth.render_depth(mesh, _at(0.4), K, H, W, occluders=[occ])
    m_full, m = np.asarray(full.mask), np.asarray(img.mask)
    hidden = m_full & ~m
    assert hidden.sum() > 0.1 * m_full.sum() and not np.any(m & ~m_full)
    np.testing.assert_allclose(np.asarray(img.depth)[hidden], 0.295, atol=1e-5)  # the bar's face


def test_noise_options(sphere_view):
    mesh, clean = sphere_view
    n0 = int(np.asarray(clean.mask).sum())
    key = jax.random.PRNGKey(0)
    occl = depth.render_depth(mesh, _at(0.4), K, H, W, depth.depth_noise(occlusion=0.4), key)
    assert int(occl.mask.sum()) == pytest.approx(0.6 * n0, abs=2)
    m = np.asarray(occl.mask)
    assert np.array_equal(np.asarray(occl.depth)[m], np.asarray(clean.depth)[m])  # the rest untouched
    noisy = depth.render_depth(mesh, _at(0.4), K, H, W, depth.depth_noise(depth_std=0.003), key)
    m = np.asarray(clean.mask)
    diff = np.asarray(noisy.depth)[m] - np.asarray(clean.depth)[m]
    assert np.std(diff) == pytest.approx(0.003, rel=0.2) and abs(np.mean(diff)) < 1e-3
    out = depth.render_depth(mesh, _at(0.4), K, H, W, depth.depth_noise(outliers=0.2, outlier_range=0.1), key)
    m = np.asarray(out.mask)
    moved = np.abs(np.asarray(out.depth)[m] - np.asarray(clean.depth)[m]) > 1e-6
    assert 0.1 < moved.mean() < 0.3
    drop = depth.render_depth(mesh, _at(0.4), K, H, W, depth.depth_noise(dropout=0.5), key)
    assert 0.3 * n0 < int(drop.mask.sum()) < 0.7 * n0
    with pytest.raises(ValueError, match="fraction"):
        depth.depth_noise(occlusion=1.5)


def test_resample_points_only_valid():
    pts = jnp.arange(30.0).reshape(10, 3)
    valid = jnp.array([1, 0, 1, 0, 0, 0, 0, 1, 0, 0], bool)
    out = np.asarray(depth.resample_points(pts, valid, 7, jax.random.PRNGKey(0)))
    assert out.shape == (7, 3)
    rows = set(map(tuple, np.asarray(pts)[np.asarray(valid)].tolist()))
    assert set(map(tuple, out.tolist())) == rows  # every valid point, repeated, no invalid one
    many = np.asarray(depth.resample_points(pts, jnp.ones(10, bool), 6, jax.random.PRNGKey(1)))
    assert len(set(map(tuple, many.tolist()))) == 6  # without replacement when enough


def test_render_rejects_bad_pose():
    with pytest.raises(ValueError, match="rigid"):
        depth.render_depth(trimesh.creation.box(), np.eye(4) * 2, K, H, W)
