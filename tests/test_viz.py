"""viz: PNG and GLB/PLY scenes that load back."""
import numpy as np
import trimesh

from hgd_jax import viz
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.objects import make_object
from hgd_jax.objects.pointcloud import sample_surface


def _grasps():
    g = np.tile(np.eye(4), (2, 1, 1))
    g[:, 2, 3] = [0.12, 0.15]
    g[1, :3, :3] = np.diag([1.0, -1.0, -1.0])
    return g


def test_png_is_written_and_non_empty(tmp_path):
    obj = make_object("mug", 2_000_000)
    cl = sample_surface(obj, 256, seed=0)
    hand = builtin_hand()
    out = mano_lib.forward(hand, mano_lib.ManoParams(np.zeros(48, np.float32), np.zeros(10, np.float32),
                                                     np.array([0.0, 0.1, 0.0], np.float32)))
    p = viz.plot_scene(str(tmp_path / "sub" / "s.png"), cl.points, cl.parts, cl.part_names, out.vertices, _grasps(),
                       [(0, 1, 0), (1, 0, 0)], target_point=np.zeros(3), target_rot=np.eye(3), title="t")
    data = open(p, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not [f for f in (tmp_path / "sub").iterdir() if f.name != "s.png"]  # no temp files left


def test_glb_and_ply_scenes_load_back(tmp_path):
    obj = make_object("knife", 2_000_000)
    hand = builtin_hand()
    out = mano_lib.forward(hand, mano_lib.ManoParams(np.zeros(48, np.float32), np.zeros(10, np.float32),
                                                     np.zeros(3, np.float32)))
    scene = viz.make_scene(obj, points=sample_surface(obj, 128, seed=0).points, hand_vertices=np.asarray(out.vertices),
                           hand_faces=np.asarray(hand.faces), grasps=_grasps())
    glb = viz.save_scene(str(tmp_path / "s.glb"), scene)
    back = trimesh.load(glb)
    assert isinstance(back, trimesh.Scene) and len(back.geometry) == 5  # object, cloud, hand, 2 grippers
    bounds = back.bounds
    assert bounds[1, 2] > 0.15  # the grippers are in it
    ply = viz.save_scene(str(tmp_path / "s.ply"), scene)
    mesh = trimesh.load(ply)
    assert len(mesh.faces) > len(hand.faces)
    g = viz.gripper_mesh(_grasps()[0])
    np.testing.assert_allclose(g.bounds[1, 2], 0.12 + 0.1122, atol=2e-3)
