"""sim.scenes: demo objects and perturbed antipodal test grasps that spread over the outcomes."""
import numpy as np

from hgd_jax import gripper
from hgd_jax import sim
from hgd_jax.objects.geometry import ObjectSDF
from hgd_jax.sim import scenes


def test_spread_grasps_are_rigid_deterministic_and_near_the_object():
    obj = scenes.demo_objects(6, seed=2, kind="mixed")[4]  # the mug
    g = scenes.spread_grasps(obj, 40, seed=3)
    assert g.shape == (40, 4, 4)
    R = g[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(g[:, 3], np.broadcast_to([0, 0, 0, 1.0], (40, 4)))
    np.testing.assert_array_equal(g, scenes.spread_grasps(obj, 40, seed=3))
    assert not np.array_equal(g, scenes.spread_grasps(obj, 40, seed=4))
    centre = np.einsum("nij,j->ni", R, gripper.GRASP_CENTER) + g[:, :3, 3]
    d = ObjectSDF(obj)(centre)
    assert np.all(d < 0.05)  # grasp centres within a few centimetres of the object ...
    assert np.ptp(d) > 0.005  # ... but not all at one depth: perturbed
    assert len(np.unique(g.round(9), axis=0)) == 40  # repeats of a candidate are perturbed differently


def test_spread_grasps_cover_several_outcomes():
    objs = scenes.demo_objects(6, seed=2, kind="mixed")
    outcome = np.concatenate([np.asarray(sim.reference_check(o, scenes.spread_grasps(o, 16, seed=100 + i)).outcome)
                              for i, o in enumerate(objs[:3])])
    for code in (sim.SUCCESS, sim.COLLISION, sim.SLIPPED):
        assert (outcome == code).any(), (sim.OUTCOME_NAMES[code], np.bincount(outcome, minlength=5))
    assert (outcome == sim.SUCCESS).mean() < 0.8  # not a grasp planner
