"""baselines.antipodal: cloud antipodal candidates, the lowest constraint loss kept; the hand pose when none."""
import jax.numpy as jnp
import numpy as np

from hgd_jax import api, se3
from hgd_jax.baselines.antipodal import antipodal_two_stage
from hgd_jax.diffusion import guidance
from hgd_jax.objects import make_object
from hgd_jax.objects.antipodal import sample_antipodal_cloud
from hgd_jax.objects.pointcloud import random_camera, sample_partial


def _views(n=4):
    obj = make_object("mug", 2_000_000)
    vs = [sample_partial(obj, 512, camera=random_camera(np.random.default_rng([0, k])), seed=k) for k in range(n)]
    return np.concatenate([v.points for v in vs]), np.concatenate([v.normals for v in vs])


TARGET = guidance.GraspTarget(jnp.array([0.0, 0.0, 0.03], jnp.float32), jnp.eye(3, dtype=jnp.float32))
KNOBS = guidance.default_knobs()


def test_keeps_the_lowest_loss_candidate():
    pts, nrm = _views()
    r = antipodal_two_stage(pts, nrm, TARGET, KNOBS, seed=3, num_candidates=50)
    cands = sample_antipodal_cloud(pts, nrm, 50, seed=3).poses
    assert r.num_candidates == len(cands) == 50
    c = jnp.asarray(cands, jnp.float32)
    loss = np.asarray(guidance.constraint_loss(se3.pose_rot(c), se3.pose_trans(c), TARGET, KNOBS))
    np.testing.assert_array_equal(r.pose, cands[int(np.argmin(loss))])
    np.testing.assert_allclose(r.loss, loss.min(), rtol=1e-6)
    assert loss.max() > loss.min()  # the filter chose among different losses
    # another target moves the choice
    far = guidance.GraspTarget(jnp.array([0.04, 0.0, -0.03], jnp.float32), se3.so3_exp(jnp.array([1.6, 0.0, 0.0])))
    assert not np.array_equal(antipodal_two_stage(pts, nrm, far, KNOBS, seed=3, num_candidates=50).pose, r.pose)


def test_no_candidate_gives_the_hand_pose():
    xy = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 2))
    pts = np.concatenate([xy, np.zeros((200, 1))], 1)  # a flat patch facing +z: no opposite contacts
    nrm = np.tile([0.0, 0.0, 1.0], (200, 1))
    r = antipodal_two_stage(pts, nrm, TARGET, KNOBS, seed=0)
    assert r.num_candidates == 0 and np.isnan(r.loss)
    np.testing.assert_allclose(r.pose, np.asarray(api.hand_pose(TARGET)), atol=1e-7)
