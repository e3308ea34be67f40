"""MJX's contact budget (SimConfig.max_geom_pairs / max_contact_points): written into the scene,
recorded only when set, and a capped check keeps the outcomes of grasps whose contacts it holds."""
import numpy as np
import pytest

from hgd_jax import sim
from tests.test_sim_check_fn import IDX, POSES, POSES8
from tests.test_sim import BAR, BOX


def test_a_contact_budget_keeps_the_outcomes_of_the_box_grasps():
    # 5 hand boxes x 1 object box: 20 contact slots; capped to the 3 nearest pairs and 8 contacts,
    # the finger masks follow the slots the cap picks at every step; the outcomes are plain
    # MuJoCo's (which ignores the cap)
    cfg = sim.default_config(chunk_size=8, max_geom_pairs=3, max_contact_points=8)
    capped = sim.make_checker([BOX, BAR], cfg)
    assert capped._scene.n_contacts == 8
    r = capped.check(IDX.ravel(), POSES.reshape(-1, 4, 4))
    want = np.stack([np.asarray(sim.reference_check(o, POSES8, sim.default_config()).outcome) for o in (BOX, BAR)])
    assert len(set(want.ravel().tolist())) >= 3  # successes, collisions, no contact and slips among them
    np.testing.assert_array_equal(np.asarray(r.outcome).reshape(2, 8), want)


def test_the_budget_is_in_the_scene_and_the_record_only_when_set():
    cfg = sim.default_config(max_contact_points=48)
    assert '<numeric name="max_contact_points" data="48"/>' in sim.mjcf.scene_xml(cfg, "", "")
    assert "<custom>" not in sim.mjcf.scene_xml(sim.default_config(), "", "")
    assert sim.config_record(cfg)["max_contact_points"] == 48 and "max_geom_pairs" not in sim.config_record(cfg)
    assert "max_contact_points" not in sim.config_record(sim.default_config())
    for bad in (0, -2, 2.5):
        with pytest.raises(ValueError, match="max_geom_pairs"):
            sim.default_config(max_geom_pairs=bad)
