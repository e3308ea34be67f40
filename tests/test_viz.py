"""viz: PNG and GLB/PLY scenes that load back; readable pictures (hand surface, gripper axes,
legend, no overlapping labels)."""
import numpy as np
import pytest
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


@pytest.fixture(scope="module")
def hand():
    return builtin_hand()


@pytest.fixture(scope="module")
def scene_args(hand):
    """(mug cloud, hand vertices at rest 10 cm off the mug, hand faces)."""
    obj = make_object("mug", 2_000_000)
    cl = sample_surface(obj, 256, seed=0)
    out = mano_lib.forward(hand, mano_lib.ManoParams(np.zeros(48, np.float32), np.zeros(10, np.float32),
                                                     np.array([0.0, 0.1, 0.0], np.float32)))
    return cl, np.asarray(out.vertices), np.asarray(hand.faces)


def test_png_is_written_and_non_empty(tmp_path, scene_args):
    cl, hv, hf = scene_args
    p = viz.plot_scene(str(tmp_path / "sub" / "s.png"), cl.points, cl.parts, cl.part_names, hv, _grasps(),
                       [(0, 1, 0), (1, 0, 0)], target_point=np.zeros(3), target_rot=np.eye(3), title="t",
                       hand_faces=hf)
    data = open(p, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not [f for f in (tmp_path / "sub").iterdir() if f.name != "s.png"]  # no temp files left


def test_glb_and_ply_scenes_load_back(tmp_path, hand):
    obj = make_object("knife", 2_000_000)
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


# --------------------------------------------------------------------------- readable pictures

def _texts(fig):
    """(name, window bbox) of every drawn text: tick labels inside the view, axis labels,
    titles, the legend and the figure title."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    out = []
    for k, ax in enumerate(fig.axes):
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            lo, hi = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks():  # (get_majorticklabels would re-place them in 2-D)
                t = tick.label1
                if t.get_visible() and t.get_text() and lo - 1e-9 <= tick.get_loc() <= hi + 1e-9:
                    out.append((f"axes {k} tick {t.get_text()}", t.get_window_extent(r)))
            if axis.label.get_visible() and axis.label.get_text():
                out.append((f"axes {k} {axis.label.get_text()}", axis.label.get_window_extent(r)))
        if ax.title.get_text():
            out.append((f"axes {k} title", ax.title.get_window_extent(r)))
    out += [("legend", lg.get_window_extent(r)) for lg in fig.legends]
    if fig._suptitle is not None:
        out.append(("title", fig._suptitle.get_window_extent(r)))
    return out


@pytest.mark.parametrize("views", [("iso", "top"), ("iso", "top", "front", "side"), ("front",)])
def test_no_text_overlaps_or_leaves_the_figure(scene_args, views):
    import matplotlib.pyplot as plt

    cl, hv, hf = scene_args
    fig = viz.draw_scene(cl.points, cl.parts, cl.part_names, hv, _grasps(), target_point=np.zeros(3),
                         target_rot=np.eye(3), title="mug / use -> handle", views=views, hand_faces=hf,
                         outcomes=[0, 1])
    try:
        texts = _texts(fig)
        w, h = fig.canvas.get_width_height()
        ticks = [n for n, _ in texts if " tick " in n]
        assert len(ticks) >= 4 * len(views)  # the axes are labelled at all
        for i, (name, box) in enumerate(texts):
            assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= w and box.y1 <= h, f"{name} leaves the figure"
            for other, box2 in texts[i + 1:]:
                assert not box.overlaps(box2), f"{name} overlaps {other}"
    finally:
        plt.close(fig)


def test_hand_is_a_surface_and_every_element_has_a_legend_entry(scene_args):
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    cl, hv, hf = scene_args
    fig = viz.draw_scene(cl.points, cl.parts, cl.part_names, hv, _grasps(), target_point=np.zeros(3),
                         target_rot=np.eye(3), views=("iso",), hand_faces=hf, outcomes=[0, 1])
    try:
        fig.canvas.draw()  # 3-D collections project their polygons when drawn
        polys = [c for c in fig.axes[0].collections if isinstance(c, Poly3DCollection)]
        assert len(polys) == 1 and len(polys[0].get_paths()) == len(hf)  # one polygon per hand face
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        for part in sorted(set(cl.parts.tolist())):
            assert f"cloud: {cl.part_names[part]}" in labels
        for want in ("demonstrating hand", "grasp: success (1)", "grasp: collision (1)", "P_region (target point)"):
            assert want in labels, (want, labels)
        assert any(x.startswith("approach axis") for x in labels) and any(x.startswith("closing axis") for x in labels)
        assert any(x.startswith("D_direct") for x in labels)
        # each grasp is drawn in its outcome's colour: fingers and crossbar, closing axis, approach arrow
        drawn = [tuple(np.round(ln.get_color()[:3], 3)) if not isinstance(ln.get_color(), str) else ln.get_color()
                 for ln in fig.axes[0].lines]
        for code in (0, 1):
            assert drawn.count(tuple(np.round(viz.OUTCOME_COLORS[code], 3))) == 4  # 3 outline + 1 closing
    finally:
        plt.close(fig)
    fig = viz.draw_scene(cl.points, hand_vertices=hv, grasps=_grasps(), grasp_labels=["task success", "failed"],
                         grasp_colors=[(0, 1, 0), (1, 0, 0)], views=("iso",))
    try:
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        assert "task success (1)" in labels and "failed (1)" in labels and "hand (vertices)" in labels
    finally:
        plt.close(fig)


def test_draw_scene_rejects_bad_input(scene_args):
    cl, hv, hf = scene_args
    with pytest.raises(ValueError, match="views"):
        viz.draw_scene(cl.points, views=("oblique",))
    with pytest.raises(ValueError, match="outcomes"):
        viz.draw_scene(cl.points, grasps=_grasps(), outcomes=[0])
    with pytest.raises(ValueError, match="hand_faces"):
        viz.draw_scene(cl.points, hand_vertices=hv[:10], hand_faces=hf)


def test_scene_colours_keep_away_from_the_outcome_colours():
    """The grasps must stand out, and the viewer's screenshot test tells grasps by colour:
    every other colour is far (RGB distance) from every outcome colour and unsaturated."""
    import colorsys

    outcome = np.array(list(viz.OUTCOME_COLORS.values()) + [viz.NOT_CHECKED_COLOR])
    others = np.concatenate([viz.SCENE_PART_COLORS, [viz.HAND_COLOR, viz.OBJECT_COLOR, viz.TARGET_COLOR]])
    assert np.linalg.norm(others[:, None] - outcome[None], axis=-1).min() > 0.35
    assert max(colorsys.rgb_to_hsv(*c)[1] for c in others) < 0.5
    assert min(colorsys.rgb_to_hsv(*c)[1] for c in outcome if max(c) - min(c) > 0.1) > 0.7


def test_gripper_outline_axes():
    parts = viz.gripper_outline(_grasps()[1])
    (a0, a1), = parts["approach"]
    np.testing.assert_allclose(a1 - a0, [0, 0, -0.1034], atol=1e-12)  # +z of the flipped grasp is -z
    (c0, c1), = parts["closing"]
    np.testing.assert_allclose(np.abs(c1 - c0), [0.08, 0, 0], atol=1e-12)
    assert parts["outline"].shape == (3, 2, 3)
