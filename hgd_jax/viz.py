"""Pictures and 3-D scenes of an object, a demonstrating hand and generated grasps.

- :func:`draw_scene` -> a matplotlib Figure, :func:`plot_scene` -> PNG (Agg backend, no
  display needed): the object cloud coloured by part, the hand as a shaded translucent
  surface (its mesh faces; dots only when no faces are given), the task target
  (P_region and the D_direct approach arrow with its closing line) and every grasp as a
  gripper outline (fingers and crossbar) with its approach axis (an arrow from the hand
  base to the grasp centre, +z) and closing axis (dashed, pad to pad, x), from two or
  more orthographic viewpoints, with one legend entry per element and a few tick labels
  per axis in centimetres (edge-on axes unlabelled) so that no two labels overlap.
- :func:`make_scene` / :func:`save_scene` -> a :class:`trimesh.Scene` (object mesh or cloud,
  hand mesh, grippers as thin cylinders) written as GLB (``.glb``) or PLY (``.ply``, one
  merged coloured mesh) that any viewer opens.
- The colours shared with the web viewer (:mod:`hgd_jax.viewer`): :data:`OUTCOME_COLORS`
  (simulated outcome codes of :mod:`hgd_jax.sim`), :data:`SCENE_PART_COLORS` (muted, far
  from every outcome colour), :data:`HAND_COLOR`, :data:`OBJECT_COLOR`, :data:`TARGET_COLOR`.

Everything is in the object frame, metres.  Grasp poses (G, 4, 4) map gripper-frame
points to object-frame points (approach +z, closing along x).
"""
from __future__ import annotations

import os

import numpy as np

from hgd_jax.atomic import atomic_write, atomic_write_bytes

# Saturated part colours (matplotlib's tab10): the training-world gallery
# (experiments.world_gallery) colours mesh faces by part with them.
PART_COLORS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                        [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5]])
# Outcome codes of hgd_jax.sim (SUCCESS, COLLISION, NO_CONTACT, SLIPPED, UNSTABLE) -> RGB in [0, 1].
OUTCOME_COLORS = {0: (0.1, 0.7, 0.1), 1: (0.85, 0.1, 0.1), 2: (0.95, 0.6, 0.0), 3: (0.6, 0.2, 0.8),
                  4: (0.3, 0.3, 0.3)}
OUTCOME_LABELS = {0: "success", 1: "collision", 2: "no contact", 3: "slipped", 4: "unstable"}
NOT_CHECKED_COLOR = (0.12, 0.12, 0.55)  # grasps without a simulated check (navy)
# Object-cloud part colours of the scene pictures and the viewer: muted, each at least
# 0.25 (RGB distance, [0, 1] units) from every outcome colour, so grasps stand out.
SCENE_PART_COLORS = np.array([[0.45, 0.62, 0.80], [0.78, 0.74, 0.52], [0.55, 0.78, 0.78], [0.70, 0.58, 0.50],
                              [0.62, 0.62, 0.62], [0.60, 0.62, 0.84], [0.86, 0.70, 0.80], [0.80, 0.80, 0.80]])
HAND_COLOR = (0.92, 0.70, 0.56)  # skin
OBJECT_COLOR = (0.62, 0.68, 0.78)  # object mesh
TARGET_COLOR = (0.0, 0.0, 0.0)  # P_region, D_direct
_VIEWS = {"iso": (25, -60), "top": (90, -90), "front": (0, -90), "side": (0, 0)}
_EDGE_ON = {"top": "z", "front": "y", "side": "x"}  # the axis that points at the viewer


def gripper_outline(pose=None, opening: float | None = None) -> dict[str, np.ndarray]:
    """The gripper drawn as lines, segments (S, 2, 3) [m] in the pose's parent frame:

    ``outline``: crossbar and the two fingers (hand base to fingertips, open by
    ``opening``, default the full 0.08 m); ``approach``: the approach axis (+z) from the
    hand base to the grasp centre; ``closing``: the closing axis (x) from pad to pad
    through the grasp centre."""
    from hgd_jax import gripper

    opening = gripper.MAX_OPENING if opening is None else opening
    marker = gripper.marker_segments(None, opening)  # stem, crossbar, two fingers
    zc = float(gripper.GRASP_CENTER[2])
    h = opening / 2
    segs = {"outline": marker[1:], "approach": np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, zc]]]),
            "closing": np.array([[[-h, 0.0, zc], [h, 0.0, zc]]])}
    if pose is None:
        return segs
    pose = np.asarray(pose, float)
    return {k: v @ pose[:3, :3].T + pose[:3, 3] for k, v in segs.items()}


def _shade(normals: np.ndarray, base) -> np.ndarray:
    """Lambert-like face colours (T, 3): ``base`` scaled by 0.45 + 0.55 |n . light|."""
    light = np.array([0.35, -0.55, 0.76])
    light /= np.linalg.norm(light)
    k = 0.45 + 0.55 * np.abs(normals @ light)
    return np.clip(np.asarray(base)[None] * k[:, None], 0, 1)


def _grasp_styles(n: int, grasp_colors, outcomes, grasp_labels):
    """Per-grasp colours (n, 3) and legend labels (n,) from outcomes / colours / labels."""
    if outcomes is not None:
        o = np.asarray(outcomes, int).reshape(-1)
        if len(o) != n:
            raise ValueError(f"outcomes must have one code per grasp ({n}), got {len(o)}")
        cols = [OUTCOME_COLORS[c] if c in OUTCOME_COLORS else NOT_CHECKED_COLOR for c in o]
        labels = [f"grasp: {OUTCOME_LABELS.get(c, 'not checked')}" for c in o]
    else:
        cols = [NOT_CHECKED_COLOR] * n if grasp_colors is None else [tuple(c)[:3] for c in np.asarray(grasp_colors)]
        labels = ["grasp"] * n
    if grasp_colors is not None and outcomes is not None:
        cols = [tuple(c)[:3] for c in np.asarray(grasp_colors)]
    if grasp_labels is not None:
        if len(grasp_labels) != n:
            raise ValueError(f"grasp_labels must have one label per grasp ({n}), got {len(grasp_labels)}")
        labels = [str(x) for x in grasp_labels]
    if len(cols) != n:
        raise ValueError(f"grasp_colors must have one colour per grasp ({n}), got {len(cols)}")
    return [tuple(float(v) for v in c) for c in cols], labels


def draw_scene(points, parts=None, part_names=None, hand_vertices=None, grasps=None, grasp_colors=None,
               target_point=None, target_rot=None, title: str | None = None, views=("iso", "top"),
               max_hand_points: int = 600, *, hand_faces=None, outcomes=None, grasp_labels=None,
               panel_size: float = 4.6):
    """The scene as a matplotlib Figure (see the module doc); arguments as :func:`plot_scene`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FuncFormatter, MaxNLocator
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    unknown = [v for v in views if v not in _VIEWS]
    if unknown or not views:
        raise ValueError(f"views must be names from {tuple(_VIEWS)}, got {views}")
    pts = np.asarray(points, float).reshape(-1, 3)
    g = np.zeros((0, 4, 4)) if grasps is None else np.asarray(grasps, float).reshape(-1, 4, 4)
    colors, labels = _grasp_styles(len(g), grasp_colors, outcomes, grasp_labels)
    lines = [gripper_outline(p) for p in g]
    allp = [pts] + [np.concatenate([v.reshape(-1, 3) for v in s.values()]) for s in lines]
    hv = tris = face_cols = None
    if hand_vertices is not None:
        hv = np.asarray(hand_vertices, float).reshape(-1, 3)
        allp.append(hv)
        if hand_faces is not None:
            hf = np.asarray(hand_faces, int).reshape(-1, 3)
            if len(hf) and (hf.min() < 0 or hf.max() >= len(hv)):
                raise ValueError(f"hand_faces index vertices outside 0..{len(hv) - 1}")
            tris = hv[hf]  # (T, 3, 3)
            n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            face_cols = _shade(n, HAND_COLOR)
        elif len(hv) > max_hand_points:
            hv = hv[np.linspace(0, len(hv) - 1, max_hand_points).astype(int)]
    tp = None if target_point is None else np.asarray(target_point, float).reshape(3)
    tr = None if target_rot is None else np.asarray(target_rot, float).reshape(3, 3)
    arrow_len = 0.06
    if tp is not None:
        allp.append(tp[None])
        if tr is not None:
            allp.append((tp - arrow_len * tr[:, 2])[None])
    allp = np.concatenate(allp)
    centre = 0.5 * (allp.min(0) + allp.max(0))
    half = 0.52 * float(np.max(allp.max(0) - allp.min(0))) + 1e-3
    part_cols = None if parts is None else SCENE_PART_COLORS[np.asarray(parts, int) % len(SCENE_PART_COLORS)]

    handles = []
    if parts is not None and part_names is not None:
        for i in sorted(set(np.asarray(parts, int).tolist())):
            handles.append(Line2D([], [], ls="", marker="o", ms=5, color=SCENE_PART_COLORS[i % len(SCENE_PART_COLORS)],
                                  label=f"cloud: {part_names[i]}"))
    else:
        handles.append(Line2D([], [], ls="", marker="o", ms=5, color=SCENE_PART_COLORS[0], label="object cloud"))
    if hand_vertices is not None:
        handles.append(Patch(facecolor=HAND_COLOR, edgecolor="0.5", lw=0.5,
                             label="demonstrating hand" if tris is not None else "hand (vertices)"))
    seen = {}
    for col, lab in zip(colors, labels):
        seen.setdefault(lab, col)
    for lab, col in seen.items():
        n = labels.count(lab)
        handles.append(Line2D([], [], color=col, lw=2.0, label=f"{lab} ({n})"))
    if len(g):
        handles.append(Line2D([0, 1], [0, 0], color="0.25", lw=1.2, marker=">", markevery=[1], ms=4,
                              label="approach axis (+z, base to grasp centre)"))
        handles.append(Line2D([], [], color="0.25", lw=1.2, ls=(0, (2, 1.5)), label="closing axis (x, pad to pad)"))
    if tp is not None:
        handles.append(Line2D([], [], ls="", marker="*", ms=9, color=TARGET_COLOR, label="P_region (target point)"))
        if tr is not None:
            handles.append(Line2D([0, 1], [0, 0], color=TARGET_COLOR, lw=1.6, marker=">", markevery=[1], ms=4,
                                  label="D_direct: approach (arrow), closing (dotted)"))
    ncol = min(len(handles), (2, 3, 4)[min(len(views), 3) - 1])
    rows = int(np.ceil(len(handles) / ncol))
    legend_h = 0.12 + 0.19 * rows  # inches
    title_h = 0.4 if title else 0.1
    fig = plt.figure(figsize=(panel_size * len(views), panel_size + legend_h + title_h))
    cm = FuncFormatter(lambda v, _: f"{100 * v:.0f}")
    for k, view in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d", proj_type="ortho")
        ax.computed_zorder = False
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=3, c=part_cols if part_cols is not None
                   else [SCENE_PART_COLORS[0]], depthshade=False, linewidths=0, zorder=1)
        if tris is not None:
            ax.add_collection3d(Poly3DCollection(tris, facecolors=face_cols, edgecolors="none", alpha=0.55,
                                                 zorder=2))
        elif hv is not None:
            ax.scatter(hv[:, 0], hv[:, 1], hv[:, 2], s=1.5, c=[HAND_COLOR], depthshade=False, zorder=2)
        for col, s in zip(colors, lines):
            for a, b in s["outline"]:
                ax.plot(*np.stack([a, b], 1), color=col, lw=1.8, zorder=4, solid_capstyle="round")
            (a, b), = s["approach"]
            ax.quiver(*a, *(b - a), color=col, lw=1.2, arrow_length_ratio=0.2, zorder=4)
            (a, b), = s["closing"]
            ax.plot(*np.stack([a, b], 1), color=col, lw=1.2, ls=(0, (2, 1.5)), zorder=4)
        if tp is not None:
            if tr is not None:
                st = tp - arrow_len * tr[:, 2]
                ax.quiver(*st, *(arrow_len * tr[:, 2]), color=TARGET_COLOR, lw=1.6, arrow_length_ratio=0.25,
                          zorder=5)
                from hgd_jax.gripper import PAD_X
                c0, c1 = tp - PAD_X * tr[:, 0], tp + PAD_X * tr[:, 0]
                ax.plot(*np.stack([c0, c1], 1), color=TARGET_COLOR, lw=1.2, ls=":", zorder=5)
            ax.scatter(*tp, s=90, c=[TARGET_COLOR], marker="*", edgecolors="white", linewidths=0.6,
                       depthshade=False, zorder=6)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.0 if view not in _EDGE_ON else 1.3)
        ax.view_init(*_VIEWS[view])
        edge_on = _EDGE_ON.get(view)
        for name, axis in (("x", ax.xaxis), ("y", ax.yaxis), ("z", ax.zaxis)):
            axis.set_major_locator(MaxNLocator(nbins=3, min_n_ticks=2))
            axis.set_major_formatter(cm)
            axis.set_tick_params(labelsize=7, pad=0)
            if name == edge_on:
                axis.set_ticklabels([])
                axis.set_tick_params(length=0)
            else:
                axis.set_label_text(f"{name} [cm]", fontsize=8)
                axis.labelpad = 2 if view not in _EDGE_ON else -2
        ax.set_title(view, fontsize=10, pad=0)

    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.0), handlelength=2.2, columnspacing=1.4)
    height = fig.get_figheight()
    fig.subplots_adjust(left=0.03, right=0.97, top=1 - title_h / height, bottom=legend_h / height, wspace=0.08)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def plot_scene(path: str, points, parts=None, part_names=None, hand_vertices=None, grasps=None,
               grasp_colors=None, target_point=None, target_rot=None, title: str | None = None,
               views=("iso", "top"), dpi: int = 110, max_hand_points: int = 600, *, hand_faces=None,
               outcomes=None, grasp_labels=None) -> str:
    """Write a PNG of the scene to `path` (atomic) and return the path.

    points (N, 3) cloud [m]; parts (N,) int part index (colours) with part_names for the
    legend; hand_vertices (V, 3) [m] with hand_faces (T, 3) int: the hand surface (without
    faces: up to ``max_hand_points`` dots); grasps (G, 4, 4); outcomes (G,) int simulated
    outcome codes (colours and legend labels from :data:`OUTCOME_COLORS`); grasp_colors
    (G, 3) RGB in [0, 1] (override the colours; default navy, "grasp" in the legend);
    grasp_labels (G,) str: legend label of each grasp (grasps sharing a label share an
    entry); target_point (3,) P_region; target_rot (3, 3) D_direct (its z column drawn as an
    arrow ending at P_region, its x column as a dotted line through it); views: names from
    ``iso, top, front, side`` (orthographic).
    """
    import matplotlib.pyplot as plt

    fig = draw_scene(points, parts, part_names, hand_vertices, grasps, grasp_colors, target_point, target_rot,
                     title, views, max_hand_points, hand_faces=hand_faces, outcomes=outcomes,
                     grasp_labels=grasp_labels)
    try:
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return path


def _rgba255(rgb) -> tuple[int, int, int, int]:
    return tuple(int(round(255 * float(c))) for c in np.asarray(rgb)[:3]) + (255,)


def gripper_mesh(pose, radius: float = 0.0015, color=(31, 31, 140, 255)):
    """The gripper outline at `pose` (4, 4) (:func:`gripper_outline`: fingers, crossbar,
    approach and closing axes) as thin cylinders: one :class:`trimesh.Trimesh`."""
    import trimesh

    parts = []
    for a, b in np.concatenate(list(gripper_outline(pose).values())):
        if np.linalg.norm(b - a) < 1e-9:
            continue
        parts.append(trimesh.creation.cylinder(radius=radius, segment=np.stack([a, b]), sections=8))
    m = trimesh.util.concatenate(parts)
    m.visual.face_colors = np.tile(np.asarray(color, np.uint8), (len(m.faces), 1))
    return m


def make_scene(obj=None, points=None, parts=None, hand_vertices=None, hand_faces=None, grasps=None,
               grasp_colors=None):
    """A :class:`trimesh.Scene`: the object (mesh of a CompoundObject, else the cloud as
    points coloured by part), the hand mesh (vertices (V, 3), faces (F, 3)) and grippers."""
    import trimesh

    scene = trimesh.Scene()
    if obj is not None:
        from hgd_jax.objects.geometry import to_trimesh
        mesh = to_trimesh(obj).copy()
        mesh.visual.face_colors = np.tile(np.array(_rgba255(OBJECT_COLOR), np.uint8), (len(mesh.faces), 1))
        scene.add_geometry(mesh, geom_name="object")
    if points is not None:
        pts = np.asarray(points, float).reshape(-1, 3)
        cols = np.tile(np.array(_rgba255(SCENE_PART_COLORS[0]), np.uint8), (len(pts), 1))
        if parts is not None:
            cols[:, :3] = np.round(SCENE_PART_COLORS[np.asarray(parts, int) % len(SCENE_PART_COLORS)] * 255)
        scene.add_geometry(trimesh.PointCloud(pts, colors=cols), geom_name="cloud")
    if hand_vertices is not None and hand_faces is not None:
        hm = trimesh.Trimesh(np.asarray(hand_vertices, float), np.asarray(hand_faces, int), process=False)
        hm.visual.face_colors = np.tile(np.array(_rgba255(HAND_COLOR), np.uint8), (len(hm.faces), 1))
        scene.add_geometry(hm, geom_name="hand")
    g = np.zeros((0, 4, 4)) if grasps is None else np.asarray(grasps, float).reshape(-1, 4, 4)
    for i, p in enumerate(g):
        col = _rgba255(NOT_CHECKED_COLOR if grasp_colors is None else np.asarray(grasp_colors)[i][:3])
        scene.add_geometry(gripper_mesh(p, color=col), geom_name=f"grasp_{i:03d}")
    return scene


def save_scene(path: str, scene) -> str:
    """Write `scene` to `path` (``.glb``: the scene; ``.ply``: all meshes merged into one
    coloured mesh, point clouds dropped unless the scene has nothing else), atomically."""
    import trimesh

    ext = os.path.splitext(path)[1].lower()
    if ext not in (".glb", ".ply"):
        raise ValueError(f"scene files must end in .glb or .ply, got {path!r}")
    if ext == ".glb":
        data = scene.export(file_type="glb")
    else:
        meshes = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh)]
        if meshes:
            data = trimesh.util.concatenate(meshes).export(file_type="ply")
        else:
            pcs = [g for g in scene.dump() if isinstance(g, trimesh.PointCloud)]
            data = trimesh.PointCloud(np.concatenate([p.vertices for p in pcs])).export(file_type="ply")
    atomic_write_bytes(path, data)
    return path
