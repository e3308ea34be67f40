"""Pictures and 3-D scenes of an object, a demonstrating hand and generated grasps.

- :func:`plot_scene` -> PNG (matplotlib, Agg backend, no display needed): the object cloud
  coloured by part, the hand's vertices, the task target (P_region and the D_direct
  approach arrow) and every grasp as the usual gripper marker
  (:func:`hgd_jax.gripper.marker_segments`), from two or more viewpoints.
- :func:`make_scene` / :func:`save_scene` -> a :class:`trimesh.Scene` (object mesh or cloud,
  hand mesh, grippers as thin cylinders) written as GLB (``.glb``) or PLY (``.ply``, one
  merged coloured mesh) that any viewer opens.

Everything is in the object frame, metres.  Grasp poses (G, 4, 4) map gripper-frame
points to object-frame points (approach +z, closing along x).
"""
from __future__ import annotations

import os

import numpy as np

from hgd_jax.atomic import atomic_write, atomic_write_bytes

PART_COLORS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                        [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5]])
OUTCOME_COLORS = {0: (0.1, 0.7, 0.1), 1: (0.85, 0.1, 0.1), 2: (0.95, 0.6, 0.0), 3: (0.6, 0.2, 0.8),
                  4: (0.3, 0.3, 0.3)}
_VIEWS = {"iso": (25, -60), "top": (89, -90), "front": (0, -90), "side": (0, 0)}


def plot_scene(path: str, points, parts=None, part_names=None, hand_vertices=None, grasps=None,
               grasp_colors=None, target_point=None, target_rot=None, title: str | None = None,
               views=("iso", "top"), dpi: int = 110, max_hand_points: int = 600) -> str:
    """Write a PNG of the scene to `path` (atomic) and return the path.

    points (N, 3) cloud [m]; parts (N,) int part index (colours) with part_names for the
    legend; hand_vertices (V, 3) [m]; grasps (G, 4, 4); grasp_colors (G, 3) RGB in [0, 1]
    (default dark blue); target_point (3,) P_region; target_rot (3, 3) D_direct (its z
    column drawn as an arrow ending at P_region); views: names from ``iso, top, front, side``.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hgd_jax import gripper
    pts = np.asarray(points, float).reshape(-1, 3)
    fig = plt.figure(figsize=(5 * len(views), 5))
    allp = [pts]
    if hand_vertices is not None:
        hv = np.asarray(hand_vertices, float).reshape(-1, 3)
        if len(hv) > max_hand_points:
            hv = hv[np.linspace(0, len(hv) - 1, max_hand_points).astype(int)]
        allp.append(hv)
    g = np.zeros((0, 4, 4)) if grasps is None else np.asarray(grasps, float).reshape(-1, 4, 4)
    segs = [gripper.marker_segments(p) for p in g]
    for s in segs:
        allp.append(s.reshape(-1, 3))
    allp = np.concatenate(allp)
    centre = 0.5 * (allp.min(0) + allp.max(0))
    half = 0.5 * float(np.max(allp.max(0) - allp.min(0))) + 1e-3
    colors = None
    if parts is not None:
        colors = PART_COLORS[np.asarray(parts, int) % len(PART_COLORS)]
    for k, view in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=2, c=colors if colors is not None else "tab:blue",
                   depthshade=False)
        if hand_vertices is not None:
            ax.scatter(hv[:, 0], hv[:, 1], hv[:, 2], s=1.5, c="0.25", alpha=0.4, depthshade=False)
        for i, s in enumerate(segs):
            col = (0.1, 0.1, 0.5) if grasp_colors is None else tuple(np.asarray(grasp_colors)[i])
            for a, b in s:
                ax.plot(*np.stack([a, b], 1), color=col, lw=1.5)
        if target_point is not None:
            tp = np.asarray(target_point, float)
            ax.scatter(*tp, s=40, c="red", marker="*")
            if target_rot is not None:
                z = np.asarray(target_rot, float)[:, 2]
                st = tp - 0.08 * z
                ax.quiver(*st, *(0.08 * z), color="red", lw=1.5, arrow_length_ratio=0.15)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(*_VIEWS[view])
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(view)
    if part_names is not None and parts is not None:
        from matplotlib.lines import Line2D
        used = sorted(set(np.asarray(parts, int).tolist()))
        fig.legend([Line2D([], [], ls="", marker="o", color=PART_COLORS[i % len(PART_COLORS)]) for i in used],
                   [part_names[i] for i in used], loc="lower center", ncol=max(1, len(used)))
    if title:
        fig.suptitle(title)
    try:
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
    return path


def gripper_mesh(pose, radius: float = 0.0015, color=(30, 30, 140, 255)):
    """The gripper marker at `pose` (4, 4) as thin cylinders: one :class:`trimesh.Trimesh`."""
    import trimesh

    from hgd_jax import gripper
    parts = []
    for a, b in gripper.marker_segments(np.asarray(pose, float)):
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
        mesh.visual.face_colors = np.tile(np.array([150, 170, 200, 255], np.uint8), (len(mesh.faces), 1))
        scene.add_geometry(mesh, geom_name="object")
    if points is not None:
        pts = np.asarray(points, float).reshape(-1, 3)
        cols = np.tile(np.array([40, 110, 180, 255], np.uint8), (len(pts), 1))
        if parts is not None:
            cols[:, :3] = (PART_COLORS[np.asarray(parts, int) % len(PART_COLORS)] * 255).astype(np.uint8)
        scene.add_geometry(trimesh.PointCloud(pts, colors=cols), geom_name="cloud")
    if hand_vertices is not None and hand_faces is not None:
        hm = trimesh.Trimesh(np.asarray(hand_vertices, float), np.asarray(hand_faces, int), process=False)
        hm.visual.face_colors = np.tile(np.array([230, 180, 140, 255], np.uint8), (len(hm.faces), 1))
        scene.add_geometry(hm, geom_name="hand")
    g = np.zeros((0, 4, 4)) if grasps is None else np.asarray(grasps, float).reshape(-1, 4, 4)
    for i, p in enumerate(g):
        col = (30, 30, 140, 255) if grasp_colors is None else \
            tuple(int(255 * c) for c in np.asarray(grasp_colors)[i][:3]) + (255,)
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
