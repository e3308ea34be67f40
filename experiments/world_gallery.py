"""Picture of the training world: a row of sample objects per random family, plus rows of
widened procedural categories and real meshes -> one PNG.

    python -m experiments.world_gallery --out docs/figures/world-families.png

Each panel is one object of :mod:`hgd_jax.objects.world` as the simulator sees it (the
union surface of its primitives, :func:`hgd_jax.objects.to_trimesh`), faces coloured by part,
drawn with matplotlib (Agg) at its own scale; the title gives its id and longest side (cm).
Instances are spread over each family's splits (evenly spaced in its spec list); blob and
real objects go through convex decomposition (seconds each, cached under the world's
``cache_dir``).
"""
from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from hgd_jax.atomic import atomic_write
from hgd_jax.objects import world
from hgd_jax.objects.families import family_names
from hgd_jax.objects.geometry import object_bounds, to_trimesh
from hgd_jax.viz import PART_COLORS


def gallery_specs(per_row: int) -> list[tuple[str, list[world.ObjectSpec]]]:
    """(row label, specs): one row per random family, then widened categories, then real meshes."""
    by_family: dict[str, list[world.ObjectSpec]] = {}
    for split in world.WORLD_SPLITS:
        for s in world.object_specs(split):
            by_family.setdefault(s.family, []).append(s)
    rows = []
    for f in family_names():
        specs = by_family.get(f, [])
        if specs:
            idx = np.linspace(0, len(specs) - 1, per_row).astype(int)
            rows.append((f, [specs[i] for i in idx]))
    cats = [f for f in by_family if f not in family_names() and f != world.REAL_FAMILY]
    for r in range(2):
        pick = [cats[(r * per_row + k) * 5 % len(cats)] for k in range(per_row)]
        rows.append(("categories", [by_family[c][(r * 37 + k * 11) % len(by_family[c])] for k, c in enumerate(pick)]))
    real = by_family.get(world.REAL_FAMILY, [])
    if real:
        idx = np.linspace(0, len(real) - 1, per_row).astype(int)
        rows.append(("real", [real[i] for i in idx]))
    return rows


def draw_object(ax, obj) -> None:
    """The object's union surface on a 3-D axis, faces coloured by part, Lambert-shaded."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    mesh = to_trimesh(obj)
    light = np.array([0.4, -0.5, 0.8]) / np.linalg.norm([0.4, -0.5, 0.8])
    shade = 0.45 + 0.55 * np.clip(np.asarray(mesh.face_normals) @ light, 0, 1)
    cols = PART_COLORS[np.asarray(mesh.metadata["face_parts"]) % len(PART_COLORS)] * shade[:, None]
    ax.add_collection3d(Poly3DCollection(np.asarray(mesh.triangles), facecolors=np.clip(cols, 0, 1),
                                         edgecolors="none", linewidths=0))
    b = object_bounds(obj)
    c, half = (b[0] + b[1]) / 2, float(np.max(b[1] - b[0])) / 2
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_zlim(c[2] - half, c[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(25, -60)
    ax.set_axis_off()


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures/world-families.png")
    ap.add_argument("--per-row", type=int, default=8)
    ap.add_argument("--dpi", type=int, default=60)
    a = ap.parse_args(argv)
    if a.per_row < 1:
        raise ValueError(f"--per-row must be >= 1, got {a.per_row}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = gallery_specs(a.per_row)
    fig = plt.figure(figsize=(1.6 * a.per_row, 1.75 * len(rows)))
    bar = tqdm(total=sum(len(s) for _, s in rows), desc="world gallery")
    for r, (label, specs) in enumerate(rows):
        for k, spec in enumerate(specs):
            obj = world.make(spec)
            ax = fig.add_subplot(len(rows), a.per_row, r * a.per_row + k + 1, projection="3d")
            draw_object(ax, obj)
            b = object_bounds(obj)
            ax.set_title(f"{spec.object_id}\n{100 * float(np.max(b[1] - b[0])):.1f} cm", fontsize=6)
            bar.update(1)
        fig.text(0.003, 1 - (r + 0.5) / len(rows), label, rotation=90, va="center", fontsize=8, weight="bold")
    bar.close()
    fig.subplots_adjust(left=0.03, right=0.995, top=0.975, bottom=0.005, wspace=0.02, hspace=0.25)
    try:
        atomic_write(a.out, lambda f: fig.savefig(f, dpi=a.dpi, format="png"))
    finally:
        plt.close(fig)
    print(a.out)
    return a.out


if __name__ == "__main__":
    main()
