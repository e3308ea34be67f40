"""diffusion.trajectory: the recorded denoising steps are the sampler's own steps."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hgd_jax
from hgd_jax import api, se3
from hgd_jax.diffusion import langevin, probability_flow, trajectory
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.objects import make_object, sample_surface

CFG = langevin.SamplerConfig(num_levels=3, steps_per_level=2, refine_steps=2)  # 8 steps


def _pull_to_identity(rot, trans, level):
    """Score of a Gaussian around (I, 0): -log(R) for the rotation, -t for the translation."""
    return -jnp.concatenate([trans, se3.so3_log(rot)], -1)


def test_recorded_steps():
    np.testing.assert_array_equal(trajectory.recorded_steps(CFG), np.arange(9))
    np.testing.assert_array_equal(trajectory.recorded_steps(CFG, 3), [0, 3, 6, 8])  # the last step always
    np.testing.assert_array_equal(trajectory.recorded_steps(CFG, 100), [0, 8])
    with pytest.raises(ValueError, match="record_every"):
        trajectory.recorded_steps(CFG, 0)
    with pytest.raises(ValueError, match="Langevin"):
        trajectory.recorded_steps(probability_flow.default_config())


def test_langevin_trajectory_is_the_samplers_chain_and_vmaps():
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    rot0, trans0 = langevin.prior_init(jax.random.PRNGKey(4), 5)
    knobs = langevin.default_knobs(step_size=0.05)
    score = langevin.guided_score(_pull_to_identity, lambda r, t: jnp.sum(jnp.square(t - 0.3)), 2.0)
    traj = jax.vmap(lambda k: trajectory.make_langevin_trajectory(CFG)(score, rot0, trans0, k, knobs))
    end = jax.vmap(lambda k: langevin.make_langevin_sampler(CFG)(score, rot0, trans0, k, knobs))
    (rots, trans), (rot_end, trans_end) = jax.jit(lambda k: (traj(k), end(k)))(keys)  # one compile
    assert rots.shape == (2, CFG.num_steps + 1, 5, 3, 3) and trans.shape == (2, CFG.num_steps + 1, 5, 3)
    for b in range(2):  # each key's chain: starts at the start, ends at the sampler's output
        np.testing.assert_array_equal(rots[b, 0], rot0)
        np.testing.assert_array_equal(trans[b, 0], trans0)
        np.testing.assert_allclose(rots[b, -1], rot_end[b], atol=1e-6)
        np.testing.assert_allclose(trans[b, -1], trans_end[b], atol=1e-6)
    assert np.abs(np.asarray(trans[0, -1] - trans[1, -1])).max() > 1e-3  # the keys make different chains
    # every frame is a new state (noise and the score move every step), and rotations stay rotations
    assert np.all(np.abs(np.diff(np.asarray(trans[0]), axis=0)).max(axis=(1, 2)) > 0)
    np.testing.assert_allclose(np.linalg.det(np.asarray(rots)), 1.0, atol=1e-4)


@pytest.mark.filterwarnings("ignore::UserWarning")  # a fallback target (hand off the cloud) is fine here
def test_sample_trajectory_ends_at_the_grasps_of_sample():
    """The demonstration-level trajectory ends where hgd_jax.sample's function ends (same inputs,
    select='none'): the same target, the same keys, the same updates."""
    obj = make_object("mug", 2_000_000)
    cloud = sample_surface(obj, 64, seed=0).points
    hand = builtin_hand()
    params, cfg, _ = hgd_jax.load_pretrained("dit-small")  # loading is quicker than an eager init
    mano = mano_lib.ManoParams(np.zeros(48, np.float32), np.zeros(10, np.float32),
                               np.array([0.0, 0.07, 0.0], np.float32))
    config = api.SampleConfig(model=cfg, sampler=langevin.SamplerConfig(num_levels=2, steps_per_level=1,
                                                                        refine_steps=1))
    key = jax.random.PRNGKey(1)
    sample_fn = api.make_sample_fn(config, 3)  # what hgd_jax.sample runs
    traj_fn = trajectory._make_demo_trajectory_fn(config, 3, 2)  # what sample_trajectory runs

    @jax.jit  # one compile for both (their shared prefix, MANO -> target -> encoding, compiles once)
    def both(params, cloud, mano, key, knobs):
        return sample_fn(params, cloud, mano, key, knobs, hand), traj_fn(params, cloud, mano, key, knobs, hand)

    ref, (poses, target) = both(params, jnp.asarray(cloud, jnp.float32), mano, key, api.default_knobs())
    tr = trajectory.TrajectoryResult(poses, trajectory.recorded_steps(config.sampler, 2), target)
    np.testing.assert_array_equal(tr.steps, [0, 2, 3])
    assert tr.poses.shape == (3, 3, 4, 4)
    np.testing.assert_allclose(tr.poses[-1], ref.grasps, atol=1e-5)
    np.testing.assert_allclose(tr.target.point, ref.target.point, atol=1e-6)
    np.testing.assert_allclose(tr.target.rot, ref.target.rot, atol=1e-6)
    assert np.abs(np.asarray(tr.poses[0] - tr.poses[-1])).max() > 1e-3  # the start is not the end
    with pytest.raises(ValueError, match="Langevin"):
        trajectory.sample_trajectory(params, cloud, mano, key, config=api.SampleConfig(model=cfg, schedule="flow"),
                                     hand=hand)
    with pytest.raises(ValueError, match="record_every"):
        trajectory.sample_trajectory(params, cloud, mano, key, config=config, hand=hand, record_every=0)
