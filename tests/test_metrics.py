"""Task-oriented metric: pads on the labelled part + approach within 45 deg; half-turn symmetric."""
import numpy as np
import pytest

from hgd_jax import gripper, metrics
from hgd_jax.objects import make_object
from hgd_jax.objects.geometry import object_bounds


def _pose(rot, centre):
    p = np.eye(4)
    p[:3, :3] = rot
    p[:3, 3] = np.asarray(centre) - gripper.GRASP_CENTER[2] * rot[:, 2]
    return p


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


TOP = np.stack([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]], -1)  # x (closing) = +y, y = +x, z (approach) = -z


@pytest.fixture(scope="module")
def knife():
    obj = make_object("knife", 2_000_000)
    prims = {p.part: p for p in obj.primitives}
    return obj, np.asarray(prims["handle"].pos), np.asarray(prims["handle"].size)


def test_pads_straddling_the_handle_from_above_are_compliant(knife):
    obj, hc, _ = knife
    assert np.allclose(np.linalg.det(TOP), 1.0)
    g = _pose(TOP, hc)
    c = metrics.task_compliance(obj, g[None], "handle", TOP)
    assert c.pad_parts.tolist() == [[obj.parts.index("handle")] * 2]
    assert c.pads_on_part[0] and c.approach_ok[0] and c.compliant[0]
    assert not metrics.task_compliance(obj, g[None], "blade", TOP).compliant[0]


def test_grasp_on_another_part_is_not_compliant(knife):
    obj, hc, _ = knife
    b = object_bounds(obj)
    blade_pt = np.array([0.6 * b[1, 0], 0.0, b[1, 2] - 0.008])  # middle of the blade, below its spine
    g = _pose(TOP, blade_pt)
    c = metrics.task_compliance(obj, g[None], "handle", TOP)
    assert not c.compliant[0] and not c.pads_on_part[0] and c.approach_ok[0]
    assert metrics.task_compliance(obj, g[None], "blade", TOP).compliant[0]


@pytest.mark.parametrize("angle", [np.pi / 2, -np.pi / 2])
def test_turned_90_degrees_is_not_compliant_but_30_is(knife, angle):
    obj, hc, _ = knife
    demo = TOP
    turned = _rot_y(angle) @ TOP  # approach now horizontal
    c = metrics.task_compliance(obj, _pose(turned, hc)[None], "handle", demo)
    assert not c.approach_ok[0] and not c.compliant[0]
    assert abs(c.angle[0] - np.pi / 2) < 1e-6
    small = _rot_y(np.deg2rad(30)) @ TOP
    c30 = metrics.task_compliance(obj, _pose(small, hc)[None], "handle", demo)
    assert c30.approach_ok[0] and abs(np.degrees(c30.angle[0]) - 30) < 1e-4


def test_half_turn_about_the_approach_does_not_change_the_verdict(knife):
    obj, hc, _ = knife
    b = object_bounds(obj)
    flip = gripper.HALF_TURN_Z
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(12):  # a mix of compliant and non-compliant grasps
        R = _rot_y(rng.uniform(-1.2, 1.2)) @ TOP
        c = np.array([rng.uniform(b[0, 0], b[1, 0]), 0.0, rng.uniform(-0.01, 0.01)])
        poses.append(_pose(R, c))
    poses = np.stack(poses)
    flipped = poses.copy()
    flipped[:, :3, :3] = poses[:, :3, :3] @ flip
    a = metrics.task_compliance(obj, poses, "handle", TOP)
    f = metrics.task_compliance(obj, flipped, "handle", TOP)
    np.testing.assert_array_equal(a.compliant, f.compliant)
    np.testing.assert_array_equal(a.pad_parts, f.pad_parts[:, ::-1])  # pads swap sides
    assert a.compliant.any() and (~a.compliant).any()
    # the demonstration's own half turn does not matter either
    np.testing.assert_array_equal(a.compliant, metrics.task_compliance(obj, poses, "handle", TOP @ flip).compliant)


def test_far_away_grasp_touches_nothing(knife):
    obj, hc, _ = knife
    c = metrics.task_compliance(obj, _pose(TOP, hc + np.array([0, 0, 0.3]))[None], "handle", TOP)
    assert c.pad_parts.tolist() == [[-1, -1]] and not c.compliant[0]


def test_summarize_reports_both_parts_and_product():
    sim = np.array([1, 1, 0, 0, 1], bool)
    comp = np.array([1, 0, 1, 0, 1], bool)
    s = metrics.summarize(sim, comp, ["a", "a", "b", "b", "b"])
    assert s["n"] == 5 and s["sim"] == 60.0 and s["compliant"] == 60.0 and s["success"] == 40.0
    assert s["per_group"]["a"]["success"] == 50.0 and s["per_group"]["b"]["success"] == pytest.approx(100 / 3)
    with pytest.raises(ValueError):
        metrics.summarize(sim, comp[:3])


@pytest.mark.parametrize("shift, angle, ok", [(0.0, 0.0, True), (0.045, 0.0, True), (0.06, 0.0, False),
                                              (0.0, np.deg2rad(40), True), (0.0, np.deg2rad(50), False)])
def test_region_criterion_is_5cm_and_45deg_without_part_labels(knife, shift, angle, ok):
    _, hc, _ = knife
    target = hc + np.array([0.0, 0.0, 0.01])
    g = _pose(_rot_y(angle) @ TOP, target + np.array([shift, 0.0, 0.0]))
    assert metrics.region_criterion(g[None], target, TOP).tolist() == [ok]
    flipped = g.copy()
    flipped[:3, :3] = g[:3, :3] @ gripper.HALF_TURN_Z  # the gripper's half turn changes nothing
    assert metrics.region_criterion(flipped[None], target, TOP).tolist() == [ok]


def test_region_criterion_passes_a_grasp_the_part_metric_rejects(knife):
    """A grasp on the blade 4 cm from the target: close enough for the authors'
    criterion, off the handle for the task-compliance metric."""
    obj, hc, size = knife
    b = object_bounds(obj)
    blade_pt = np.array([0.6 * b[1, 0], 0.0, b[1, 2] - 0.008])
    target = blade_pt + np.array([-0.04, 0.0, 0.0])
    g = _pose(TOP, blade_pt)[None]
    assert metrics.region_criterion(g, target, TOP)[0]
    assert not metrics.task_compliance(obj, g, "handle", TOP).compliant[0]
