"""Two-stage baseline (Ours-TS): unguided candidates, keep the lowest constraint loss."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import api, baselines
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model
from hgd_jax.hand import builtin, mano as mano_lib
from hgd_jax.diffusion.langevin import SamplerConfig

CFG = api.SampleConfig(model=model.small_config(), sampler=SamplerConfig(num_levels=8, steps_per_level=1,
                                                                          refine_steps=4))
NC, NK = 8, 3


@pytest.fixture(scope="module")
def setup():
    params = model.init(jax.random.PRNGKey(0), CFG.model)
    rng = np.random.default_rng(0)
    pose = np.zeros(48, np.float32)
    pose[:3] = Rotation.random(random_state=0).as_rotvec()
    p = mano_lib.mano_params(pose=pose, trans=[0.02, 0.0, -0.01])
    out = mano_lib.forward(builtin.builtin_hand(), p)
    pm = rng.choice(np.flatnonzero(np.asarray(out.palm_mask)), 64, replace=False)
    cloud = (np.asarray(out.vertices)[pm] + 0.002 * np.asarray(out.normals)[pm]).astype(np.float32)
    key = jax.random.PRNGKey(11)
    # stage 1 by hand: the same model, guidance off
    cand = api.sample(params, cloud, p, key=key, num_grasps=NC, config=dataclasses.replace(CFG, guided=False))
    return params, cloud, p, key, cand


def _check_selection(res, cand, loss):
    loss = np.asarray(loss)
    order = np.argsort(loss, kind="stable")[:NK]
    assert isinstance(res, api.SampleResult) and res.grasps.shape == (NK, 4, 4)
    assert np.all(np.diff(np.asarray(res.loss)) >= 0)  # lowest first
    np.testing.assert_allclose(res.loss[0], loss.min(), rtol=1e-5)
    np.testing.assert_array_equal(res.index, order)
    np.testing.assert_allclose(res.grasps, np.asarray(cand.grasps)[order], atol=1e-5)
    rest = np.delete(loss, order)
    assert float(np.max(res.loss)) <= float(np.min(rest)) + 1e-6  # nothing better was dropped


def test_keeps_the_lowest_loss_unguided_candidates(setup):
    params, cloud, p, key, cand = setup
    # config says guided: the baseline must still sample unguided
    res = baselines.two_stage(params, cloud, p, key=key, num_candidates=NC, num_keep=NK, config=CFG)
    _check_selection(res, cand, cand.loss)
    np.testing.assert_allclose(res.loss, np.sort(np.asarray(cand.loss))[:NK], rtol=1e-5)
    # same target (P_region, D_direct) from the demonstration as guided sampling uses
    np.testing.assert_allclose(res.target.point, cand.target.point)
    np.testing.assert_allclose(res.target.rot, cand.target.rot)
    assert int(res.source) == int(cand.source) and int(res.num_contacts) == int(cand.num_contacts) > 0
    # the loss is the guidance's constraint loss of the kept grasps
    rot, trans = res.grasps[:, :3, :3], res.grasps[:, :3, 3]
    np.testing.assert_allclose(res.loss, guidance.constraint_loss(rot, trans, res.target, guidance.default_knobs()),
                               rtol=1e-5, atol=1e-6)


def test_selection_uses_the_given_knobs(setup):
    """beta = 0: only the orientation term counts, so the kept ones are the best by angle."""
    params, cloud, p, key, cand = setup
    kn = api.default_knobs(beta=0.0, tau_direct=0.0)
    res = baselines.two_stage(params, cloud, p, key=key, num_candidates=NC, num_keep=NK, config=CFG, knobs=kn)
    _check_selection(res, cand, cand.angle)
    np.testing.assert_allclose(res.loss, res.angle, rtol=1e-5)


def test_bad_arguments_raise_value_error(setup):
    params, cloud, p, key, _ = setup
    with pytest.raises(ValueError, match="num_keep"):
        baselines.two_stage(params, cloud, p, key=key, num_candidates=4, num_keep=5, config=CFG)
    with pytest.raises(ValueError, match="num_keep"):
        baselines.two_stage(params, cloud, p, key=key, num_candidates=4, num_keep=0, config=CFG)
    with pytest.raises(ValueError, match="num_candidates"):
        baselines.two_stage(params, cloud, p, key=key, num_candidates=0, config=CFG)
    with pytest.raises(ValueError, match="NaN"):
        baselines.two_stage(params, np.full_like(cloud, np.nan), p, key=key, config=CFG)
    with pytest.raises(ValueError, match="unknown"):
        baselines.two_stage(params, cloud, {"pose": p.pose, "tsl_": p.trans}, key=key, config=CFG)
