"""Fidelity measures (hgd_jax.sim.fidelity) and the mesh-fidelity benchmark's bookkeeping."""
import json

import numpy as np
import pytest
import trimesh

from benchmarks import mesh_fidelity
from hgd_jax.sim import fidelity


def test_exact_shapes_score_one():
    box = trimesh.creation.box((0.04, 0.05, 0.06))
    hulls = [np.asarray(box.vertices)]
    assert fidelity.volume_ratio(box, hulls) == pytest.approx(1.0, abs=1e-9)
    assert fidelity.voxel_iou(box, hulls, resolution=16) == pytest.approx(1.0)
    # one hull over a torus fills its hole: the ratio and IoU say so
    torus = trimesh.creation.torus(0.035, 0.01, major_sections=24, minor_sections=12)
    filled = [np.asarray(torus.vertices)]
    assert fidelity.volume_ratio(torus, filled) > 1.6  # 1.72
    assert fidelity.voxel_iou(torus, filled, resolution=24) < 0.65  # 0.57


def test_inside_tests():
    sphere = trimesh.creation.icosphere(3, radius=0.03)
    inside = fidelity.mesh_inside_grid(sphere, fidelity.grid_axes(sphere.bounds, 30))
    assert inside.mean() == pytest.approx(np.pi / 6, abs=0.02)  # sphere / its bounding cube
    two = [np.asarray(trimesh.creation.box((0.02, 0.02, 0.02)).vertices) + off for off in ([0, 0, 0], [0.05, 0, 0])]
    got = fidelity.hulls_inside(two, np.array([[0, 0, 0], [0.05, 0, 0.005], [0.025, 0, 0], [0, 0, 0.011]]))
    assert list(got) == [True, True, False, False]
    assert fidelity.union_volume(two) == pytest.approx(2 * 0.02 ** 3)
    with pytest.raises(ValueError, match="watertight"):
        fidelity.volume_ratio(trimesh.Trimesh(sphere.vertices, sphere.faces[:-4]), two)


def test_same_object_agrees_with_itself():
    box = trimesh.creation.box((0.04, 0.04, 0.08))
    obj = fidelity.hulls_object([np.asarray(box.vertices)])
    from hgd_jax.objects.antipodal import sample_antipodal

    poses = sample_antipodal(obj, 3, seed=0).poses
    a, b, agree = fidelity.grasp_agreement(obj, obj, poses)
    assert len(a) == len(poses) == 3 and agree.all() and np.array_equal(a, b)


def test_benchmark_rows_resume_and_aggregate(tmp_path):
    rows = [dict(name=f"m{i}", family="torus", hulls=4 + i, max_vertices=32, reference_hulls=20, volume_ratio=1.0 + i,
                 iou=0.9 - 0.1 * i, reference_iou=0.98, grasps=10, agree=10 - i) for i in range(2)]
    path = tmp_path / "rows.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + '\n{"name": "cut sh')  # a killed run's last line
    assert [r["name"] for r in mesh_fidelity.read_rows(path)] == ["m0", "m1"]
    agg = mesh_fidelity.aggregate(rows)
    assert agg["agreement"] == pytest.approx(19 / 20) and agg["iou_min"] == pytest.approx(0.8)
    assert agg["meshes"] == 2 and agg["volume_ratio_max"] == pytest.approx(2.0)


def test_perturb_poses_moves_the_grasp_centre_by_shift_and_turns_by_angle():
    from scipy.spatial.transform import Rotation

    from hgd_jax import gripper
    from hgd_jax.sim import fidelity

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (16, 1, 1))
    poses[:, :3, :3] = Rotation.random(16, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 0.1, (16, 3))
    moved = fidelity.perturb_poses(poses, 5e-4, np.deg2rad(0.5), seed=3)
    centre = lambda p: np.einsum("bij,j->bi", p[:, :3, :3], gripper.GRASP_CENTER) + p[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centre(moved) - centre(poses), axis=1), 5e-4, rtol=1e-6)
    rel = np.einsum("bji,bjk->bik", poses[:, :3, :3], moved[:, :3, :3])
    np.testing.assert_allclose(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1), np.deg2rad(0.5), rtol=1e-6)
    np.testing.assert_array_equal(fidelity.perturb_poses(poses, 5e-4, 0.01, seed=3),
                                  fidelity.perturb_poses(poses, 5e-4, 0.01, seed=3))
