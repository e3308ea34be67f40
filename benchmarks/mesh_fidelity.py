"""Collision-geometry fidelity of the MJX-sized convex decomposition, per mesh and per family.

    nice -n 10 python -m benchmarks.mesh_fidelity                   # all meshes, 20 grasps each
    python -m benchmarks.mesh_fidelity --limit 3 --grasps 4 --out /tmp/f.json --rows /tmp/f.jsonl

Meshes: every real mesh (:mod:`hgd_jax.objects.real_meshes`, family ``real/<package>``) and
concave trimesh shapes made here (:func:`procedural_meshes`: tori, annuli, cups and mugs
(manifold3d booleans), bowls, square frames, U channels; ``--procedural`` of each).  For each
mesh, :func:`hgd_jax.sim.fidelity.measure` decomposes it twice - the MJX-sized
``decomposition.default_config()`` (<= 16 hulls of <= 32 vertices) and the fine
``decomposition.reference_config()`` - and reports hull counts, union volume / mesh volume,
the voxel IoU (48^3 grid) of each, and how many of ``--grasps`` antipodal candidates
(sampled on the reference decomposition) have the same success / failure on both in plain
MuJoCo (``reference_check``, CPU).  The pooled agreement is sum(agree) / sum(grasps).

``--floor``: the agreement the simulator protocol itself allows.  For every finished mesh
the same candidates are checked once more on the reference decomposition with each pose
moved by 0.5 mm and turned by 0.5 degrees (:func:`hgd_jax.sim.fidelity.outcome_floor`);
the share that keeps its success / failure is the floor's agreement (rows in
``runs/mesh-fidelity/floor.jsonl``, aggregates under ``floor`` in the result).

Resumable: each finished mesh is appended as one JSON line to ``--rows``; a rerun skips the
meshes already there (same grasps and settings) and the decompositions are cached in
``--cache``.  The summary (per-mesh rows, per-family and overall aggregates) goes atomically
to ``--out``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
import zlib

import numpy as np

from hgd_jax.atomic import atomic_write_text

OUT = "benchmarks/results/mesh-fidelity-cpu.json"
ROWS = "runs/mesh-fidelity/rows.jsonl"
FLOOR_ROWS = "runs/mesh-fidelity/floor.jsonl"
FLOOR_SHIFT, FLOOR_ANGLE_DEG = 5e-4, 0.5  # m, degrees
CACHE = "runs/decomposition-cache"


def _rotate_x(mesh, angle: float):
    import trimesh

    mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, [1, 0, 0]))
    return mesh


def cup(radius: float, height: float, wall: float, sections: int = 40):
    """An open cylinder cup (m): outer radius, height, wall and floor thickness."""
    import trimesh

    outer = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    inner = trimesh.creation.cylinder(radius=radius - wall, height=height, sections=sections)
    inner.apply_translation((0.0, 0.0, wall))
    return trimesh.boolean.difference([outer, inner], engine="manifold")


def mug(radius: float, height: float, wall: float, handle: float):
    """A cup with a ring handle (torus of major radius ``handle``) on its +x side."""
    import trimesh

    ring = _rotate_x(trimesh.creation.torus(handle, 0.2 * handle, major_sections=24, minor_sections=10), np.pi / 2)
    ring.apply_translation((radius + 0.6 * handle, 0.0, 0.0))
    return trimesh.boolean.union([cup(radius, height, wall), ring], engine="manifold")


def bowl(radius: float, wall: float):
    """A hemispherical bowl: a sphere shell's lower half (m)."""
    import trimesh

    outer = trimesh.creation.icosphere(3, radius=radius)
    inner = trimesh.creation.icosphere(3, radius=radius - wall)
    top = trimesh.creation.box((3 * radius, 3 * radius, 2 * radius))
    top.apply_translation((0.0, 0.0, radius))
    return trimesh.boolean.difference([outer, inner, top], engine="manifold")


def frame(side: float, bar: float, depth: float):
    """A square picture frame: a box with a square hole through it (m)."""
    import trimesh

    outer = trimesh.creation.box((side, side, depth))
    hole = trimesh.creation.box((side - 2 * bar, side - 2 * bar, 2 * depth))
    return trimesh.boolean.difference([outer, hole], engine="manifold")


def u_channel(length: float, width: float, height: float, wall: float):
    """A U-shaped channel along x (m): floor plus two side walls."""
    import trimesh

    outer = trimesh.creation.box((length, width, height))
    slot = trimesh.creation.box((2 * length, width - 2 * wall, height))
    slot.apply_translation((0.0, 0.0, wall))
    return trimesh.boolean.difference([outer, slot], engine="manifold")


def procedural_meshes(per_family: int = 2) -> list[tuple[str, str, object]]:
    """(name, family, watertight mesh centred on its bounding box, metres) for ``per_family``
    sizes of each concave shape."""
    import trimesh

    from hgd_jax.objects.mesh_io import prepare_mesh

    out = []
    for i in range(per_family):
        s = 1.0 + 0.35 * i  # 1.0, 1.35, 1.7, ...
        shapes = {
            "torus": trimesh.creation.torus(0.035 * s, 0.010 * s, major_sections=32, minor_sections=16),
            "annulus": trimesh.creation.annulus(0.022 * s, 0.040 * s, 0.025 * s, sections=40),
            "cup": cup(0.035 * s, 0.08 * s, 0.006 * s),
            "mug": mug(0.035 * s, 0.08 * s, 0.006 * s, 0.022 * s),
            "bowl": bowl(0.05 * s, 0.006 * s),
            "frame": frame(0.09 * s, 0.015 * s, 0.02 * s),
            "u_channel": u_channel(0.10 * s, 0.05 * s, 0.04 * s, 0.008 * s),
        }
        for fam, m in shapes.items():
            m, _ = prepare_mesh(m)
            out.append((f"{fam}_{i}", fam, m))
    return out


def real_meshes_list() -> list[tuple[str, str, object]]:
    """(name, 'real/<package>', mesh) of every real mesh."""
    from hgd_jax.objects import real_meshes

    pkg = {r["name"]: r["package"] for r in real_meshes.manifest()}
    return [(n, f"real/{pkg[n]}", real_meshes.load(n)) for n in real_meshes.names()]


def mesh_row(name: str, family: str, mesh, grasps: int, cache: str | None) -> dict:
    """One mesh's measured fidelity as a JSON-ready dict (seconds: wall time of this row)."""
    from hgd_jax.sim import fidelity

    t0 = time.perf_counter()
    seed = zlib.crc32(name.encode()) % (2 ** 31)
    r = fidelity.measure(mesh, grasps=grasps, seed=seed, cache_dir=cache)
    from hgd_jax.sim.decomposition import DECOMPOSITION_VERSION

    row = dict(name=name, family=family, faces=int(len(mesh.faces)), grasps_asked=grasps, seed=seed,
               version=DECOMPOSITION_VERSION)
    for k, v in r._asdict().items():
        row[k] = np.asarray(v).astype(int).tolist() if isinstance(v, np.ndarray) else (
            round(float(v), 4) if isinstance(v, float) else int(v))
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def floor_row(row: dict, mesh, cache: str | None) -> dict:
    """The protocol's own agreement for the candidates of a finished mesh ``row``: the same
    grasps on the reference decomposition, unperturbed (the row's outcomes) vs perturbed."""
    from hgd_jax.objects.antipodal import sample_antipodal
    from hgd_jax.sim import decomposition, fidelity

    t0 = time.perf_counter()
    ref = fidelity.hulls_object(decomposition.decompose(mesh, decomposition.reference_config(), cache_dir=cache))
    poses = sample_antipodal(ref, row["grasps_asked"], seed=row["seed"]).poses
    if len(poses) != row["grasps"]:
        raise ValueError(f"{row['name']}: {len(poses)} candidates regenerated, the row has {row['grasps']}")
    keep = fidelity.outcome_floor(ref, poses, row["reference_outcomes"], FLOOR_SHIFT, np.deg2rad(FLOOR_ANGLE_DEG),
                                  seed=row["seed"]) if len(poses) else np.zeros(0, bool)
    return dict(name=row["name"], family=row["family"], grasps=int(len(poses)), floor_agree=int(keep.sum()),
                agree=row["agree"], version=row["version"], grasps_asked=row["grasps_asked"],
                shift_m=FLOOR_SHIFT, angle_deg=FLOOR_ANGLE_DEG, seconds=round(time.perf_counter() - t0, 1))


def floor_aggregate(rows: list[dict]) -> dict:
    """Pooled floor agreement and, on the same meshes, the decomposition's agreement."""
    n = sum(r["grasps"] for r in rows)
    if not n:
        return {}
    fa, a = sum(r["floor_agree"] for r in rows), sum(r["agree"] for r in rows)
    return dict(meshes=len(rows), grasps=int(n), shift_m=FLOOR_SHIFT, angle_deg=FLOOR_ANGLE_DEG,
                floor_agree=int(fa), floor_agreement=round(fa / n, 4), agree=int(a), agreement=round(a / n, 4))


def aggregate(rows: list[dict]) -> dict:
    """Mean / min of the volume ratio and IoU, hull counts and pooled agreement of ``rows``."""
    if not rows:
        return {}
    vr, iou = np.array([r["volume_ratio"] for r in rows]), np.array([r["iou"] for r in rows])
    n, a = sum(r["grasps"] for r in rows), sum(r["agree"] for r in rows)
    return dict(meshes=len(rows), hulls_mean=round(float(np.mean([r["hulls"] for r in rows])), 2),
                max_vertices=int(max(r["max_vertices"] for r in rows)),
                reference_hulls_mean=round(float(np.mean([r["reference_hulls"] for r in rows])), 2),
                volume_ratio_mean=round(float(vr.mean()), 4), volume_ratio_min=round(float(vr.min()), 4),
                volume_ratio_max=round(float(vr.max()), 4), iou_mean=round(float(iou.mean()), 4),
                iou_min=round(float(iou.min()), 4),
                reference_iou_mean=round(float(np.mean([r["reference_iou"] for r in rows])), 4),
                grasps=int(n), agree=int(a), agreement=round(a / n, 4) if n else None)


def read_rows(path: str) -> list[dict]:
    """The rows of a JSONL file; a last line cut short by a kill is skipped."""
    if not os.path.isfile(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grasps", type=int, default=20, help="antipodal candidates per mesh")
    ap.add_argument("--procedural", type=int, default=2, help="sizes of each procedural shape family")
    ap.add_argument("--no-real", action="store_true", help="leave out the real meshes")
    ap.add_argument("--limit", type=int, default=None, help="only the first N meshes (a smoke run)")
    ap.add_argument("--rows", default=ROWS, help="JSONL of finished meshes (resume file)")
    ap.add_argument("--cache", default=CACHE, help="decomposition cache folder ('' for none)")
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--part", default=None, help="I/N: compute only meshes i with i %% N == I (N processes "
                    "share the rows file; a run without --part then writes the result)")
    ap.add_argument("--floor", action="store_true", help="also measure the protocol's own agreement (see above)")
    ap.add_argument("--floor-rows", default=FLOOR_ROWS, help="JSONL of the floor's finished meshes")
    args = ap.parse_args(argv)
    if args.grasps < 1 or args.procedural < 0:
        raise SystemExit("--grasps must be >= 1 and --procedural >= 0")
    part = None
    if args.part is not None:
        try:
            part = tuple(int(x) for x in args.part.split("/"))
            assert len(part) == 2 and 0 <= part[0] < part[1]
        except (ValueError, AssertionError):
            raise SystemExit(f"--part must be I/N with 0 <= I < N, got {args.part!r}") from None
    from tqdm import tqdm

    meshes = ([] if args.no_real else real_meshes_list()) + procedural_meshes(args.procedural)
    meshes = meshes[:args.limit] if args.limit else meshes
    from hgd_jax.sim.decomposition import DECOMPOSITION_VERSION

    done = {r["name"]: r for r in read_rows(args.rows)
            if r.get("grasps_asked") == args.grasps and r.get("version") == DECOMPOSITION_VERSION}
    os.makedirs(os.path.dirname(os.path.abspath(args.rows)), exist_ok=True)
    command = "python -m benchmarks.mesh_fidelity " + " ".join(argv if argv is not None else sys.argv[1:])
    rows, out = [], {}
    with open(args.rows, "a") as log:
        for i, (name, family, mesh) in enumerate(tqdm(meshes, desc="mesh fidelity", unit="mesh")):
            if part is not None:
                if i % part[1] == part[0] and name not in done:
                    r = mesh_row(name, family, mesh, args.grasps, args.cache or None)
                    log.write(json.dumps(r) + "\n")
                    log.flush()
                continue
            if name not in done:
                done[name] = mesh_row(name, family, mesh, args.grasps, args.cache or None)
                log.write(json.dumps(done[name]) + "\n")
                log.flush()
            rows.append(done[name])
            out = summary(rows, command, args.grasps, complete=len(rows) == len(meshes),
                          floor=_floor_rows(args, rows))
            atomic_write_text(args.out, json.dumps(out, indent=1))  # after every mesh: a partial run is readable
    if args.floor:
        by_name = {name: mesh for name, _, mesh in meshes}
        fdone = {r["name"]: r for r in _floor_rows(args, rows)}
        with open(args.floor_rows, "a") as log:
            for r in tqdm(rows, desc="protocol floor", unit="mesh"):
                if r["name"] not in fdone:
                    fdone[r["name"]] = floor_row(r, by_name[r["name"]], args.cache or None)
                    log.write(json.dumps(fdone[r["name"]]) + "\n")
                    log.flush()
                out = summary(rows, command, args.grasps, complete=len(rows) == len(meshes),
                              floor=_floor_rows(args, rows))
                atomic_write_text(args.out, json.dumps(out, indent=1))
    if part is not None:
        print(f"part {args.part} done; run without --part to write {args.out}")
        return {}
    o = out["overall"]
    print(f"{o.get('meshes', 0)} meshes: IoU mean {o.get('iou_mean')} min {o.get('iou_min')}, volume ratio mean "
          f"{o.get('volume_ratio_mean')}, agreement {o.get('agree')}/{o.get('grasps')} = {o.get('agreement')}")
    return out


def _floor_rows(args, rows: list[dict]) -> list[dict]:
    """The floor rows that belong to ``rows`` (same mesh, grasps and decomposition version)."""
    have = {(r["name"], r["grasps_asked"], r["version"]) for r in rows}
    out = {}
    for f in read_rows(args.floor_rows):
        if (f["name"], f["grasps_asked"], f["version"]) in have:
            out[f["name"]] = f
    return list(out.values())


def summary(rows: list[dict], command: str, grasps: int, complete: bool, floor: list[dict] | None = None) -> dict:
    """The result file's content: settings, aggregates (overall, real, procedural, per family),
    the meshes with disagreements, and every row."""
    families = sorted({r["family"] for r in rows})
    return dict(command=command, date=datetime.date.today().isoformat(),
                machine=f"2-core CPU ({platform.machine()})", complete=complete, grasps_per_mesh=grasps,
                decomposition=_configs(), overall=aggregate(rows),
                real=aggregate([r for r in rows if r["family"].startswith("real/")]),
                procedural=aggregate([r for r in rows if not r["family"].startswith("real/")]),
                families={f: aggregate([r for r in rows if r["family"] == f]) for f in families},
                disagreements=[dict(name=r["name"], family=r["family"], grasps=r["grasps"], agree=r["agree"])
                               for r in rows if r["agree"] < r["grasps"]],
                floor=floor_aggregate(floor or []), floor_rows=floor or [],
                rows=rows)


def _configs() -> dict:
    import dataclasses

    from hgd_jax.sim import decomposition

    return dict(mjx=dataclasses.asdict(decomposition.default_config()),
                reference=dataclasses.asdict(decomposition.reference_config()),
                version=decomposition.DECOMPOSITION_VERSION)


if __name__ == "__main__":
    main()
