"""viewer: scene geometry, scene files, the viser scene and its slider, and a headless-Chromium screenshot.

The screenshot test starts ``python -m experiments.view --load`` in a subprocess, loads the
page in headless Chromium (software WebGL) and checks that the picture shows the grasps in
their outcome colours; it is skipped only when no Chromium binary is found.
"""
import colorsys
import os
import queue
import subprocess
import sys
import threading

import numpy as np
import pytest
import trimesh

from hgd_jax import gripper, viewer, viz
from hgd_jax.files import FileFormatError

viser = pytest.importorskip("viser", reason="viser is not installed (pip install 'hgd-jax[viz]')")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _pose(rot, centre):
    """Gripper pose whose grasp centre is at `centre` [m] with rotation `rot`."""
    p = np.eye(4)
    p[:3, :3] = rot
    p[:3, 3] = np.asarray(centre) - rot[:, 2] * gripper.GRASP_CENTER[2]
    return p


def _approach_from(direction, up=(0.0, 0.0, 1.0)):
    """Rotation whose approach axis (z) points along `direction`, closing axis (x) along `up` x z."""
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _scene(num_frames=3):
    """A box object, a stand-in hand, a target and 4 grasps (one per outcome 0..3) approaching
    the box from +-x and +-y, each with a straight-line trajectory from a far start."""
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.10))
    cloud, _ = trimesh.sample.sample_surface(box, 400, seed=0)
    parts = (cloud[:, 2] > 0.02).astype(int)  # top = part 1
    hand = trimesh.creation.capsule(height=0.06, radius=0.02)
    hand.apply_translation((0.0, 0.0, 0.09))
    dirs = [(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0)]  # approach directions
    final = np.stack([_pose(_approach_from(d), (0.0, 0.0, z)) for d, z in zip(dirs, (-0.03, -0.01, 0.01, 0.03))])
    start = final.copy()
    start[:, :3, 3] -= 0.15 * final[:, :3, 2]  # 15 cm back along the approach
    w = np.linspace(0, 1, num_frames)[:, None, None, None]
    traj = np.broadcast_to(final, (num_frames,) + final.shape).copy()
    traj[..., :3, 3] = ((1 - w) * start + w * final)[..., :3, 3]
    return viewer.make_viewer_scene(
        cloud, traj, cloud_parts=parts, part_names=("body", "lid"), object_vertices=box.vertices,
        object_faces=box.faces, hand_vertices=hand.vertices, hand_faces=hand.faces,
        target_point=(0.03, 0.0, 0.0), target_rot=_approach_from((-1, 0, 0)), target_radius=0.01,
        steps=np.linspace(0, 10, num_frames).astype(int), num_steps=10, outcomes=[0, 1, 2, 3], title="test box")


# --------------------------------------------------------------------------- geometry and files

def test_franka_hand_mesh_is_the_open_hand_boxes():
    v, f = viewer.franka_hand_mesh()
    boxes = gripper.OPEN_HAND_BOXES
    assert v.shape == (8 * len(boxes), 3) and f.shape == (12 * len(boxes), 3)
    lo = (boxes[:, 0] - boxes[:, 1]).min(0)
    hi = (boxes[:, 0] + boxes[:, 1]).max(0)
    np.testing.assert_allclose(v.min(0), lo, atol=1e-6)
    np.testing.assert_allclose(v.max(0), hi, atol=1e-6)
    m = trimesh.Trimesh(v, f, process=False)
    # outward faces: the signed volume is the sum of the boxes' volumes (not negative, not 0)
    np.testing.assert_allclose(m.volume, np.prod(2 * boxes[:, 1], axis=1).sum(), rtol=1e-5)


def test_grasp_lines_show_the_approach_and_closing_axes():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    pose = _pose(rot, (0.1, -0.2, 0.3))
    parts = viz.gripper_outline(pose)
    (a0, a1), = parts["approach"]
    np.testing.assert_allclose(a0, pose[:3, 3], atol=1e-12)  # from the hand base ...
    np.testing.assert_allclose(a1, (0.1, -0.2, 0.3), atol=1e-12)  # ... to the grasp centre
    (c0, c1), = parts["closing"]
    np.testing.assert_allclose(0.5 * (c0 + c1), (0.1, -0.2, 0.3), atol=1e-12)
    np.testing.assert_allclose((c1 - c0) / np.linalg.norm(c1 - c0), rot[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c1 - c0), gripper.MAX_OPENING, atol=1e-12)
    lines = viewer.grasp_lines(np.stack([pose, pose]))
    assert lines.shape[0] == 2 and lines.shape[2:] == (2, 3)
    np.testing.assert_allclose(lines[0], np.concatenate(list(parts.values())))


def test_rotation_to_wxyz_is_scalar_first():
    half_turn_z = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(np.abs(viewer.rotation_to_wxyz(half_turn_z)), [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(viewer.rotation_to_wxyz(np.eye(3)[None]), [[1, 0, 0, 0]], atol=1e-12)


def test_scene_file_round_trip_and_damaged_files(tmp_path):
    scene = _scene()
    path = viewer.write_scene_file(str(tmp_path / "s.npz"), scene)
    back = viewer.read_scene_file(path)
    for name in viewer.ViewerScene._fields:
        a, b = getattr(scene, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert a == b, name
    (tmp_path / "bad.npz").write_bytes(b"not a zip file")
    with pytest.raises(FileFormatError, match="bad.npz"):
        viewer.read_scene_file(str(tmp_path / "bad.npz"))
    arrays = dict(np.load(path))
    arrays["outcomes"] = arrays["outcomes"][:2]  # one outcome per grasp is required
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(FileFormatError, match="outcomes"):
        viewer.read_scene_file(str(tmp_path / "short.npz"))


def test_make_viewer_scene_rejects_inconsistent_input():
    g = np.tile(np.eye(4), (2, 1, 1))
    cloud = np.zeros((10, 3))
    with pytest.raises(ValueError, match="trajectory"):
        viewer.make_viewer_scene(cloud, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="outcomes"):
        viewer.make_viewer_scene(cloud, g, outcomes=[0])
    with pytest.raises(ValueError, match="unknown outcome"):
        viewer.make_viewer_scene(cloud, g, outcomes=[0, 9])
    with pytest.raises(ValueError, match="hand_faces"):
        viewer.make_viewer_scene(cloud, g, hand_vertices=np.zeros((3, 3)), hand_faces=[[0, 1, 5]])
    s = viewer.make_viewer_scene(cloud, g)  # final grasps only: one frame, not checked
    assert s.trajectory.shape == (1, 2, 4, 4) and set(s.outcomes) == {viewer.NOT_CHECKED}


# --------------------------------------------------------------------------- the viser scene

@pytest.fixture(scope="module")
def served():
    scene = _scene()
    server, handles = viewer.serve(scene, port=0)
    yield scene, server, handles
    server.stop()


def test_scene_has_one_group_per_outcome_at_the_final_frame(served):
    scene, _, handles = served
    assert [g.code for g in handles.groups] == [0, 1, 2, 3]
    for grp in handles.groups:
        np.testing.assert_array_equal(grp.indices, [grp.code])  # grasp i has outcome i
        np.testing.assert_allclose(grp.hands.batched_positions, scene.trajectory[-1][grp.indices, :3, 3], atol=1e-6)
        assert tuple(grp.hands.batched_colors[0]) == viewer.outcome_color(grp.code)
    assert {"object", "cloud", "hand", "target_region", "target_direction"} <= set(handles.elements)
    assert handles.slider.max == len(scene.steps) - 1 and handles.slider.value == len(scene.steps) - 1
    assert "step 10 of 10" in handles.step_text.content
    for code in (0, 1, 2, 3):
        assert viz.OUTCOME_LABELS[code] in handles.legend.content


def test_slider_moves_the_grasps_along_their_trajectory(served):
    scene, _, handles = served
    handles.slider.value = 0  # the GUI callback runs show_frame
    for grp in handles.groups:
        np.testing.assert_allclose(grp.hands.batched_positions, scene.trajectory[0][grp.indices, :3, 3], atol=1e-6)
        lines = np.asarray(grp.lines.points).reshape(-1, 2, 3)
        np.testing.assert_allclose(lines, viewer.grasp_lines(scene.trajectory[0][grp.indices]).reshape(-1, 2, 3),
                                   atol=1e-6)
    assert "step 0 of 10" in handles.step_text.content
    viewer.show_frame(handles, -1)
    for grp in handles.groups:
        np.testing.assert_allclose(grp.hands.batched_positions, scene.trajectory[-1][grp.indices, :3, 3], atol=1e-6)
    with pytest.raises(ValueError, match="frame"):
        viewer.show_frame(handles, len(scene.steps))
    with pytest.raises(ValueError, match="frame"):  # checked before anything is drawn
        viewer.add_scene(handles.server, scene, frame=-len(scene.steps) - 1)


def test_visibility_checkboxes_hide_their_elements(served):
    _, _, handles = served
    grp = handles.groups[1]
    grp.checkbox.value = False
    assert not grp.hands.visible and not grp.lines.visible
    grp.checkbox.value = True
    assert grp.hands.visible and grp.lines.visible


# --------------------------------------------------------------------------- headless screenshot

def _hue_mask(img, rgb, hue_tol_deg=14.0, min_sat=0.55, min_val=0.3):
    """Pixels of `img` (H, W, 3) uint8 with the hue of `rgb` (0..255), saturated and not dark.
    The renderer's colour management shifts exact values, not hues."""
    h0, s0, _ = colorsys.rgb_to_hsv(*(c / 255 for c in rgb))
    x = img.astype(float) / 255
    mx, mn = x.max(-1), x.min(-1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    d = np.maximum(mx - mn, 1e-9)
    hue = np.where(mx == r, ((g - b) / d) % 6, np.where(mx == g, (b - r) / d + 2, (r - g) / d + 4)) / 6
    dh = np.abs(hue - h0)
    dh = np.minimum(dh, 1 - dh) * 360
    return (dh <= hue_tol_deg) & (sat >= min_sat) & (mx >= min_val)


def _read_url(proc, timeout_s):
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    seen = []
    while True:
        try:
            line = lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"the viewer printed no URL within {timeout_s} s: {seen}") from None
        seen.append(line)
        if line.startswith("viewer: "):
            return line.split(" ", 1)[1].strip()


def test_screenshot_in_headless_chromium_shows_the_grasps(tmp_path):
    if viewer.find_chromium() is None:
        pytest.skip("no chromium binary on PATH (Debian: apt-get install -y chromium); $HGD_CHROMIUM names one")
    from PIL import Image

    scene_path = viewer.write_scene_file(str(tmp_path / "scene.npz"), _scene())
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "experiments.view", "--load", scene_path, "--port", "0", "--flat-light"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = _read_url(proc, timeout_s=120)
        shot = viewer.screenshot(url, str(tmp_path / "shot.png"), size=(1000, 600),
                                 wait_for_text=viewer.GUI_READY_TEXT, timeout_s=150)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (600, 1000, 3)
    view = img[:, :600]  # the 3-D view, left of the GUI panel
    assert view.reshape(-1, 3).std(0).max() > 20, "the 3-D view is (nearly) uniform"
    assert (np.abs(view.astype(int) - 255).max(-1) > 30).mean() > 0.02, "the 3-D view is (nearly) blank"
    for code in (0, 1, 2, 3):  # each outcome's grasp lines are drawn in its colour
        n = int(_hue_mask(view, viewer.outcome_color(code)).sum())
        assert n >= 25, f"{viz.OUTCOME_LABELS[code]}: only {n} pixels of its colour"
    # no grasp is unchecked here: the navy of NOT_CHECKED must be (almost) absent
    assert _hue_mask(view, viewer.outcome_color(viewer.NOT_CHECKED)).sum() < 25
