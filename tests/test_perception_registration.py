"""Registration: a known pose recovered from a partial, noisy view; jit, vmap, weights, errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from hgd_jax import se3
from hgd_jax.objects import make_object, sample_surface, to_trimesh
from hgd_jax.perception import depth, frames, registration as reg

H, W = 72, 96
K = depth.intrinsics_from_fov(W, H, 45.0)
CAMERA = frames.look_at([0.45, 0.0, 0.3], [0.0, 0.0, 0.0])  # base_from_camera
# a small configuration, so that the test compiles quickly; the defaults search more
CONFIG = reg.default_config(num_rotations=256, candidate_pool=32, num_candidates=4, global_points=96,
                            global_model_points=192, icp_points=192, icp_iterations=15, final_iterations=8)
NUM_OBS = 256


def _truth(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    base_from_object = se3.make_pose(se3.random_rotation(k1), 0.03 * jax.random.normal(k2, (3,)))
    return frames.scene_frames(CAMERA, base_from_object=base_from_object).camera_from_object


@pytest.fixture(scope="module")
def drill():
    obj = make_object("power_drill", 2_000_000)
    full = sample_surface(obj, 1024, seed=0)
    return to_trimesh(obj), full.points, full.normals


def _view(mesh, pose, seed, noise):
    img = depth.render_depth(mesh, pose, K, H, W, noise, jax.random.PRNGKey(seed))
    pts, valid = depth.depth_to_cloud(img.depth, K, img.mask)
    assert int(valid.sum()) > 100
    return depth.resample_points(pts, valid, NUM_OBS, jax.random.PRNGKey(seed + 1))


@pytest.fixture(scope="module")
def views(drill):
    mesh, _, _ = drill
    noise = depth.depth_noise(depth_std=0.001, dropout=0.1, occlusion=0.2, outliers=0.05)
    poses = [_truth(s) for s in (11, 12)]
    return jnp.stack(poses), jnp.stack([_view(mesh, p, s, noise) for s, p in zip((1, 2), poses)])


def _angles(a, b):
    """Pairwise rotation angles [deg] of (A, 3, 3) and (B, 3, 3) NumPy rotations."""
    cos = (np.einsum("aij,bij->ab", a, b) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_rotation_grid_is_even():
    rots = reg.rotation_grid(256)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rots, rots), np.broadcast_to(np.eye(3), (256, 3, 3)),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-5)
    probe = Rotation.random(300, random_state=0).as_matrix()
    assert _angles(probe, rots).min(1).max() < 35.0  # every rotation is near a grid rotation
    assert np.sort(_angles(rots, rots), 1)[:, 1].min() > 5.0  # and no two grid rotations nearly coincide


def test_recovers_a_known_pose_from_a_partial_noisy_view(drill, views):
    _, pts, nrm = drill
    truth, obs = views
    for i in range(2):
        r = reg.register(pts, nrm, obs[i], config=CONFIG)
        err = frames.pose_error(r.camera_from_object, truth[i])
        assert float(err.rotation) < 3.0 and float(err.translation) < 0.005, (i, err)
        assert float(r.inlier_fraction) > 0.8 and float(r.rmse) < 0.003
        assert float(reg.symmetric_error(pts, r.camera_from_object, truth[i])) < 0.003
        assert float(r.score) < float(r.global_score)


def test_vmap_over_objects_and_padding(drill, views):
    _, pts, nrm = drill
    truth, obs = views
    fn = jax.jit(jax.vmap(reg.make_registration(CONFIG), in_axes=(None, None, 0, 0, None)))
    # pad each view with 64 far-away points of weight 0: they must not matter
    junk = jnp.full((2, 64, 3), 5.0)
    obs_p = jnp.concatenate([obs, junk], 1)
    w = jnp.concatenate([jnp.ones((2, NUM_OBS)), jnp.zeros((2, 64))], 1)
    out = fn(pts, nrm, obs_p, w, reg.default_knobs())
    assert out.camera_from_object.shape == (2, 4, 4)
    err = frames.pose_error(out.camera_from_object, truth)
    assert float(err.rotation.max()) < 3.0 and float(err.translation.max()) < 0.005
    assert float(out.inlier_fraction.min()) > 0.8


def test_symmetric_error_ignores_symmetries():
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
    pts = jnp.asarray(trimesh.sample.sample_surface_even(cyl, 2000, seed=0)[0], jnp.float32)
    truth = se3.make_pose(jnp.eye(3), jnp.array([0.0, 0.0, 0.5]))
    spun = se3.compose(truth, se3.make_pose(se3.so3_exp(jnp.array([0.0, 0.0, 1.3])), jnp.zeros(3)))
    assert float(frames.pose_error(spun, truth).rotation) > 70.0
    assert float(reg.symmetric_error(pts, spun, truth)) < 0.002
    tilted = se3.compose(truth, se3.make_pose(se3.so3_exp(jnp.array([0.5, 0.0, 0.0])), jnp.zeros(3)))
    assert float(reg.symmetric_error(pts, tilted, truth)) > 0.005


def test_bad_inputs():
    p = np.zeros((50, 3), np.float32)
    with pytest.raises(ValueError, match="observed"):
        reg.register(p, p, np.zeros((50, 2)))
    with pytest.raises(ValueError, match="NaN"):
        reg.register(p, p, np.full((50, 3), np.nan))
    with pytest.raises(ValueError, match="weights"):
        reg.register(p, p, p, np.ones(3))
    with pytest.raises(ValueError, match="candidate_pool"):
        reg.default_config(num_candidates=100)
    with pytest.raises(ValueError, match="unknown"):
        reg.default_knobs(trunc=1.0)
