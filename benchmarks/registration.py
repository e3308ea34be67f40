"""Registration accuracy and time: object poses from rendered partial views, noise, occlusion, outliers.

    python -m benchmarks.registration                          # -> benchmarks/results/registration-cpu.json
    python -m benchmarks.registration --timing-only --out benchmarks/results/registration-gpu.json   # on a GPU
    python -m benchmarks.registration --quick --out /tmp/reg.json                                    # smoke run

Objects: 8 procedural test-split objects (:func:`hgd_jax.objects.make_object`, instance seed
2,000,000) and 6 real meshes (:mod:`hgd_jax.objects.real_meshes`).  Model: a 2048-point
surface cloud with normals in the object frame.  Scene: a 160 x 120 pinhole camera (50 deg
horizontal field of view) at (0.45, 0, 0.35) m looking at the base origin; the object at a
uniformly random rotation and a translation ~ N(0, 3 cm) per axis around the origin (0.57 m
from the camera).  A view is rendered by :func:`hgd_jax.perception.depth.render_depth` with
the condition's :class:`~hgd_jax.perception.depth.DepthNoise`, back-projected with the
object mask, and 512 of its points are drawn (:func:`~hgd_jax.perception.depth.resample_points`).
Registration: :func:`hgd_jax.perception.registration.register` with its default config and knobs.

Conditions, one factor at a time around a base of 1 mm depth noise and 5 % pixel dropout:
depth noise 0 / 1 / 3 / 5 mm; occlusion 0 / 25 / 50 % of the object's pixels (a straight-edged
occluder); outliers 0 / 10 / 25 % of the object's pixels.  ``--trials`` poses per object and
condition (seeded: the same poses and views on any machine).

Errors against the true pose: rotation (geodesic, deg), translation (mm), ADD-S (mean
distance of the posed model to the truly posed one, mm: 0 for any pose that maps the model
onto itself, the fair measure for objects with symmetries).  Two success rates: ADD-S < 5 mm
(a pose equivalent up to a near-symmetry counts), and rotation < 5 deg with translation < 5 mm
(the pose itself).  Each object's near-symmetry is measured: the rotation about its centroid
(> 15 deg) that maps its model cloud closest onto itself, and that self-ADD-S; objects whose
self-ADD-S is >= 5 mm form the "asymmetric" group, on which a flip would fail both criteria.

Time per registration: wall and process CPU seconds of each warm call (``block_until_ready``),
and a ``jax.vmap`` over a batch of views (``--batch``) per view.  The file records the load
average of the machine at the start and end (other processes on a shared machine slow the
wall times; the CPU seconds are this process's own).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hgd_jax import atomic, se3
from hgd_jax.objects import make_object, real_meshes, sample_mesh_surface, sample_surface, to_trimesh
from hgd_jax.perception import depth, frames, registration as reg

PROCEDURAL = ("mug", "knife", "hammer", "teapot", "power_drill", "stapler", "wrench", "trigger_sprayer")
REAL = ("mw_door_handle", "gr_lfmetacarpal", "dmc_bone_pelvis", "dmc_bone_scapula_l", "mw_mug", "gr_kettlehandle")
OBJECT_SEED = 2_000_000
WIDTH, HEIGHT, FOV_DEG = 160, 120, 50.0
CAMERA_EYE = (0.45, 0.0, 0.35)
MODEL_POINTS, OBSERVED_POINTS = 2048, 512
SUCCESS_ADDS = 0.005  # m
BASE = dict(depth_std=0.001, dropout=0.05)
CONDITIONS = {  # name -> DepthNoise overrides of BASE
    "noise 0 mm": dict(depth_std=0.0), "noise 1 mm": {}, "noise 3 mm": dict(depth_std=0.003),
    "noise 5 mm": dict(depth_std=0.005),
    "occlusion 25 %": dict(occlusion=0.25), "occlusion 50 %": dict(occlusion=0.5),
    "outliers 10 %": dict(outliers=0.1), "outliers 25 %": dict(outliers=0.25),
}


def load_objects(names_procedural, names_real):
    """[(name, group, trimesh in the object frame, model points (M, 3), normals (M, 3))]."""
    out = []
    for c in names_procedural:
        obj = make_object(c, OBJECT_SEED)
        cl = sample_surface(obj, MODEL_POINTS, seed=0)
        out.append((obj.name, "procedural", to_trimesh(obj), cl.points, cl.normals))
    for n in names_real:
        mesh = real_meshes.load(n)
        cl = sample_mesh_surface(mesh, MODEL_POINTS, seed=0)
        out.append((n, "real mesh", mesh, cl.points, cl.normals))
    return out


def self_symmetry(points, num_rotations: int = 2048, refine_best: int = 6, min_angle_deg: float = 15.0):
    """(self-ADD-S [m], angle [deg]) of the rotation about the centroid, farther than
    ``min_angle_deg`` from the identity, that maps the cloud closest onto itself: the best of a
    rotation grid, then 10 Kabsch steps from each of its ``refine_best`` best."""
    c = jnp.asarray(points - points.mean(0), jnp.float32)
    rots = jnp.asarray(reg.rotation_grid(num_rotations))

    def adds(r):
        return jnp.mean(jnp.sqrt(reg._nearest(c @ r.T, c)[1]))

    def refine(r):
        def step(r, _):
            m = c[reg._nearest(c @ r.T, c)[0]]
            u, _, vt = jnp.linalg.svd(c.T @ m)
            d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
            return vt.T @ jnp.diag(jnp.array([1.0, 1.0, d])) @ u.T, None
        return jax.lax.scan(step, r, None, length=10)[0]

    d = np.array(jax.jit(lambda rs: jax.lax.map(adds, rs))(rots))
    d[np.degrees(np.asarray(se3.geodesic_distance(rots, jnp.eye(3)))) < min_angle_deg] = np.inf
    best = (np.inf, 0.0)
    for i in np.argsort(d)[:refine_best]:
        r = jax.jit(refine)(rots[i])
        ang = float(np.degrees(se3.geodesic_distance(r, jnp.eye(3))))
        if ang > min_angle_deg:
            best = min(best, (float(adds(r)), ang))
    return best


def true_pose(base_from_camera, object_index: int, trial: int):
    """camera_from_object of one trial: a Haar-random rotation, translation ~ N(0, 3 cm)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(1000 * object_index + trial))
    base_from_object = se3.make_pose(se3.random_rotation(k1), 0.03 * jax.random.normal(k2, (3,)))
    return frames.scene_frames(base_from_camera, base_from_object=base_from_object).camera_from_object


def observe(mesh, pose, intr, noise, seed: int):
    """(observed (512, 3) camera frame, number of visible object pixels)."""
    img = depth.render_depth(mesh, pose, intr, HEIGHT, WIDTH, noise, jax.random.PRNGKey(seed))
    pts, valid = depth.depth_to_cloud(img.depth, intr, img.mask)
    n = int(valid.sum())
    if n == 0:
        raise RuntimeError("the object is not in view")
    return depth.resample_points(pts, valid, OBSERVED_POINTS, jax.random.PRNGKey(seed + 7)), n


def summarize(rows, asymmetric=()):
    def stats(rs):
        rot = np.array([r["rotation_deg"] for r in rs])
        tr = np.array([r["translation_mm"] for r in rs])
        adds = np.array([r["adds_mm"] for r in rs])
        return {"n": len(rs), "success_pct": float(100 * np.mean(adds < 1000 * SUCCESS_ADDS)),
                "pose_within_5deg_5mm_pct": float(100 * np.mean((rot < 5) & (tr < 5))),
                "median_rotation_deg": float(np.median(rot)), "median_translation_mm": float(np.median(tr)),
                "median_adds_mm": float(np.median(adds)), "p90_adds_mm": float(np.percentile(adds, 90))}
    out = []
    for cond in CONDITIONS:
        rs = [r for r in rows if r["condition"] == cond]
        if not rs:
            continue
        out.append({"condition": cond, "group": "all", **stats(rs)})
        for g in ("procedural", "real mesh", "asymmetric"):
            sub = [r for r in rs if (r["object"] in asymmetric if g == "asymmetric" else r["group"] == g)]
            if sub:
                out.append({"condition": cond, "group": g, **stats(sub)})
    return out


def time_batch(objects, intr, base_from_camera, batch: int, repeats: int):
    """Per-view wall / CPU seconds of one jit(vmap) call over ``batch`` views of one object."""
    _, _, mesh, pts, nrm = objects[0]
    noise = depth.depth_noise(**BASE)
    views = jnp.stack([observe(mesh, true_pose(base_from_camera, 0, t), intr, noise, t)[0] for t in range(batch)])
    fn = jax.jit(jax.vmap(reg.make_registration(), in_axes=(None, None, 0, 0, None)))
    w = jnp.ones(views.shape[:2])
    knobs = reg.default_knobs()
    t0 = time.perf_counter()
    fn(pts, nrm, views, w, knobs).camera_from_object.block_until_ready()
    compile_s = time.perf_counter() - t0
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(pts, nrm, views, w, knobs).camera_from_object.block_until_ready()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"batch": batch, "compile_s": compile_s, "median_wall_s_per_view": float(np.median(wall)) / batch,
            "median_cpu_s_per_view": float(np.median(cpu)) / batch, "repeats": repeats}


def time_single(objects, intr, base_from_camera, repeats: int):
    """Wall / CPU seconds of warm :func:`register` calls on one view.  ``compile_s`` is the wall
    time of this section's first call: the compile time with ``--timing-only``; after the
    accuracy section (same config and shapes, already compiled) it is one more warm call, and
    the compile shows in that section's first run (``runs[0].wall_s``)."""
    _, _, mesh, pts, nrm = objects[0]
    obs, _ = observe(mesh, true_pose(base_from_camera, 0, 0), intr, depth.depth_noise(**BASE), 0)
    t0 = time.perf_counter()
    reg.register(pts, nrm, obs).camera_from_object.block_until_ready()
    compile_s = time.perf_counter() - t0
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        reg.register(pts, nrm, obs).camera_from_object.block_until_ready()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"compile_s": compile_s, "median_wall_s": float(np.median(wall)), "min_wall_s": float(np.min(wall)),
            "median_cpu_s": float(np.median(cpu)), "repeats": repeats}


def markdown(summary) -> str:
    lines = ["| condition | objects | success (ADD-S < 5 mm) | within 5 deg and 5 mm | median rotation error | "
             "median translation error | median / p90 ADD-S |", "|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['condition']} | {s['group']} ({s['n']}) | {s['success_pct']:.0f} % | "
                     f"{s['pose_within_5deg_5mm_pct']:.0f} % | {s['median_rotation_deg']:.2f} deg | "
                     f"{s['median_translation_mm']:.2f} mm | {s['median_adds_mm']:.2f} / {s['p90_adds_mm']:.2f} mm |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="JSON result (default benchmarks/results/registration-<backend>.json)")
    ap.add_argument("--trials", type=int, default=3, help="poses per object and condition")
    ap.add_argument("--timing-only", action="store_true", help="only the timing section (e.g. on a GPU)")
    ap.add_argument("--quick", action="store_true", help="2 objects, 1 trial, 2 conditions (smoke run)")
    ap.add_argument("--batch", type=int, default=8, help="views per vmapped call in the timing section")
    ap.add_argument("--repeats", type=int, default=10, help="timed calls per timing case")
    a = ap.parse_args(argv)
    backend = jax.default_backend()
    out = a.out or f"benchmarks/results/registration-{backend}.json"
    intr = depth.intrinsics_from_fov(WIDTH, HEIGHT, FOV_DEG)
    base_from_camera = frames.look_at(CAMERA_EYE, (0.0, 0.0, 0.0))
    load_start = os.getloadavg()
    procedural, real = (PROCEDURAL[:1], REAL[:1]) if a.quick else (PROCEDURAL, REAL)
    objects = load_objects(procedural, real)
    symmetry = {}
    for name, _, _, pts, _ in tqdm([] if a.timing_only else objects, desc="self-symmetry"):
        e, ang = self_symmetry(pts[:768])  # None, None: every refined self-rotation fell back to the identity
        symmetry[name] = {"self_adds_mm": 1000 * e if np.isfinite(e) else None, "angle_deg": ang if np.isfinite(e) else None}
    asymmetric = tuple(n for n, v in symmetry.items()
                       if v["self_adds_mm"] is None or v["self_adds_mm"] >= 1000 * SUCCESS_ADDS)
    conditions = list(CONDITIONS)[:2] if a.quick else list(CONDITIONS)
    trials = 1 if a.quick else a.trials
    rows = []
    if not a.timing_only:
        work = [(i, c, t) for c in conditions for i in range(len(objects)) for t in range(trials)]
        for i, cond, t in tqdm(work, desc="registrations"):
            name, group, mesh, pts, nrm = objects[i]
            pose = true_pose(base_from_camera, i, t)
            noise = depth.depth_noise(**{**BASE, **CONDITIONS[cond]})
            obs, n_vis = observe(mesh, pose, intr, noise, seed=100 * i + t)
            t0, c0 = time.perf_counter(), time.process_time()
            r = reg.register(pts, nrm, obs)
            r.camera_from_object.block_until_ready()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            err = frames.pose_error(r.camera_from_object, pose)
            rows.append({"object": name, "group": group, "condition": cond, "trial": t, "visible_pixels": n_vis,
                         "rotation_deg": float(err.rotation), "translation_mm": 1000 * float(err.translation),
                         "adds_mm": 1000 * float(reg.symmetric_error(pts, r.camera_from_object, pose)),
                         "score": float(r.score), "inlier_fraction": float(r.inlier_fraction),
                         "wall_s": wall, "cpu_s": cpu})
    timing = {"single": time_single(objects, intr, base_from_camera, a.repeats),
              "vmap": time_batch(objects, intr, base_from_camera, a.batch, max(2, a.repeats // 3))}
    if rows:
        warm = rows[1:]  # the first call compiles
        timing["accuracy_runs"] = {"median_wall_s": float(np.median([r["wall_s"] for r in warm])),
                                   "median_cpu_s": float(np.median([r["cpu_s"] for r in warm])), "n": len(warm)}
    summary = summarize(rows, asymmetric)
    per_object = []
    for name in symmetry:
        rs = [r for r in rows if r["object"] == name]
        if rs:
            per_object.append({"object": name, **symmetry[name], "n": len(rs),
                               "success_pct": float(100 * np.mean([r["adds_mm"] < 1000 * SUCCESS_ADDS for r in rs])),
                               "pose_within_5deg_5mm_pct": float(100 * np.mean(
                                   [r["rotation_deg"] < 5 and r["translation_mm"] < 5 for r in rs])),
                               "median_adds_mm": float(np.median([r["adds_mm"] for r in rs]))})
    result = {
        "command": "python -m benchmarks.registration" + ("" if argv is None else " " + " ".join(argv)),
        "date": datetime.date.today().isoformat(), "backend": backend, "device": str(jax.devices()[0]),
        "machine": platform.machine(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
        "load_average_start": load_start, "load_average_end": os.getloadavg(),
        "config": reg.default_config().__dict__, "knobs": {k: float(v) for k, v in reg.default_knobs()._asdict().items()},
        "camera": {"width": WIDTH, "height": HEIGHT, "fov_x_deg": FOV_DEG, "eye": CAMERA_EYE},
        "model_points": MODEL_POINTS, "observed_points": OBSERVED_POINTS, "base_noise": BASE,
        "conditions": {c: {**BASE, **CONDITIONS[c]} for c in conditions}, "trials": trials,
        "objects": [o[0] for o in objects], "symmetry": symmetry, "asymmetric": list(asymmetric),
        "timing": timing, "summary": summary, "per_object": per_object, "runs": rows,
    }
    atomic.atomic_write_text(out, json.dumps(result, indent=1) + "\n")
    if summary:
        print(markdown(summary))
        print("\n| object | near-symmetry: angle, self-ADD-S | success (ADD-S < 5 mm) | within 5 deg and 5 mm | "
              "median ADD-S |\n|---|---|---|---|---|")
        for o in per_object:
            sym = "none found" if o["angle_deg"] is None else f"{o['angle_deg']:.0f} deg, {o['self_adds_mm']:.1f} mm"
            print(f"| {o['object']} | {sym} | {o['success_pct']:.0f} % | "
                  f"{o['pose_within_5deg_5mm_pct']:.0f} % | {o['median_adds_mm']:.2f} mm |")
    t = timing["single"]
    print(f"time per registration ({backend}): {t['median_wall_s']:.3f} s wall, {t['median_cpu_s']:.3f} s CPU "
          f"(first call {t['compile_s']:.1f} s); vmap x{timing['vmap']['batch']}: "
          f"{timing['vmap']['median_wall_s_per_view']:.3f} s per view; load average {load_start} -> {os.getloadavg()}")
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
