"""The camera-to-robot chain (experiments.camera_demo) end to end, tiny: 2 grasps, short schedules."""
import jax.numpy as jnp
import numpy as np
import pytest

import hgd_jax
from experiments import camera_demo as cd
from hgd_jax import se3
from hgd_jax.hand import ManoParams
from hgd_jax.perception import frames, grasp_file


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    params, model_cfg, _ = hgd_jax.load_pretrained("dit-small")
    out = tmp_path_factory.mktemp("chain") / "grasps.json"
    # a flat hand whose palm faces the drill's handle from +y (no demonstration generator: fast)
    hand = ManoParams(jnp.zeros(48), jnp.zeros(10), jnp.array([0.05, 0.035, -0.08]))
    result = cd.run_chain("power_drill", "use", params=params, model_cfg=model_cfg, sampler="tiny", num_grasps=2,
                          check_exact=False, grasps_out=str(out), camera=cd.make_camera(200, 150), mano_object=hand)
    return result, out


def test_every_stage_reports(chain):
    result, _ = chain
    names = [s["stage"] for s in result["stages"]]
    assert names[0] == "scene" and names[-1] == "simulated check in the new pose" and len(names) == 9
    assert all(s["seconds"] >= 0 and s["error"] for s in result["stages"])


def test_registrations_and_transfer_are_accurate(chain):
    result, _ = chain
    for est, true in zip(result["camera_from_object_estimated"], result["camera_from_object_true"]):
        err = frames.pose_error(est, true)
        assert float(err.rotation) < 3.0 and float(err.translation) < 0.006
    wrist = jnp.linalg.norm(result["mano_object"].trans - result["mano_object_true"].trans)
    assert float(wrist) < 0.006  # the wrist sits ~0.1 m from the drill's centre


def test_robot_frame_grasps_and_file(chain):
    result, path = chain
    cam = cd.make_camera(200, 150)
    _, est_b = result["camera_from_object_estimated"]
    want = cam.base_from_camera @ est_b @ result["grasps_object"]
    np.testing.assert_allclose(result["grasps_base"], want, atol=1e-5)
    d, ang = cd.grasp_errors(result["grasps_base"], result["grasps_base_exact"])
    assert float(d.max()) < 0.01 and float(ang.max()) < 3.0  # registration error carried into the grasps
    back = grasp_file.read_grasps(path)
    assert back.frame == "base" and back.object == result["object"]
    np.testing.assert_allclose(back.poses, result["grasps_base"], atol=1e-5)
    assert list(back.outcome) == list(grasp_file.outcome_names(result["outcome"]))


def test_check_in_pose_uses_the_true_object_frame():
    """A grasp given in the base frame at a turned object pose is checked as the same grasp
    in the object frame (upright pose: gravity stays the object's -z)."""
    obj = cd.make_object("can", 2_000_000)
    base_from_obj = cd.object_pose((0.5, 0.1), 1.1)
    # a side grasp across the can, object frame: approach along -x, fingers closing along y
    x, z = jnp.array([0.0, 1.0, 0.0]), jnp.array([-1.0, 0.0, 0.0])
    rot = jnp.stack([x, jnp.cross(z, x), z], -1)
    g_obj = se3.make_pose(rot, -0.1034 * z)[None]  # grasp centre on the can's axis
    from hgd_jax import sim
    want = sim.reference_check(obj, np.asarray(g_obj, np.float64))
    got = cd.check_in_pose(obj, base_from_obj @ g_obj, base_from_obj)
    assert got.outcome.tolist() == want.outcome.tolist()
    np.testing.assert_allclose(got.displacement_shaking, want.displacement_shaking, atol=2e-3)
