"""From a camera to the robot: the paper's transfer and inference phases around the sampler.

    python -m experiments.camera_demo [--category hammer --task use] [--grasps-out camera_grasps.json]
    python -m experiments.demo --from-camera [the same options]
    python -m experiments.camera_demo --compare 12    # partial cloud vs full cloud after registration
    python -m experiments.camera_demo --compare 12 --params-list shipped,partial-ft=runs/partial/params.npz
    python -m experiments.camera_demo --view-fidelity  # the partial-view augmentation vs rendered views
    python -m experiments.camera_demo --dsm-check data_cache/grasps_cpu8 --params-list shipped,runs/partial/params.npz

The chain (every stage prints its error against the ground truth and its time):

1. **Scene.**  Robot base frame z up; a pinhole camera (320 x 240, 50 deg horizontal field
   of view) 0.6 m from the work area; a built-in test object (:func:`hgd_jax.objects.make_object`)
   at a demonstration pose A in the base frame.
2. **Demonstration seen by the camera.**  A synthetic human grasp (:func:`hgd_jax.demos.generate_demo`,
   generated in the object frame, then moved into the camera frame: what a hand-pose
   estimator would report) and one depth view of the object with the hand in front of it
   (the hand occludes the object; 1 mm depth noise, 5 % dropout).
3. **Object pose in the demonstration view** (:func:`hgd_jax.perception.registration.register`
   on the object's masked points; the model is the object's 2048-point surface cloud).
4. **Transfer**: the camera-frame hand into the object frame with the estimated pose
   (:func:`hgd_jax.perception.frames.demo_to_object_frame`); error of the wrist position and
   the hand's root rotation against the generated demonstration.
5. **Sampling** in the object frame: :func:`hgd_jax.sample` with the shipped checkpoint
   (``hgd_jax.load_pretrained()``), the short schedule, sorted by guidance loss.
6. **The object in a new pose B**: a second depth view (no hand; noise, dropout and a
   straight-edged occluder hiding 15 % of the object), registration again.
7. **Grasps in the robot frame**: ``base_from_camera @ camera_from_object(estimate) @ grasp``;
   error of the grasp centres and orientations against the grasps placed with the true pose;
   written as a grasp file (:mod:`hgd_jax.perception.grasp_file`, base frame).
8. **Simulated check in pose B**: the robot-frame grasps, seen from the object's true pose,
   checked with plain MuJoCo (:func:`hgd_jax.sim.reference_check`, gravity along the base
   frame's -z); the same grasps placed with the true pose are checked alongside.

``--compare N`` runs N test demonstrations through two ways of using one partial view of
the object (after the hand has left): sampling on the partial cloud directly in the camera
frame, and registering the model and sampling on its full cloud in the object frame; both
are checked in simulation and scored for task compliance (:mod:`hgd_jax.metrics`), and the
result goes to ``experiments/results/camera_partial_vs_full.{json,md}``.  ``--params-list`` compares
several parameter files on the same views, registrations and keys (one table, a row pair per
file: e.g. the shipped DiT and one fine-tuned with ``experiments.train --partial-views``).
``--view-fidelity`` measures how close the training augmentation's partial views
(:mod:`hgd_jax.perception.partial_views`) come to rendered depth views of the same objects;
``--dsm-check DATA`` prints the models' denoising loss on full and partial clouds of a dataset, in
the objects' frame and turned.
``docs/camera.md`` shows the chain's output, the comparison and the frames and grasp-file conventions.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from hgd_jax import api, atomic, metrics, se3
from hgd_jax.demos import generate_demo, task_part
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.targets import demo_to_target
from hgd_jax.objects import make_object, sample_surface, to_trimesh
from hgd_jax.perception import depth, frames, grasp_file, registration as reg

WIDTH, HEIGHT, FOV_DEG = 320, 240, 50.0
CAMERA_EYE = (0.95, -0.25, 0.45)  # m, base frame
WORK_CENTRE = (0.5, 0.0, 0.05)  # m, base frame: where the camera looks
MODEL_POINTS, OBSERVED_POINTS, CLOUD_POINTS = 2048, 512, 1024
DEMO_NOISE = dict(depth_std=0.001, dropout=0.05)
NEW_POSE_NOISE = dict(depth_std=0.001, dropout=0.05, occlusion=0.15)
COMPARE_CASES = (("mug", "use"), ("knife", "use"), ("hammer", "use"), ("power_drill", "use"), ("teapot", "hold"),
                 ("stapler", "use"), ("wrench", "use"), ("bottle", "handover"), ("scissors", "use"),
                 ("screwdriver", "use"), ("fryingpan", "use"), ("flashlight", "hold"))


@dataclasses.dataclass(frozen=True)
class Camera:
    """The scene's camera: intrinsics and ``base_from_camera`` (4, 4)."""

    intr: depth.PinholeIntrinsics
    height: int
    width: int
    base_from_camera: jax.Array


def make_camera(width: int = WIDTH, height: int = HEIGHT, fov_deg: float = FOV_DEG) -> Camera:
    return Camera(depth.intrinsics_from_fov(width, height, fov_deg), height, width,
                  frames.look_at(CAMERA_EYE, WORK_CENTRE))


def object_pose(xy, yaw: float, z: float = WORK_CENTRE[2]) -> jax.Array:
    """base_from_object: the object upright (its z along the base z), turned by yaw [rad], at (x, y, z) [m]."""
    return se3.make_pose(se3.so3_exp(jnp.array([0.0, 0.0, yaw])), jnp.array([xy[0], xy[1], z]))


def observe(mesh, cam: Camera, camera_from_object, noise: dict, key, occluders=(), min_faces: int = 0):
    """(observed points (OBSERVED_POINTS, 3) camera frame, DepthImage) of one view."""
    k1, k2 = jax.random.split(key)
    img = depth.render_depth(mesh, camera_from_object, cam.intr, cam.height, cam.width, depth.depth_noise(**noise), k1,
                             occluders=occluders, min_faces=min_faces)
    pts, valid = depth.depth_to_cloud(img.depth, cam.intr, img.mask)
    if int(valid.sum()) < 16:
        raise RuntimeError("the object is (almost) not visible in this view")
    return depth.resample_points(pts, valid, OBSERVED_POINTS, k2), img


def hand_mesh(model: mano_lib.HandModel, mano: mano_lib.ManoParams):
    """(vertices (V, 3), faces (F, 3)) of the posed hand, in the frame of ``mano``."""
    return np.asarray(mano_lib.forward(model, mano).vertices), np.asarray(model.faces)


def robot_grasps(grasps_obj, cam: Camera, camera_from_object) -> jax.Array:
    """Grasps gripper -> object frame -> gripper -> robot base frame with the given object pose."""
    return frames.grasps_to_frame(grasps_obj, frames.SceneFrames(cam.base_from_camera, camera_from_object), "base")


def check_in_pose(obj, grasps_base, base_from_object_true, sim_config=None):
    """Plain-MuJoCo outcomes of robot-frame grasps on ``obj`` at its true pose: the grasps are
    expressed in the object's true frame and gravity points along the base frame's -z."""
    from hgd_jax import sim
    poses = np.asarray(se3.invert(base_from_object_true) @ jnp.asarray(grasps_base), np.float64)
    down = np.asarray(base_from_object_true, np.float64)[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    cfg = dataclasses.replace(sim_config or sim.default_config(), gravity_dir=tuple(float(v) for v in down))
    return sim.reference_check(obj, poses, cfg)


def grasp_errors(estimated, exact):
    """Per grasp: distance of the grasp centres [m] and rotation angle [deg] between grasps (N, 4, 4)
    (NumPy, float64)."""
    a, b = np.asarray(estimated, np.float64), np.asarray(exact, np.float64)
    c = np.array([0.0, 0.0, 0.1034, 1.0])
    d = np.linalg.norm((a @ c)[:, :3] - (b @ c)[:, :3], axis=-1)
    cos = (np.einsum("nij,nij->n", a[:, :3, :3], b[:, :3, :3]) - 1.0) / 2.0
    return d, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        t, self.t0 = time.perf_counter() - self.t0, time.perf_counter()
        return t


def _line(stage: str, error: str, seconds: float, note: str = "") -> dict:
    print(f"{stage:34s} {error:62s} {seconds:7.2f} s{note}")
    return {"stage": stage, "error": error, "seconds": seconds}


def run_chain(category: str, task: str, *, params, model_cfg, sampler: str = "small", num_grasps: int = 8,
              seed: int = 0, object_seed: int = 2_000_000, reg_config: reg.RegistrationConfig | None = None,
              check_exact: bool = True, grasps_out: str | None = None, camera: Camera | None = None,
              mano_object: mano_lib.ManoParams | None = None) -> dict:
    """The whole chain on one object; prints one line per stage and returns the stages' records
    (``stages``), the poses, the grasps in every frame and the simulated outcomes.

    ``mano_object``: the demonstrating hand in the object frame (ground truth); default a
    synthetic demonstration of ``task`` (:func:`hgd_jax.demos.generate_demo`)."""
    cam = make_camera() if camera is None else camera
    clock = Timer()
    stages = []
    obj = make_object(category, object_seed)
    mesh = to_trimesh(obj)
    model = sample_surface(obj, MODEL_POINTS, seed=seed)
    cloud = sample_surface(obj, CLOUD_POINTS, seed=seed + 1).points
    hand = builtin_hand()
    base_from_a = object_pose((0.52, 0.04), 0.6)
    base_from_b = object_pose((0.45, -0.08), -1.9)
    cam_from_a = frames.scene_frames(cam.base_from_camera, base_from_object=base_from_a).camera_from_object
    cam_from_b = frames.scene_frames(cam.base_from_camera, base_from_object=base_from_b).camera_from_object
    stages.append(_line("scene", f"{obj.name}, camera {np.linalg.norm(np.subtract(CAMERA_EYE, WORK_CENTRE)):.2f} m "
                        f"away, {cam.width} x {cam.height}", clock()))

    if mano_object is None:
        demo = generate_demo(obj, task, seed, model=hand)
        mano_obj_true, what = mano_lib.ManoParams(*(jnp.asarray(x, jnp.float32) for x in demo.params)), "synthetic"
    else:
        mano_obj_true, what = mano_lib.ManoParams(*(jnp.asarray(x, jnp.float32) for x in mano_object)), "given"
    mano_cam = frames.mano_to_frame(mano_obj_true, cam_from_a)  # what a hand-pose estimator reports
    stages.append(_line("demonstration (camera frame)", f"{what}, task {task} -> {task_part(category, task).part}",
                        clock()))

    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    faces = len(mesh.faces) + len(hand.faces)  # every view pads to this scene's face bucket: one compile
    obs_a, img_a = observe(mesh, cam, cam_from_a, DEMO_NOISE, keys[0], occluders=[hand_mesh(hand, mano_cam)],
                           min_faces=faces)
    clean = depth.render_depth(mesh, cam_from_a, cam.intr, cam.height, cam.width, min_faces=faces)
    hidden = 1.0 - float(img_a.mask.sum()) / max(float(clean.mask.sum()), 1.0)
    stages.append(_line("demo view (depth, hand in front)", f"{int(img_a.mask.sum())} object pixels, the hand and "
                        f"dropout hide {100 * hidden:.0f} %", clock()))

    est_a = reg.register(model.points, model.normals, obs_a, config=reg_config)
    est_a.camera_from_object.block_until_ready()
    e = frames.pose_error(est_a.camera_from_object, cam_from_a)
    adds = reg.symmetric_error(model.points, est_a.camera_from_object, cam_from_a)
    stages.append(_line("registration, demo view", f"rot {float(e.rotation):.2f} deg, trans {1000 * float(e.translation):.1f}"
                        f" mm, ADD-S {1000 * float(adds):.1f} mm", clock(), "  (first call: compiles)"))

    mano_obj = frames.demo_to_object_frame(frames.CameraDemo(mano_cam, est_a.camera_from_object))
    wrist = float(jnp.linalg.norm(mano_obj.trans - mano_obj_true.trans))
    root = float(jnp.degrees(se3.geodesic_distance(se3.so3_exp(mano_obj.pose[:3]), se3.so3_exp(mano_obj_true.pose[:3]))))
    stages.append(_line("demo -> object frame", f"wrist {1000 * wrist:.1f} mm, hand rotation {root:.2f} deg", clock()))

    sc = api.SampleConfig(model=model_cfg, sampler=cli.sampler_config(sampler), select="best")
    res = api.sample(params, cloud, mano_obj, keys[1], num_grasps=num_grasps, config=sc, hand=hand)
    grasps_obj = res.grasps.block_until_ready()
    stages.append(_line("sampling (object frame)", f"{num_grasps} grasps, best: {100 * float(res.region_distance[0]):.1f}"
                        f" cm to P_region, {float(jnp.degrees(res.angle[0])):.1f} deg to D_direct", clock(),
                        "  (first call: compiles)"))

    obs_b, img_b = observe(mesh, cam, cam_from_b, NEW_POSE_NOISE, keys[2], min_faces=faces)
    est_b = reg.register(model.points, model.normals, obs_b, config=reg_config)
    est_b.camera_from_object.block_until_ready()
    e = frames.pose_error(est_b.camera_from_object, cam_from_b)
    adds = reg.symmetric_error(model.points, est_b.camera_from_object, cam_from_b)
    stages.append(_line("registration, new pose", f"rot {float(e.rotation):.2f} deg, trans {1000 * float(e.translation):.1f}"
                        f" mm, ADD-S {1000 * float(adds):.1f} mm ({int(img_b.mask.sum())} px)", clock()))

    grasps_base = robot_grasps(grasps_obj, cam, est_b.camera_from_object)
    exact_base = robot_grasps(grasps_obj, cam, cam_from_b)
    d, ang = grasp_errors(grasps_base, exact_base)
    stages.append(_line("grasps -> robot base frame", f"grasp centres {1000 * float(np.median(d)):.1f} mm (max "
                        f"{1000 * float(d.max()):.1f}), {float(np.median(ang)):.2f} deg from the exact pose", clock()))

    out = check_in_pose(obj, grasps_base, base_from_b)
    held = np.asarray(out.outcome) == 0
    exact = check_in_pose(obj, exact_base, base_from_b) if check_exact else None
    comp = metrics.task_compliance(obj, np.asarray(se3.invert(base_from_b) @ grasps_base),
                                   task_part(category, task).part, np.asarray(res.target.rot))
    ok = metrics.task_success(held, comp.compliant)
    note = "" if exact is None else f"; exact pose {int((np.asarray(exact.outcome) == 0).sum())}/{num_grasps} held"
    stages.append(_line("simulated check in the new pose", f"{int(held.sum())}/{num_grasps} held, "
                        f"{int(ok.sum())} task-oriented{note}", clock(), "  (plain MuJoCo)"))

    if grasps_out:
        gs = grasp_file.grasp_set(np.asarray(grasps_base, np.float64), "base", score=np.asarray(res.loss),
                                  outcome=np.asarray(out.outcome), object_name=obj.name,
                                  frame_from_object=np.asarray(frames.frame_from_object(
                                      frames.SceneFrames(cam.base_from_camera, est_b.camera_from_object), "base")))
        grasp_file.write_grasps(grasps_out, gs)
        print(f"grasps (robot base frame): {grasps_out}")
    return {"stages": stages, "object": obj.name, "camera_from_object_true": (cam_from_a, cam_from_b),
            "camera_from_object_estimated": (est_a.camera_from_object, est_b.camera_from_object),
            "mano_object_true": mano_obj_true, "mano_object": mano_obj, "grasps_object": grasps_obj,
            "grasps_base": grasps_base, "grasps_base_exact": exact_base, "outcome": np.asarray(out.outcome),
            "outcome_exact": None if exact is None else np.asarray(exact.outcome), "task_success": ok}


# --- partial cloud vs full cloud after registration -----------------------------------------

class Model(NamedTuple):
    """A score network of the comparison: its label, parameters, config and what the file records."""

    name: str
    params: dict
    config: object
    record: dict


def load_models(spec: str) -> list[Model]:
    """``--params-list``: comma-separated entries ``shipped`` (``hgd_jax.load_pretrained()``),
    ``PATH`` or ``NAME=PATH`` (a parameter file labelled NAME; default label: the path)."""
    import hashlib

    from hgd_jax.train import checkpoint, pretrained
    models = []
    for entry in (e.strip() for e in spec.split(",")):
        if not entry:
            continue
        name, _, path = entry.rpartition("=") if "=" in entry else (entry, "", entry)
        file = pretrained.pretrained_path("dit") if path == "shipped" else path
        params, cfg, meta = checkpoint.load_params(file)
        with open(file, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        init = (meta.get("init_params") or {}).get("file")
        if init and os.path.isabs(init) and os.path.abspath(init).startswith(os.getcwd() + os.sep):
            init = os.path.relpath(init)  # paths inside the working folder are shown relative to it
        record = {"params": "hgd_jax.load_pretrained()" if path == "shipped" else path, "sha256": digest,
                  "step": meta.get("step"), "data": meta.get("data"),
                  "partial_views": (meta.get("partial_views") or {}).get("prob", 0.0), "init_params": init}
        models.append(Model(name or path, params, cfg, record))
    if not models or len({m.name for m in models}) != len(models):
        raise SystemExit(f"--params-list {spec!r}: give one or more entries with distinct names")
    return models


def _scores(obj, grasps_obj, base_from_obj, part, target) -> dict:
    """Held, task-compliant, task-oriented, authors' criterion and outcome shares (%) of grasps
    (N, 4, 4) in the true object frame."""
    from hgd_jax import sim
    g = np.asarray(grasps_obj, np.float64)
    out = check_in_pose(obj, np.asarray(base_from_obj) @ g, base_from_obj)
    code = np.asarray(out.outcome)
    held = code == sim.SUCCESS
    comp = metrics.task_compliance(obj, g, part, np.asarray(target.rot))
    region = metrics.region_criterion(g, np.asarray(target.point), np.asarray(target.rot))
    ok = metrics.task_success(held, comp.compliant)
    return {"held_pct": float(100 * held.mean()), "compliant_pct": float(100 * comp.compliant.mean()),
            "task_success_pct": float(100 * ok.mean()), "best_task_success": bool(ok[0]),
            "authors_criterion_pct": float(100 * np.mean(region)),
            "outcome_pct": {n: float(100 * np.mean(code == i)) for i, n in enumerate(sim.OUTCOME_NAMES)}}


METHODS = (("partial", "partial cloud, camera frame"), ("partial_base", "partial cloud, robot base frame"),
           ("registered_full", "registration + full cloud"))


def compare(cases, *, models: list[Model], sampler: str, num_grasps: int, seed: int, out_json: str, out_md: str,
            command: str, full_check: bool = True):
    """Each case: one view of the object (no hand), the hand in the camera frame; for every model,
    grasps sampled (a) on the partial cloud in the camera frame, (b) on the partial cloud in the
    robot base frame (moved there with the camera's extrinsics: z up, as the training objects
    stand) and (c) on the full cloud in the object frame after registration (one registration per
    case, the same keys for every model and method); all mapped into the true object frame and
    checked."""
    from tqdm import tqdm
    cam = make_camera()
    hand = builtin_hand()
    configs = {m.name: api.SampleConfig(model=m.config, sampler=cli.sampler_config(sampler), select="best")
               for m in models}
    rows = []
    for k, (category, task) in enumerate(tqdm(cases, desc="demonstrations")):
        obj = make_object(category, 2_000_000)
        mesh = to_trimesh(obj)
        model = sample_surface(obj, MODEL_POINTS, seed=seed)
        full = sample_surface(obj, CLOUD_POINTS, seed=seed + 1).points
        demo = generate_demo(obj, task, seed, model=hand)
        mano_obj = mano_lib.ManoParams(*(jnp.asarray(x, jnp.float32) for x in demo.params))
        base_from_obj = object_pose((0.5 + 0.03 * np.sin(k), 0.03 * np.cos(k)), 0.7 * k)
        cam_from_obj = frames.scene_frames(cam.base_from_camera, base_from_object=base_from_obj).camera_from_object
        mano_cam = frames.mano_to_frame(mano_obj, cam_from_obj)
        keys = jax.random.split(jax.random.PRNGKey(seed + k), 4)
        img = depth.render_depth(mesh, cam_from_obj, cam.intr, cam.height, cam.width, depth.depth_noise(**DEMO_NOISE),
                                 keys[0])
        pts, valid = depth.depth_to_cloud(img.depth, cam.intr, img.mask)
        partial = depth.resample_points(pts, valid, CLOUD_POINTS, keys[1])
        target_true = demo_to_target(mano_obj, jnp.asarray(full), model=hand)  # the task metric's target
        part = task_part(category, task).part
        est = reg.register(model.points, model.normals, partial[:OBSERVED_POINTS])
        mano_est = frames.demo_to_object_frame(frames.CameraDemo(mano_cam, est.camera_from_object))
        record = {"object": obj.name, "task": task, "part": part, "visible_pixels": int(valid.sum()),
                  "registration_adds_mm": 1000 * float(reg.symmetric_error(model.points, est.camera_from_object,
                                                                           cam_from_obj)), "results": {}}
        for m in models:
            sc = configs[m.name]
            # (a) the partial cloud, camera frame
            res_a = api.sample(m.params, partial, mano_cam, keys[2], num_grasps=num_grasps, config=sc, hand=hand)
            # (b) the partial cloud moved into the robot base frame with the camera's extrinsics (z up)
            res_c = api.sample(m.params, se3.transform_points(cam.base_from_camera, partial),
                               frames.mano_to_frame(mano_cam, cam.base_from_camera), keys[2], num_grasps=num_grasps,
                               config=sc, hand=hand)
            # (c) registration, full cloud, object frame
            res_b = api.sample(m.params, full, mano_est, keys[2], num_grasps=num_grasps, config=sc, hand=hand)
            grasps = {"partial": se3.invert(cam_from_obj) @ res_a.grasps,
                      "partial_base": se3.invert(base_from_obj) @ res_c.grasps,
                      "registered_full": se3.invert(cam_from_obj) @ est.camera_from_object @ res_b.grasps}
            record["results"][m.name] = {name: _scores(obj, g, base_from_obj, part, target_true)
                                         for name, g in grasps.items()}
        rows.append(record)

    def mean(name, method, key):
        return float(np.mean([r["results"][name][method][key] for r in rows]))

    summary = {}
    for m in models:
        summary[m.name] = {}
        for method, _ in METHODS:
            s = {k: mean(m.name, method, k) for k in ("held_pct", "compliant_pct", "task_success_pct",
                                                     "best_task_success", "authors_criterion_pct")}
            s["outcome_pct"] = {n: float(np.mean([r["results"][m.name][method]["outcome_pct"][n] for r in rows]))
                                for n in rows[0]["results"][m.name][method]["outcome_pct"]}
            summary[m.name][method] = s
    result = {"command": command, "date": datetime.date.today().isoformat(), "backend": jax.default_backend(),
              "num_grasps": num_grasps, "sampler": sampler,
              "models": [{"name": m.name, **m.record} for m in models], "summary": summary, "cases": rows}
    if full_check:
        result["unguided_test_split"] = unguided_test_split(models, seed=seed)
    atomic.atomic_write_text(out_json, json.dumps(result, indent=1) + "\n")
    lines = [f"# Partial cloud vs full cloud after registration ({len(rows)} test demonstrations)", "",
             f"`{command}` ({result['date']}, {result['backend']}); {num_grasps} grasps per demonstration and "
             "method, sorted by guidance loss; held = plain-MuJoCo check at the object's true pose.", "",
             "| parameters | file | steps | partial views in training | initial parameters |", "|---|---|---|---|---|"]
    for m in result["models"]:
        lines.append(f"| {m['name']} | `{m['params']}` (sha256 {m['sha256'][:12]}) | {m['step']} | "
                     f"{m['partial_views']} | {m['init_params'] or '-'} |")
    lines += ["", "| parameters | method | held | task-compliant | task-oriented success | best grasp task-oriented "
              "| authors' criterion | collision | no contact |", "|---|---|---|---|---|---|---|---|---|"]
    for m in models:
        for method, label in METHODS:
            s = summary[m.name][method]
            lines.append(f"| {m.name} | {label} | {s['held_pct']:.1f} % | {s['compliant_pct']:.1f} % | "
                         f"{s['task_success_pct']:.1f} % | {100 * s['best_task_success']:.0f} % "
                         f"({round(s['best_task_success'] * len(rows))} / {len(rows)}) | "
                         f"{s['authors_criterion_pct']:.1f} % | {s['outcome_pct']['collision']:.1f} % | "
                         f"{s['outcome_pct']['no_contact']:.1f} % |")
    if full_check:
        u = result["unguided_test_split"]
        lines += ["", f"Full clouds, no demonstration: {u['objects']} test objects x {u['grasps_per_object']} unguided "
                  f"grasps, the paper's sampler ({' x '.join(map(str, u['schedule'][:2]))} + {u['schedule'][2]}), "
                  "plain-MuJoCo check with the default SimConfig, the protocol of `experiments.eval_sampler`:", "",
                  "| parameters | simulated success | collision | no contact | slipped |", "|---|---|---|---|---|"]
        for m in models:
            o = u["models"][m.name]
            lines.append(f"| {m.name} | {o['success_pct']:.1f} % | {o['outcome_pct']['collision']:.1f} % | "
                         f"{o['outcome_pct']['no_contact']:.1f} % | {o['outcome_pct']['slipped']:.1f} % |")
    head = " | ".join(f"{m.name}: {w} held / task" for m in models for w in ("partial", "partial base", "full"))
    lines += ["", f"| object | task | visible px | registration ADD-S | {head} |",
              "|---|---|---|---|" + "---|" * (len(METHODS) * len(models))]
    for r in rows:
        cells = " | ".join(f"{r['results'][m.name][method]['held_pct']:.0f} / "
                           f"{r['results'][m.name][method]['task_success_pct']:.0f} %"
                           for m in models for method, _ in METHODS)
        lines.append(f"| {r['object']} | {r['task']} | {r['visible_pixels']} | {r['registration_adds_mm']:.1f} mm | "
                     f"{cells} |")
    atomic.atomic_write_text(out_md, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def unguided_test_split(models: list[Model], *, seed: int = 0, grasps: int = 16, objects_per_category: int = 1) -> dict:
    """The full-cloud check of ``experiments.eval_sampler`` (its default protocol: the test split's
    objects, ``grasps`` unguided grasps each from the paper's sampler, 1024-point clouds, the same
    clouds and keys for every model, plain-MuJoCo check with the default SimConfig), per model:
    simulated success and outcome shares (%)."""
    from experiments import eval_sampler
    from hgd_jax import sim
    from hgd_jax.diffusion import grasp_sampler as sampling
    from hgd_jax.diffusion import guidance
    from hgd_jax.diffusion import langevin as sampler_lib
    from hgd_jax.objects import object_split
    from hgd_jax.sim import cpu_deadlock

    inst = object_split("test", objects_per_category, None)
    objs = [make_object(c, k) for c, k in inst]
    clouds = np.stack([sample_surface(o, CLOUD_POINTS, seed=[seed, i]).points for i, o in enumerate(objs)])
    check, labeller = eval_sampler.make_check(objs, "mujoco", sim.default_config(**cpu_deadlock.with_safe_chunk({})))
    sc = sampler_lib.SamplerConfig()
    out = {"objects": len(objs), "grasps_per_object": grasps, "labeller": labeller,
           "schedule": [sc.num_levels, sc.steps_per_level, sc.refine_steps], "models": {}}
    for m in models:
        fn = sampling.make_grasp_sampler(m.config, sc, grasps, guided=False)
        batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, None, None, None)))
        kn, gk, tgt = sampler_lib.default_knobs(), guidance.default_knobs(), sampling.identity_target()
        key, poses = jax.random.PRNGKey(seed), []
        for s0 in range(0, len(objs), 32):  # eval_sampler's 32 objects a call, its keys
            chunk = jnp.asarray(clouds[s0:s0 + 32])
            key, sub = jax.random.split(key)
            poses.append(np.asarray(batched(m.params, chunk, jax.random.split(sub, len(chunk)), kn, tgt, gk,
                                            jnp.eye(4))))
        code = check(np.repeat(np.arange(len(objs)), grasps), np.concatenate(poses).reshape(-1, 4, 4))
        out["models"][m.name] = {"success_pct": float(100 * np.mean(code == sim.SUCCESS)),
                                 "outcome_pct": {n: float(100 * np.mean(code == i))
                                                 for i, n in enumerate(sim.OUTCOME_NAMES)}}
        print(f"{m.name}: unguided success on the test split {out['models'][m.name]['success_pct']:.1f} %")
    return out


def dsm_check(models: list[Model], data: str, *, batches: int = 4, batch_objects: int = 16, grasps: int = 32,
              points: int = CLOUD_POINTS) -> dict:
    """The denoising-score-matching loss (:func:`hgd_jax.diffusion.score_matching.dsm_loss`) of
    every model on fixed batches of a dataset's ``train`` split (``experiments.make_dataset``
    folder ``data``): full clouds and single-view partial clouds (``partial_views`` p = 1), each
    in the object frame and turned by a random rotation (clouds and grasps together: a frame
    other than the objects' own, as the camera frame is).  The same batches, rotations and noise
    for every model; batch ``i`` is drawn from key ``100 + i``, its noise from ``7 + i``."""
    from hgd_jax.diffusion import score_matching as diffusion
    from hgd_jax.train import loop as trainer
    ds = trainer.to_device_dataset(trainer.load_process_records(data, split="train"), cloud_points=2048, seed=0,
                                   with_normals=True)
    out = {}
    for views in (0.0, 1.0):
        draw = jax.jit(trainer.make_batch_sampler(ds, batch_objects, grasps, points, partial_views=views))
        plain = [draw(jax.random.PRNGKey(100 + i)) for i in range(batches)]
        turns = [se3.make_pose(se3.random_rotation(jax.random.PRNGKey(500 + i)), jnp.zeros(3)) for i in range(batches)]
        turned = [{"cloud": b["cloud"] @ t[:3, :3].T, "grasps": t @ b["grasps"]} for b, t in zip(plain, turns)]
        for frame, bs in (("object frame", plain), ("turned", turned)):
            row = f"{'partial' if views else 'full'} clouds, {frame}"
            out[row] = {}
            for m in models:
                loss = jax.jit(lambda p, b, k, cfg=m.config: diffusion.dsm_loss(p, b, k, cfg)[0])
                out[row][m.name] = float(np.mean([float(loss(m.params, b, jax.random.PRNGKey(7 + i)))
                                                  for i, b in enumerate(bs)]))
    print(f"DSM loss, {batches} batches of {batch_objects} {data} objects x {grasps} grasps, {points} points")
    print("| clouds | " + " | ".join(m.name for m in models) + " |\n|---|" + "---|" * len(models))
    for row, v in out.items():
        print(f"| {row} | " + " | ".join(f"{v[m.name]:.3f}" for m in models) + " |")
    return out


# --- the partial-view augmentation against rendered views ------------------------------------

def view_fidelity(cases, *, seed: int = 0, views: int = 3, cloud_points: int = 2048) -> dict:
    """How close the training augmentation's partial views (:mod:`hgd_jax.perception.partial_views`,
    default knobs) come to rendered depth views: per object of ``cases``, ``views`` random cameras;
    from each, the object's ``cloud_points``-point surface cloud cut by the augmentation's rule
    (with its normals, and with the depth buffer only) and the same camera's rendered view
    (320 x 240, 50 deg, no noise) back-projected into the object frame.  Per rule, over all views
    (NumPy, the clouds' points):

    - ``kept_unseen_pct``: kept points farther than 4 mm from every rendered point;
    - ``seen_dropped_pct``: cloud points within 1 mm of a rendered point that the rule drops;
    - ``uncovered_pct``: rendered points farther than 8 mm from every kept point.
    """
    from scipy.spatial import cKDTree

    from hgd_jax.perception import partial_views as pv
    intr = depth.intrinsics_from_fov(WIDTH, HEIGHT, FOV_DEG)
    knobs = pv.default_knobs()
    rules = {"normals + depth buffer": True, "depth buffer only": False}
    stats = {r: [] for r in rules}
    for i, (category, _) in enumerate(cases):
        obj = make_object(category, 2_000_000)
        mesh = to_trimesh(obj)
        s = sample_surface(obj, cloud_points, seed=seed)
        pts, nrm = jnp.asarray(s.points), jnp.asarray(s.normals)
        for v in range(views):
            eye = pv.random_eye(jax.random.fold_in(jax.random.PRNGKey(seed), i * views + v), pts, knobs)
            centre = jnp.mean(pts, axis=0)
            up = (0.0, 0.0, 1.0) if abs(float((centre - eye)[2]) / float(jnp.linalg.norm(centre - eye))) < 0.9 \
                else (1.0, 0.0, 0.0)
            obj_from_cam = frames.look_at(eye, centre, up)
            img = depth.render_depth(mesh, se3.invert(obj_from_cam), intr, HEIGHT, WIDTH)
            seen = np.asarray(se3.transform_points(obj_from_cam, jnp.asarray(depth.cloud_points(img.depth, intr,
                                                                                               img.mask))))
            tree = cKDTree(seen)
            near = tree.query(np.asarray(pts))[0] < 0.001
            for rule, with_normals in rules.items():
                vis = np.asarray(pv.visible_mask(pts, eye, centre, nrm if with_normals else None, knobs))
                kept = np.asarray(pts)[vis]
                gap = cKDTree(kept).query(seen)[0] if len(kept) else np.full(len(seen), np.inf)
                stats[rule].append((float(np.mean(tree.query(kept)[0] > 0.004)) if len(kept) else 0.0,
                                    float(np.mean(~vis[near])), float(np.mean(gap > 0.008)), float(vis.mean())))
    out = {rule: {"kept_unseen_pct": 100 * float(np.mean([x[0] for x in st])),
                  "seen_dropped_pct": 100 * float(np.mean([x[1] for x in st])),
                  "uncovered_pct": 100 * float(np.mean([x[2] for x in st])),
                  "kept_pct": 100 * float(np.mean([x[3] for x in st]))} for rule, st in stats.items()}
    print(f"{len(cases)} objects x {views} views, {cloud_points}-point clouds, knobs {tuple(float(k) for k in knobs)}")
    print("| rule | points kept | kept, not in the rendered view | in the rendered view, dropped | "
          "rendered view not covered |\n|---|---|---|---|---|")
    for rule, r in out.items():
        print(f"| {rule} | {r['kept_pct']:.1f} % | {r['kept_unseen_pct']:.1f} % | {r['seen_dropped_pct']:.1f} % | "
              f"{r['uncovered_pct']:.1f} % |")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cli.add_params_arguments(ap, "checkpoint (.npz); default hgd_jax.load_pretrained()")
    ap.add_argument("--backbone", default="dit", choices=("dit", "mlp"))
    ap.add_argument("--category", default="hammer")
    ap.add_argument("--task", default="use", choices=("use", "hold", "liftup", "handover"))
    ap.add_argument("--object-seed", type=int, default=2_000_000, help="test-split instance seed")
    ap.add_argument("--num-grasps", type=int, default=8)
    cli.add_sampler_argument(ap, "small", choices=("paper", "small", "tiny"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--grasps-out", default="camera_grasps.json", help="grasp file (.json / .npz), robot base frame")
    ap.add_argument("--no-exact-check", action="store_true", help="skip checking the exact-pose grasps")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help=f"compare partial-cloud and registered full-cloud sampling on N (<= {len(COMPARE_CASES)}) "
                         "test demonstrations instead")
    ap.add_argument("--params-list", default=None, metavar="A,B,...",
                    help="--compare: the parameter files compared, each 'shipped', PATH or NAME=PATH "
                         "(default: --params, or the shipped checkpoint)")
    ap.add_argument("--out", default="experiments/results/camera_partial_vs_full", help="--compare: result stem")
    ap.add_argument("--no-full-check", action="store_true",
                    help="--compare: skip the unguided full-cloud check on the test split")
    ap.add_argument("--dsm-check", default=None, metavar="DATA",
                    help="print the DSM loss of the --params-list models on fixed batches of DATA's train split "
                         "(full and partial clouds, object frame and turned)")
    ap.add_argument("--view-fidelity", action="store_true",
                    help="compare the partial-view training augmentation with rendered views of the --compare "
                         "objects (all 12) and print the table")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    if a.view_fidelity:
        return view_fidelity(COMPARE_CASES, seed=a.seed)
    if a.dsm_check:
        return dsm_check(load_models(a.params_list or a.params or "shipped"), a.dsm_check)
    if a.compare:
        if not 1 <= a.compare <= len(COMPARE_CASES):
            raise SystemExit(f"--compare takes 1..{len(COMPARE_CASES)}")
        spec = a.params_list or a.params or "shipped"
        models = load_models(spec)
        names = ", ".join(f"{m.name} ({m.record['params']})" for m in models)
        print(f"models: {names}; backend {jax.default_backend()}")
        command = (f"python -m experiments.camera_demo --compare {a.compare} --params-list {spec} --num-grasps "
                   f"{a.num_grasps} --sampler {a.sampler} --seed {a.seed}" + (" --no-full-check" if a.no_full_check
                                                                             else ""))
        return compare(COMPARE_CASES[:a.compare], models=models, sampler=a.sampler, num_grasps=a.num_grasps,
                       seed=a.seed, out_json=a.out + ".json", out_md=a.out + ".md", command=command,
                       full_check=not a.no_full_check)
    params, model_cfg, src = cli.load_model(a.params, a.backbone, small=False, seed=a.seed)
    print(f"checkpoint: {src}; backend {jax.default_backend()}")
    print(f"{'stage':34s} {'error against the ground truth':62s} {'time':>9s}")
    out = run_chain(a.category, a.task, params=params, model_cfg=model_cfg, sampler=a.sampler,
                    num_grasps=a.num_grasps, seed=a.seed, object_seed=a.object_seed, check_exact=not a.no_exact_check,
                    grasps_out=a.grasps_out)
    print(f"total {time.perf_counter() - t0:.1f} s")
    return out


if __name__ == "__main__":
    main()
