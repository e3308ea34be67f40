"""Interactive 3-D viewer of a grasp scene in a web browser (viser), and its headless screenshot.

A :class:`ViewerScene` holds plain NumPy arrays: the object (mesh and cloud with part
labels), the demonstrating hand mesh, the task target (P_region and D_direct), the
denoising trajectory of the grasps (frames x grasps x 4 x 4) and each grasp's simulated
outcome.  :func:`add_scene` draws it on a ``viser.ViserServer``:

* the object mesh (translucent) and its cloud coloured by part;
* the hand mesh;
* the target: a translucent sphere of radius ``target_radius`` (the guidance's region
  tolerance) at P_region, an arrow along D_direct's approach axis (z) ending at P_region and a
  line along its closing axis (x) through P_region;
* every grasp as a Franka hand (the open hand's palm, knuckle and pad boxes,
  :data:`hgd_jax.gripper.OPEN_HAND_BOXES`) plus its outline with the approach axis
  (hand base -> grasp centre) and the closing axis (pad to pad), coloured by outcome
  (:data:`hgd_jax.viz.OUTCOME_COLORS`, ``NOT_CHECKED`` when no check ran);
* a GUI: a slider over the recorded sampling steps (moving it moves every grasp to that
  step of its chain; the colour stays the final grasp's outcome), a play button, a
  checkbox per outcome group and per scene element, and a legend.

:func:`screenshot` loads a page in headless Chromium (software WebGL, SwiftShader) and
writes a PNG.  :func:`write_scene_file` / :func:`read_scene_file` store a scene as
``.npz`` so a scene computed once can be viewed again (``python -m experiments.view
--load``).

Everything is in the object frame, metres.  Grasp poses map gripper-frame points to
object-frame points (approach +z, closing along x, :mod:`hgd_jax.gripper`).  viser is an
optional dependency (``pip install "hgd-jax[viz]"``); it is imported only by the
functions that need it.
"""
from __future__ import annotations

import html
import os
import shutil
import subprocess
import tempfile
import threading
import time
from typing import NamedTuple

import numpy as np

from hgd_jax import gripper, viz
from hgd_jax.atomic import atomic_write
from hgd_jax.processes import stop_group

NOT_CHECKED = -1  # outcome code of a grasp whose simulated check did not run
SCENE_FILE_VERSION = 1
GUI_READY_TEXT = "sampling"  # text of the viewer's GUI: once the page shows it, the scene has arrived
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


class ViewerScene(NamedTuple):
    """One scene of the viewer; NumPy arrays, object frame, metres.

    cloud (N, 3); cloud_parts (N,) int part index into ``part_names`` (-1: none);
    object_vertices (V, 3) / object_faces (T, 3) int (V = 0: no mesh);
    hand_vertices (H, 3) / hand_faces (K, 3) int (H = 0: no hand);
    target_point (3,) P_region; target_rot (3, 3) D_direct (columns: closing x, y, approach z);
    target_radius: radius [m] of the target sphere (the region tolerance tau_region);
    trajectory (F, G, 4, 4): grasp poses at the recorded steps, the last frame the final grasps;
    steps (F,) int: sampler step of each frame; num_steps: steps of the whole schedule;
    outcomes (G,) int: :mod:`hgd_jax.sim` outcome codes, ``NOT_CHECKED`` (-1) when unchecked;
    title: one line shown above the legend.
    """

    cloud: np.ndarray
    cloud_parts: np.ndarray
    part_names: tuple
    object_vertices: np.ndarray
    object_faces: np.ndarray
    hand_vertices: np.ndarray
    hand_faces: np.ndarray
    target_point: np.ndarray
    target_rot: np.ndarray
    target_radius: float
    trajectory: np.ndarray
    steps: np.ndarray
    num_steps: int
    outcomes: np.ndarray
    title: str


def make_viewer_scene(cloud, trajectory, *, cloud_parts=None, part_names=(), object_vertices=None,
                      object_faces=None, hand_vertices=None, hand_faces=None, target_point=None, target_rot=None,
                      target_radius: float = 0.01, steps=None, num_steps: int | None = None, outcomes=None,
                      title: str = "") -> ViewerScene:
    """A checked :class:`ViewerScene` from arrays (see its fields); missing parts are left out.

    ``trajectory`` may be (G, 4, 4) (final grasps only: one frame) or (F, G, 4, 4);
    ``steps`` defaults to 0..F-1 and ``num_steps`` to ``steps[-1]``; ``outcomes`` to
    ``NOT_CHECKED``.  Raises ValueError on inconsistent shapes or non-finite values."""
    cloud = np.asarray(cloud, np.float32).reshape(-1, 3)
    traj = np.asarray(trajectory, np.float32)
    if traj.ndim == 3:
        traj = traj[None]
    if traj.ndim != 4 or traj.shape[-2:] != (4, 4):
        raise ValueError(f"trajectory must be (G, 4, 4) or (F, G, 4, 4), got {np.shape(trajectory)}")
    f, g = traj.shape[:2]
    steps = np.arange(f) if steps is None else np.asarray(steps)
    parts = np.full(len(cloud), -1) if cloud_parts is None else np.asarray(cloud_parts)
    ov = np.zeros((0, 3)) if object_vertices is None else object_vertices
    of = np.zeros((0, 3)) if object_faces is None else object_faces
    hv = np.zeros((0, 3)) if hand_vertices is None else hand_vertices
    hf = np.zeros((0, 3)) if hand_faces is None else hand_faces
    scene = ViewerScene(
        cloud, parts.astype(np.int32), tuple(str(p) for p in part_names),
        np.asarray(ov, np.float32).reshape(-1, 3), np.asarray(of, np.int32).reshape(-1, 3),
        np.asarray(hv, np.float32).reshape(-1, 3), np.asarray(hf, np.int32).reshape(-1, 3),
        np.full(3, np.nan, np.float32) if target_point is None else np.asarray(target_point, np.float32),
        np.full((3, 3), np.nan, np.float32) if target_rot is None else np.asarray(target_rot, np.float32),
        float(target_radius), traj, steps.astype(np.int32),
        int(steps[-1]) if num_steps is None and len(steps) else int(num_steps or 0),
        np.full(g, NOT_CHECKED, np.int32) if outcomes is None else np.asarray(outcomes).astype(np.int32),
        str(title))
    check_scene(scene)
    return scene


def check_scene(scene: ViewerScene) -> ViewerScene:
    """Raise ValueError unless the fields of ``scene`` fit together (shapes, finite values,
    face indices in range, outcome codes known)."""
    f, g = scene.trajectory.shape[:2] if scene.trajectory.ndim == 4 else (0, 0)
    if scene.trajectory.ndim != 4 or scene.trajectory.shape[-2:] != (4, 4) or f < 1:
        raise ValueError(f"trajectory must be (F >= 1, G, 4, 4), got {scene.trajectory.shape}")
    if not np.all(np.isfinite(scene.trajectory)):
        raise ValueError("trajectory holds non-finite poses")
    if scene.steps.shape != (f,):
        raise ValueError(f"steps must be ({f},) (one per frame), got {scene.steps.shape}")
    if scene.outcomes.shape != (g,):
        raise ValueError(f"outcomes must be ({g},) (one per grasp), got {scene.outcomes.shape}")
    known = set(viz.OUTCOME_COLORS) | {NOT_CHECKED}
    if not set(scene.outcomes.tolist()) <= known:
        bad = sorted(set(scene.outcomes.tolist()) - known)
        raise ValueError(f"unknown outcome codes {bad}; known: {sorted(known)}")
    if scene.cloud.ndim != 2 or scene.cloud.shape[1] != 3 or not np.all(np.isfinite(scene.cloud)):
        raise ValueError(f"cloud must be finite (N, 3), got shape {scene.cloud.shape}")
    if scene.cloud_parts.shape != (len(scene.cloud),):
        raise ValueError(f"cloud_parts must be ({len(scene.cloud)},), got {scene.cloud_parts.shape}")
    if len(scene.cloud_parts) and scene.cloud_parts.max(initial=-1) >= len(scene.part_names):
        raise ValueError(f"cloud_parts index {scene.cloud_parts.max()} but only {len(scene.part_names)} part names")
    for name, v, fc in (("object", scene.object_vertices, scene.object_faces),
                        ("hand", scene.hand_vertices, scene.hand_faces)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}_vertices hold non-finite values")
        if len(fc) and (fc.min() < 0 or fc.max() >= len(v)):
            raise ValueError(f"{name}_faces index vertices outside 0..{len(v) - 1}")
    if scene.target_point.shape != (3,) or scene.target_rot.shape != (3, 3):
        raise ValueError("target_point must be (3,) and target_rot (3, 3)")
    if not scene.target_radius > 0:
        raise ValueError(f"target_radius must be > 0, got {scene.target_radius}")
    return scene


def has_target(scene: ViewerScene) -> bool:
    return bool(np.all(np.isfinite(scene.target_point)) and np.all(np.isfinite(scene.target_rot)))


# --------------------------------------------------------------------------- scene files

_ARRAY_FIELDS = ("cloud", "cloud_parts", "object_vertices", "object_faces", "hand_vertices", "hand_faces",
                 "target_point", "target_rot", "trajectory", "steps", "outcomes")


def write_scene_file(path, scene: ViewerScene) -> str:
    """Write ``scene`` to ``path`` (``.npz``, atomically); :func:`read_scene_file` reads it back."""
    check_scene(scene)
    arrays = {k: getattr(scene, k) for k in _ARRAY_FIELDS}
    arrays.update(part_names=np.asarray(scene.part_names, dtype=np.str_).reshape(-1),
                  target_radius=np.float64(scene.target_radius), num_steps=np.int64(scene.num_steps),
                  title=np.asarray(scene.title, dtype=np.str_), version=np.int64(SCENE_FILE_VERSION))
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def read_scene_file(path) -> ViewerScene:
    """The :class:`ViewerScene` stored by :func:`write_scene_file`; FileNotFoundError when
    missing, :class:`hgd_jax.files.FileFormatError` when damaged or inconsistent."""
    from hgd_jax import files

    what = "viewer scene file (.npz)"
    z = files.read_npz(path, what)
    version = int(files.field(z, "version", path, what))
    if version != SCENE_FILE_VERSION:
        raise files.FileFormatError(path, what, f"version {version}, this reader knows {SCENE_FILE_VERSION}")
    try:
        scene = ViewerScene(**{k: files.field(z, k, path, what) for k in _ARRAY_FIELDS},
                            part_names=tuple(str(p) for p in files.field(z, "part_names", path, what)),
                            target_radius=float(files.field(z, "target_radius", path, what)),
                            num_steps=int(files.field(z, "num_steps", path, what)),
                            title=str(files.field(z, "title", path, what)))
        return check_scene(scene)
    except files.FileFormatError:
        raise
    except (ValueError, TypeError) as e:
        raise files.FileFormatError(path, what, str(e)) from None


# --------------------------------------------------------------------------- geometry

def franka_hand_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The open Franka hand as boxes (palm, knuckles, pads; :data:`hgd_jax.gripper.OPEN_HAND_BOXES`):
    vertices (V, 3) float32 in the gripper frame [m] and faces (T, 3) int32."""
    verts, faces = [], []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)  # (8, 3)
    # two triangles per box face, outward (corner index = 4 * (sx > 0) + 2 * (sy > 0) + (sz > 0))
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    for centre, half in gripper.OPEN_HAND_BOXES:
        faces.append(tris + 8 * len(verts))
        verts.append(centre + signs * half)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


def rotation_to_wxyz(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar first (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rot, float)
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()  # (n, 4) x, y, z, w
    return q[:, [3, 0, 1, 2]].reshape(r.shape[:-2] + (4,))


def grasp_lines(poses: np.ndarray) -> np.ndarray:
    """Line segments (G, S, 2, 3) [m] of each grasp's outline and axes
    (:func:`hgd_jax.viz.gripper_outline`: marker, approach axis, closing axis)."""
    p = np.asarray(poses, float).reshape(-1, 4, 4)
    return np.stack([np.concatenate(list(viz.gripper_outline(x).values())) for x in p]) if len(p) else \
        np.zeros((0, 0, 2, 3))


def scene_bounds(scene: ViewerScene) -> tuple[np.ndarray, float]:
    """(centre (3,), radius) [m] of the object, hand, target and final grasps (Franka hands)."""
    pts = [scene.cloud, scene.object_vertices, scene.hand_vertices]
    if has_target(scene):
        pts.append(scene.target_point[None])
    final = scene.trajectory[-1].astype(float)  # (G, 4, 4)
    hv, _ = franka_hand_mesh()
    pts.append((hv[None] @ np.swapaxes(final[:, :3, :3], 1, 2) + final[:, None, :3, 3]).reshape(-1, 3))
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in pts])
    if not len(pts):
        return np.zeros(3), 0.1
    lo, hi = pts.min(0), pts.max(0)
    return 0.5 * (lo + hi), max(0.5 * float(np.linalg.norm(hi - lo)), 0.02)


def outcome_groups(outcomes: np.ndarray) -> dict[int, np.ndarray]:
    """{outcome code: indices of its grasps}, codes in ascending order, empty groups left out."""
    o = np.asarray(outcomes)
    return {int(c): np.nonzero(o == c)[0] for c in sorted(set(o.tolist()))}


def outcome_label(code: int) -> str:
    return "not checked" if code == NOT_CHECKED else viz.OUTCOME_LABELS[code]


def outcome_color(code: int) -> tuple[int, int, int]:
    """RGB 0..255 of an outcome code (``NOT_CHECKED`` included)."""
    c = viz.NOT_CHECKED_COLOR if code == NOT_CHECKED else viz.OUTCOME_COLORS[code]
    return tuple(int(round(255 * v)) for v in c)


def _rgb255(c) -> tuple[int, int, int]:
    return tuple(int(round(255 * v)) for v in c)


def legend_html(scene: ViewerScene) -> str:
    """The legend (HTML): one coloured swatch and label per scene element and outcome group."""
    def row(rgb, text, shape="border-radius:2px"):
        return (f'<div style="display:flex;align-items:center;gap:6px;margin:1px 0">'
                f'<span style="display:inline-block;width:12px;height:12px;{shape};'
                f'background:rgb{tuple(rgb)}"></span><span>{text}</span></div>')
    rows = []
    if scene.title:
        rows.append(f"<div style='font-weight:600;margin-bottom:4px'>{html.escape(scene.title)}</div>")
    for code, idx in outcome_groups(scene.outcomes).items():
        rows.append(row(outcome_color(code), f"grasp: {outcome_label(code)} ({len(idx)})"))
    if len(scene.hand_vertices):
        rows.append(row(_rgb255(viz.HAND_COLOR), "demonstrating hand"))
    if len(scene.object_vertices):
        rows.append(row(_rgb255(viz.OBJECT_COLOR), "object mesh"))
    used = sorted(set(scene.cloud_parts.tolist()) - {-1})
    for i in used:
        rows.append(row(_rgb255(viz.SCENE_PART_COLORS[i % len(viz.SCENE_PART_COLORS)]),
                        f"cloud: part {html.escape(scene.part_names[i])}", "border-radius:6px"))
    if len(scene.cloud) and not used:
        rows.append(row(_rgb255(viz.SCENE_PART_COLORS[0]), "object cloud", "border-radius:6px"))
    if has_target(scene):
        rows.append(row(_rgb255(viz.TARGET_COLOR), "target: P_region sphere, D_direct approach arrow "
                        "and closing line", "border-radius:6px"))
    rows.append("<div style='margin-top:4px;color:#555'>grasp lines: hand base to grasp centre = approach "
                "axis (+z); pad to pad = closing axis (x)</div>")
    return "<div style='font-size:0.85em'>" + "".join(rows) + "</div>"


# --------------------------------------------------------------------------- drawing

class GraspGroup(NamedTuple):
    """The grasps of one outcome in the viewer: indices into the scene's grasps, the
    batched hand meshes, their outline lines and the group's visibility checkbox."""

    code: int
    indices: np.ndarray
    hands: object  # viser BatchedMeshHandle
    lines: object  # viser LineSegmentsHandle
    checkbox: object  # viser GuiCheckboxHandle


class SceneHandles(NamedTuple):
    """What :func:`add_scene` put on the server (viser handles), for :func:`show_frame` and tests."""

    server: object  # the viser.ViserServer
    scene: ViewerScene
    elements: dict  # name -> scene-node handle (object, cloud, hand, target/...)
    groups: tuple  # GraspGroup per outcome present
    slider: object  # GuiSliderHandle over frame indices
    step_text: object  # GuiMarkdownHandle: "step s of S"
    legend: object  # GuiHtmlHandle


def _require_viser():
    try:
        import viser  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the viewer needs viser: pip install 'hgd-jax[viz]' (or pip install viser)") from e
    return viser


def frame_poses(scene: ViewerScene, frame: int, indices=None) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz (G, 4), positions (G, 3) [m]) of the grasps ``indices`` (default all) at ``frame``."""
    p = scene.trajectory[int(frame)]
    if indices is not None:
        p = p[np.asarray(indices, int)]
    return rotation_to_wxyz(p[:, :3, :3]).astype(np.float32), p[:, :3, 3].astype(np.float32)


def _step_text(scene: ViewerScene, frame: int) -> str:
    s = int(scene.steps[frame])
    phase = "start (noise)" if s == 0 else ("final grasps" if frame == len(scene.steps) - 1 else "denoising")
    return f"**step {s} of {scene.num_steps}** ({phase}; frame {frame + 1} of {len(scene.steps)})"


def _lines_of(scene: ViewerScene, frame: int, indices) -> np.ndarray:
    return grasp_lines(scene.trajectory[frame][indices]).reshape(-1, 2, 3).astype(np.float32)


def _set_visible(nodes, visible: bool) -> None:
    for node in nodes:
        node.visible = visible


def _check_frame(scene: ViewerScene, frame: int) -> int:
    n = len(scene.steps)
    if not -n <= int(frame) < n:
        raise ValueError(f"frame must be in [-{n}, {n}), got {frame}")
    return int(frame) % n


def show_frame(handles: SceneHandles, frame: int) -> None:
    """Move every grasp drawn by :func:`add_scene` to recorded frame ``frame`` (negative:
    from the end) and update the step text; the slider is not moved."""
    scene = handles.scene
    frame = _check_frame(scene, frame)
    with handles.server.atomic():
        for grp in handles.groups:
            wxyz, pos = frame_poses(scene, frame, grp.indices)
            grp.hands.batched_wxyzs = wxyz
            grp.hands.batched_positions = pos
            grp.lines.points = _lines_of(scene, frame, grp.indices)
    handles.step_text.content = _step_text(scene, frame)


def add_scene(server, scene: ViewerScene, *, frame: int = -1, point_size: float = 0.0025,
              line_width_px: float = 4.0, hand_opacity: float = 0.25,
              environment_map: bool = True) -> SceneHandles:
    """Draw ``scene`` on a ``viser.ViserServer`` (see the module doc) and add its GUI.

    frame: the recorded frame shown first (default the last: the final grasps);
    point_size: cloud point size [m]; line_width_px: grasp outline width [screen pixels];
    hand_opacity: opacity of the Franka hand boxes (their outlines stay opaque);
    environment_map: light the scene with viser's image-based lighting (off: its default
    lights only; software WebGL draws the first frame much sooner).
    Sets the scene's up direction (+z), the initial camera (looking at the scene from -y and
    +x, above; the whole scene in view) and docks the GUI panel on the right.  Returns the
    handles; moving the slider calls :func:`show_frame`.
    """
    check_scene(scene)
    first = _check_frame(scene, frame)
    _require_viser()
    sc, gui = server.scene, server.gui
    sc.set_up_direction("+z")
    centre, radius = scene_bounds(scene)
    cam = server.initial_camera
    cam.fov = np.deg2rad(45.0)
    view_dir = np.array([0.55, -0.75, 0.45])
    cam.look_at = centre
    cam.position = centre + view_dir / np.linalg.norm(view_dir) * radius / np.sin(cam.fov / 2) * 1.05
    cam.up = (0.0, 0.0, 1.0)
    gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
    gui.main_panel.dock_right()  # the 3-D view takes the space left of the panel, centred there
    if not environment_map:
        sc.configure_environment_map(hdri=None)
        sc.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(150, 150, 160),
                                intensity=2.2)

    elements = {}
    if len(scene.object_vertices):
        elements["object"] = sc.add_mesh_simple("/object/mesh", scene.object_vertices, scene.object_faces,
                                                color=_rgb255(viz.OBJECT_COLOR), opacity=0.45, side="double",
                                                cast_shadow=False, receive_shadow=False)
    if len(scene.cloud):
        parts = np.where(scene.cloud_parts < 0, 0, scene.cloud_parts)
        cols = (np.asarray(viz.SCENE_PART_COLORS)[parts % len(viz.SCENE_PART_COLORS)] * 255).astype(np.uint8)
        elements["cloud"] = sc.add_point_cloud("/object/cloud", scene.cloud, cols, point_size=point_size,
                                               point_shape="circle")
    if len(scene.hand_vertices):
        elements["hand"] = sc.add_mesh_simple("/hand", scene.hand_vertices, scene.hand_faces,
                                              color=_rgb255(viz.HAND_COLOR), opacity=0.8, side="double",
                                              cast_shadow=False, receive_shadow=False)
    if has_target(scene):
        tp, tr = scene.target_point.astype(float), scene.target_rot.astype(float)
        tc = _rgb255(viz.TARGET_COLOR)
        length = max(0.06, 0.4 * radius)
        elements["target_region"] = sc.add_icosphere("/target/region", radius=scene.target_radius, color=tc,
                                                     opacity=0.35, position=tp, cast_shadow=False,
                                                     receive_shadow=False)
        elements["target_direction"] = sc.add_arrows(
            "/target/direction", np.array([[tp - length * tr[:, 2], tp]], np.float32), tc,
            shaft_radius=0.0025, head_radius=0.006, head_length=0.015)
        half = gripper.PAD_X
        elements["target_closing"] = sc.add_line_segments(
            "/target/closing", np.array([[tp - half * tr[:, 0], tp + half * tr[:, 0]]], np.float32),
            tc, thickness=line_width_px, thickness_units="screen")

    legend = gui.add_html(legend_html(scene))
    n = len(scene.steps)
    with gui.add_folder(GUI_READY_TEXT):
        step_text = gui.add_markdown(_step_text(scene, first))
        slider = gui.add_slider("frame", min=0, max=max(n - 1, 1), step=1, initial_value=first,
                                disabled=n < 2, hint="recorded sampler steps: 0 = the prior sample, last = the "
                                                     "final grasps")
        play = gui.add_button("play the denoising", disabled=n < 2)

    hv, hf = franka_hand_mesh()
    groups = []
    with gui.add_folder("show"):
        for code, idx in outcome_groups(scene.outcomes).items():
            col = outcome_color(code)
            name = outcome_label(code).replace(" ", "_")
            wxyz, pos = frame_poses(scene, first, idx)
            hands = sc.add_batched_meshes_simple(f"/grasps/{name}/hands", hv, hf, wxyz, pos,
                                                 batched_colors=np.tile(np.array(col, np.uint8), (len(idx), 1)),
                                                 opacity=hand_opacity, lod="off", cast_shadow=False,
                                                 receive_shadow=False)
            lines = sc.add_line_segments(f"/grasps/{name}/lines", _lines_of(scene, first, idx), col,
                                         thickness=line_width_px,
                                         thickness_units="screen")
            box = gui.add_checkbox(f"grasps: {outcome_label(code)} ({len(idx)})", True)
            groups.append(GraspGroup(code, idx, hands, lines, box))
        for key, handle in elements.items():
            if key == "target_closing" or key == "target_direction":
                continue
            box = gui.add_checkbox(key.replace("_", " "), True)
            targets = [handle] + ([elements["target_direction"], elements["target_closing"]]
                                  if key == "target_region" else [])
            box.on_update(lambda ev, t=targets, b=box: _set_visible(t, b.value))
    for grp in groups:
        grp.checkbox.on_update(lambda ev, g=grp: _set_visible((g.hands, g.lines), g.checkbox.value))

    handles = SceneHandles(server, scene, elements, tuple(groups), slider, step_text, legend)
    slider.on_update(lambda ev: show_frame(handles, int(slider.value)))

    def _play(_ev):  # every recorded frame in about 3 s, the button off meanwhile
        def run():
            play.disabled = True
            try:
                for f in range(n):
                    slider.value = f  # triggers show_frame
                    time.sleep(max(0.02, 3.0 / n))
            finally:
                play.disabled = False
        threading.Thread(target=run, daemon=True).start()
    play.on_click(_play)
    return handles


# --------------------------------------------------------------------------- headless screenshots

def find_chromium() -> str | None:
    """Path of a Chromium / Chrome binary: ``$HGD_CHROMIUM`` when set, else the first of
    :data:`CHROMIUM_NAMES` on ``PATH``; None when there is none."""
    env = os.environ.get("HGD_CHROMIUM")
    if env:
        return env if os.path.isfile(env) and os.access(env, os.X_OK) else None
    for name in CHROMIUM_NAMES:
        p = shutil.which(name)
        if p:
            return p
    return None


class _DevTools:
    """A minimal Chrome DevTools Protocol client over the browser's websocket (``websockets``,
    a dependency of viser): one attached page, blocking calls."""

    def __init__(self, ws_url: str, timeout_s: float):
        from websockets.sync.client import connect

        self._ws = connect(ws_url, max_size=None, open_timeout=timeout_s)
        self._id = 0
        self._timeout = timeout_s
        self.session = None

    def call(self, method: str, params: dict | None = None, timeout_s: float | None = None) -> dict:
        import json

        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if self.session:
            msg["sessionId"] = self.session
        self._ws.send(json.dumps(msg))
        while True:
            r = json.loads(self._ws.recv(timeout=self._timeout if timeout_s is None else timeout_s))
            if r.get("id") == self._id:
                if "error" in r:
                    raise RuntimeError(f"chromium: {method} failed: {r['error']}")
                return r.get("result", {})

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})["result"].get("value")

    def close(self):
        self._ws.close()


_HIDE_NOTIFICATIONS = ("document.querySelectorAll('.mantine-Notifications-root, [class*=\"Notification\"]')"
                       ".forEach(e => e.style.display = 'none'); true")


def screenshot(url: str, path, *, size=(1280, 800), wait_for_text: str | None = None, settle_s: float = 1.0,
               timeout_s: float = 120.0, chromium: str | None = None) -> str:
    """Load ``url`` in headless Chromium with software WebGL (SwiftShader) and write a PNG of
    the page (``size`` = (width, height) pixels) to ``path`` atomically; returns ``path``.

    Drives Chromium through its DevTools protocol: opens the page, waits (real time) until
    its text contains ``wait_for_text`` (the viewer's GUI has arrived; None: only the load
    event), hides notifications (the "software WebGL" notice), then captures every
    ``settle_s`` seconds until two captures in a row are the same picture (WebGL has
    finished drawing and fading the scene in) or the time is up, and writes the last.
    Raises FileNotFoundError when no Chromium is found (:func:`find_chromium`),
    TimeoutError when the page does not show ``wait_for_text`` within ``timeout_s``
    seconds, RuntimeError when Chromium fails."""
    import base64
    import re

    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no Chromium binary (looked for $HGD_CHROMIUM and "
                                f"{', '.join(CHROMIUM_NAMES)} on PATH); on Debian: apt-get install -y chromium")
    w, h = (int(x) for x in size)
    deadline = time.monotonic() + timeout_s
    # Chromium's helpers may still touch the profile for a moment after the group is stopped:
    # a leftover temporary folder is no reason to lose the screenshot
    with tempfile.TemporaryDirectory(prefix="hgd-chromium-", ignore_cleanup_errors=True) as tmp:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-dev-shm-usage", "--hide-scrollbars",
               "--use-gl=swiftshader", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check", "--mute-audio",
               "--remote-debugging-port=0", f"--user-data-dir={os.path.join(tmp, 'profile')}",
               f"--window-size={w},{h}", "about:blank"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)  # its own process group: helpers stop with it
        lines = []
        try:
            ws_url = None
            for line in proc.stderr:  # Chromium prints the DevTools address on stderr first
                lines.append(line)
                m = re.search(r"DevTools listening on (ws://\S+)", line)
                if m:
                    ws_url = m.group(1)
                    break
                if time.monotonic() > deadline:
                    break
            if ws_url is None:
                raise RuntimeError(f"chromium did not start (exit {proc.poll()}):\n{''.join(lines)[-2000:]}")
            # keep reading stderr so Chromium never blocks on a full pipe
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            dev = _DevTools(ws_url, timeout_s)
            try:
                target = dev.call("Target.createTarget", {"url": "about:blank"})["targetId"]
                dev.session = dev.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
                dev.call("Emulation.setDeviceMetricsOverride", {"width": w, "height": h, "deviceScaleFactor": 1,
                                                                "mobile": False})
                dev.call("Page.navigate", {"url": url})
                want = "true" if wait_for_text is None else \
                    f"document.body !== null && document.body.innerText.includes({wait_for_text!r})"
                while not dev.evaluate(f"document.readyState === 'complete' && ({want})"):
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"{url} did not show {wait_for_text!r} within {timeout_s:.0f} s")
                    time.sleep(0.25)
                data = None
                while True:  # capture until two captures in a row are the same picture
                    dev.evaluate(_HIDE_NOTIFICATIONS)
                    time.sleep(settle_s)
                    left = max(5.0, deadline - time.monotonic())
                    shot = base64.b64decode(dev.call("Page.captureScreenshot", {"format": "png"},
                                                     timeout_s=left)["data"])
                    if shot == data or time.monotonic() > deadline:
                        data = shot
                        break
                    data = shot
            finally:
                dev.close()
        finally:
            stop_group(proc)
    return atomic_write(path, lambda f: f.write(data))


def serve(scene: ViewerScene, *, host: str = "127.0.0.1", port: int = 8080, frame: int = -1,
          environment_map: bool = True):
    """Start a ``viser.ViserServer`` on ``host:port`` (the next free port when taken; 0: any
    free port), draw ``scene`` on it (:func:`add_scene`) and return ``(server, handles)``;
    the caller keeps the process alive and stops it with ``server.stop()``."""
    viser = _require_viser()
    server = viser.ViserServer(host=host, port=int(port), verbose=False)
    return server, add_scene(server, scene, frame=frame, environment_map=environment_map)
