"""Soak test: many guided grasps and many simulator trials, counting every non-finite value and
following memory, in bounded, resumable stages that write their JSON as they go.

    python -m benchmarks.soak --out runs/soak/soak.json                    # both stages, 10^6 each
    python -m benchmarks.soak --stage sample --out runs/soak/soak.json     # one stage per call
    python -m benchmarks.soak --model tiny --sim mujoco --grasps 64 --trials 16 --objects 4 \\
        --objects-per-call 2 --grasps-per-object 8 --out runs/soak/tiny.json            # CPU, seconds

Stage ``sample``: ``--grasps`` guided grasps (HGDiffuser, the paper's schedule by default) in
calls of ``--objects-per-call`` objects x ``--grasps-per-object`` grasps, one jitted
``vmap`` of :func:`hgd_jax.api.make_sample_fn`.  Objects: ``--objects`` procedural test-split
objects (every category in turn), each cloud ``--points`` surface points.  Hands: a new hand
per object and call, drawn from the call's seed: a random wrist roll about the surface normal
of a random cloud point, the palm facing that point from 1 cm (the palm centre there), random
finger angles (N(0, 0.15) rad) and shape (N(0, 1)); most touch the object, the others get a
fallback target (counted).  Counted per call: grasps, non-finite grasps (any NaN / inf in the pose or the
loss), whether ``SampleResult.finite`` agrees with the arrays, fallback targets.

Stage ``sim``: ``--trials`` simulator trials: the antipodal candidates of ``--objects``
objects (``--candidates-per-object`` each), ``--objects-per-call`` objects a call, each call's
poses moved by a seeded random 2 mm / 2 degree perturbation so no two calls check the same
grasps.  ``--sim-objects test``: the sample stage's procedural test objects; ``boxes``
(default): random boxes (:func:`hgd_jax.sim.scenes.demo_objects`, sizes, densities and so
masses varying), the check's primitive fast path (one box geom, 20 contact slots an
environment), so that 10^6 trials fit one lent-GPU call.  ``--sim mjx`` (default): the batched
MJX check, the test objects padded to the layouts of
:class:`hgd_jax.data.label_shards.PaddedSimLabeller` (a ladder up to 36 geoms, every step of
every grasp paying its layout's contact slots); ``--sim mujoco``: the plain-MuJoCo reference (CPU).
Counted per call: the objects, trials, outcomes, non-finite result fields (split by UNSTABLE
and the rest), MuJoCo warnings.

Memory, after every call: the device's ``bytes_in_use`` and ``peak_bytes_in_use`` (where the
backend reports them) and the process's resident set size.  ``summary`` compares the last
quarter of the calls with the first quarter after the first call (which compiles): growth of
the median device bytes and of the resident set; for the sim stage also ``after_first_pass``,
the same from the first call whose objects were all checked before (the simulator keeps one
compiled checker per object group, so device bytes grow through the first pass and should
stop there).

Resumable and bounded: the JSON (atomic) holds each stage's finished calls and the settings
that determine them (each stage its own, so a finished sample stage is kept when the sim
stage's settings change); a re-run continues a stage after its last call, and a stage of
other settings refuses the file unless ``--overwrite`` (which starts a new record).
``--budget-s`` stops starting calls when this run's mean call time says the next would end
after that many seconds; ``--max-calls`` caps the calls of this run.  A call's
inputs depend only on the seed and its index, so a resumed soak is the uninterrupted one.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import resource
import sys
import time

import numpy as np

STAGES = ("sample", "sim")
FORMAT = "hgd-jax-soak-2"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/soak/soak.json", help="the JSON (resumed when it exists)")
    p.add_argument("--stage", choices=("all", *STAGES), default="all")
    p.add_argument("--model", default="dit", help="a shipped checkpoint (dit, mlp, dit-small, ...) or 'tiny' "
                                                  "(random parameters of a tiny DiT: the pipeline, not the grasps)")
    p.add_argument("--schedule", choices=("paper", "small", "flow"), default="paper")
    p.add_argument("--grasps", type=int, default=1_000_000, help="guided grasps of the sample stage")
    p.add_argument("--trials", type=int, default=1_000_000, help="simulator trials of the sim stage")
    p.add_argument("--objects", type=int, default=256, help="procedural test objects to cycle through")
    p.add_argument("--points", type=int, default=1024, help="cloud points per object")
    p.add_argument("--objects-per-call", type=int, default=32)
    p.add_argument("--grasps-per-object", type=int, default=256)
    p.add_argument("--candidates-per-object", type=int, default=1024)
    p.add_argument("--sim", choices=("mjx", "mujoco"), default="mjx")
    p.add_argument("--sim-objects", choices=("boxes", "test"), default="boxes",
                   help="objects of the sim stage: random boxes (the primitive fast path) or the test objects")
    p.add_argument("--sim-chunk-size", type=int, default=4096, help="MJX grasps per vmapped call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-s", type=float, default=None)
    p.add_argument("--max-calls", type=int, default=None)
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    for k in ("grasps", "trials", "objects", "points", "objects_per_call", "grasps_per_object",
              "candidates_per_object", "sim_chunk_size"):
        if getattr(args, k) < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1")
    return args


STAGE_KEYS = {  # what determines each stage's results (the budget, call caps and chunk size do not)
    "sample": ("model", "schedule", "grasps", "objects", "points", "objects_per_call", "grasps_per_object", "seed"),
    "sim": ("trials", "objects", "points", "objects_per_call", "candidates_per_object", "sim", "sim_objects", "seed"),
}


def settings(args, stage: str) -> dict:
    """The settings that determine ``stage``'s calls."""
    return {k: getattr(args, k) for k in STAGE_KEYS[stage]}


def settings_hash(s: dict) -> str:
    return hashlib.sha256(json.dumps(s, sort_keys=True).encode()).hexdigest()


# --------------------------------------------------------------------------- the record


def load_record(path: str, args, stages, overwrite: bool) -> dict:
    """The soak's JSON at ``path`` (a fresh one when absent or ``overwrite``); SystemExit when
    one of ``stages`` is recorded there with other settings."""
    from hgd_jax import files
    if overwrite or not os.path.exists(path):
        return {"format": FORMAT, "stages": {}}
    rec = files.read_json(path, "soak record")
    if not isinstance(rec, dict) or rec.get("format") != FORMAT or not isinstance(rec.get("stages"), dict):
        raise files.FileFormatError(path, "soak record", f"no 'format' = {FORMAT!r} with 'stages'")
    for stage in stages:
        st = rec["stages"].get(stage)
        if st is not None and st.get("settings_hash") != settings_hash(settings(args, stage)):
            raise SystemExit(f"{path} holds a {stage} stage with other settings; use another --out or --overwrite")
    return rec


def save_record(path: str, rec: dict) -> None:
    from hgd_jax.atomic import atomic_write_text
    atomic_write_text(path, json.dumps(rec, indent=1, sort_keys=True))


def memory() -> dict:
    """Device bytes in use / peak (None where the backend does not say) and the resident set [bytes]."""
    import jax
    stats = jax.devices()[0].memory_stats() or {}
    try:
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"device_bytes": stats.get("bytes_in_use"), "device_peak_bytes": stats.get("peak_bytes_in_use"),
            "host_rss_bytes": int(rss)}


def run_calls(stage: str, rec: dict, path: str, total_calls: int, do_call, args, t0) -> None:
    """Run calls ``calls_done .. total_calls - 1`` of ``stage`` (``do_call(i) -> dict``), saving the
    record after each; stops early for ``args.budget_s`` or ``args.max_calls``."""
    from tqdm import tqdm
    budget_s, max_calls = args.budget_s, args.max_calls
    s = settings(args, stage)
    st = rec["stages"].setdefault(stage, {"settings": s, "settings_hash": settings_hash(s), "calls": total_calls,
                                          "calls_done": 0, "per_call": []})
    durations, ran = [], 0
    bar = tqdm(total=total_calls, initial=st["calls_done"], desc=stage, unit="call")
    try:
        while st["calls_done"] < total_calls:
            if max_calls is not None and ran >= max_calls:
                break
            if budget_s is not None and durations:
                est = float(np.mean(durations[1:] if len(durations) > 1 else durations))
                if time.monotonic() - t0 + est > budget_s:
                    break
            start = time.monotonic()
            row = {"call": st["calls_done"], **do_call(st["calls_done"]), **memory()}
            row["seconds"] = round(time.monotonic() - start, 4)
            durations.append(row["seconds"])
            st["per_call"].append(row)
            st["calls_done"] += 1
            ran += 1
            save_record(path, rec)
            bar.update(1)
    finally:
        bar.close()


# --------------------------------------------------------------------------- objects and hands


def prepare_objects(n: int, points: int, seed: int) -> list:
    """``n`` procedural test-split objects (categories in turn) with (cloud, normals) of ``points`` points."""
    from hgd_jax.objects import categories, make_object, object_split, sample_surface
    cats = categories()
    per = -(-n // len(cats))
    specs = object_split("test", per)
    order = sorted(specs, key=lambda cs: (cs[1], cats.index(cs[0])))[:n]  # every category before repeats
    out = []
    for i, (c, s) in enumerate(order):
        obj = make_object(c, s)
        pc = sample_surface(obj, points, seed=[seed, i])
        out.append((f"{c}_{s}", obj, np.asarray(pc.points, np.float32), np.asarray(pc.normals, np.float32)))
    return out


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` to unit vector ``b``."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-8:  # opposite: a half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def hands_for_call(rng: np.random.Generator, clouds: np.ndarray, normals: np.ndarray, palm_normal: np.ndarray):
    """(pose (O, 48), shape (O, 10), anchor (O,) int): per object a hand whose palm faces a random
    cloud point along its normal, rolled randomly about it; random finger angles and shape."""
    from scipy.spatial.transform import Rotation
    o, n = clouds.shape[:2]
    anchor = rng.integers(0, n, o)
    pose = np.zeros((o, 48), np.float32)
    for b in range(o):
        nrm = normals[b, anchor[b]] / max(float(np.linalg.norm(normals[b, anchor[b]])), 1e-9)
        r = _align(palm_normal, -nrm)
        roll = Rotation.from_rotvec(-nrm * rng.uniform(0, 2 * np.pi)).as_matrix()
        pose[b, :3] = Rotation.from_matrix(roll @ r).as_rotvec()
    pose[:, 3:] = rng.normal(0.0, 0.15, (o, 45))
    return pose, rng.normal(0.0, 1.0, (o, 10)).astype(np.float32), anchor.astype(np.int32)


# --------------------------------------------------------------------------- stage: sample


def model_and_config(args):
    """(params, SampleConfig) of ``--model`` and ``--schedule`` (guided, prior initialisation)."""
    import jax
    from hgd_jax import api
    from hgd_jax.diffusion import langevin
    from hgd_jax.nn import score_network as model_lib
    if args.model == "tiny":
        cfg = model_lib.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16, mlp_hidden=16,
                                     vn=model_lib.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))
        rng = np.random.default_rng(args.seed)
        params = jax.tree_util.tree_map(lambda s: (0.2 * rng.normal(size=s.shape)).astype(s.dtype),
                                        api._param_template(cfg))
    else:
        from hgd_jax.train.pretrained import load_pretrained
        params, cfg, _ = load_pretrained(args.model)
    if args.schedule == "flow":
        return params, api.SampleConfig(model=cfg, schedule="flow")
    sampler = langevin.SamplerConfig() if args.schedule == "paper" else langevin.small_sampler_config()
    return params, api.SampleConfig(model=cfg, sampler=sampler)


@functools.lru_cache(maxsize=4)
def make_call_fn(config, grasps_per_object: int):
    """jit(vmap(one object)): (params, clouds (O, N, 3), normals, pose (O, 48), shape (O, 10),
    anchor (O,), keys (O, 2), knobs) -> SampleResult with (O, ...) leaves; each hand's palm
    centre is put 1 cm off its anchor point along the normal.  Cached: a resumed soak in the
    same process compiles nothing again."""
    import jax
    import jax.numpy as jnp
    from hgd_jax import api
    from hgd_jax.hand import mano as mano_lib
    fn = api.make_sample_fn(config, grasps_per_object)
    hand = api.resolve_hand(config)

    def one(params, cloud, normals, pose, shape, anchor, key, knobs):
        palm0 = mano_lib.forward(hand, mano_lib.ManoParams(pose, shape, jnp.zeros(3))).palm_centre
        trans = cloud[anchor] + 0.01 * normals[anchor] - palm0
        return fn(params, cloud, mano_lib.ManoParams(pose, shape, trans), key, knobs, hand)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, None)))


def sample_stage(args, rec, objects, t0) -> None:
    import jax
    from hgd_jax import api
    params, config = model_and_config(args)
    hand = api.resolve_hand(config)
    call = make_call_fn(config, args.grasps_per_object)
    knobs = api.default_knobs()
    palm_normal = np.asarray(hand.palm_normal, np.float64)
    clouds = np.stack([o[2] for o in objects])
    normals = np.stack([o[3] for o in objects])
    per_call = args.objects_per_call * args.grasps_per_object
    total_calls = -(-args.grasps // per_call)

    def do_call(i: int) -> dict:
        rng = np.random.default_rng([args.seed, 1, i])
        idx = (i * args.objects_per_call + np.arange(args.objects_per_call)) % len(objects)
        pose, shape, anchor = hands_for_call(rng, clouds[idx], normals[idx], palm_normal)
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), i), args.objects_per_call)
        r = jax.device_get(call(params, clouds[idx], normals[idx], pose, shape, anchor, keys, knobs))
        g, loss, finite = np.asarray(r.grasps), np.asarray(r.loss), np.asarray(r.finite)
        arrays_finite = np.all(np.isfinite(g), axis=(-2, -1)) & np.isfinite(loss)
        return {"grasps": int(g.shape[0] * g.shape[1]), "nonfinite": int((~arrays_finite).sum()),
                "flag_disagrees": int((finite != arrays_finite).sum()), "fallback": int(np.asarray(r.fallback).sum()),
                "hands": int(len(idx)), "contacts_mean": float(np.mean(np.asarray(r.num_contacts)))}

    run_calls("sample", rec, args.out, total_calls, do_call, args, t0)


# --------------------------------------------------------------------------- stage: sim


RESULT_FLOATS = ("displacement_closing", "rotation_closing", "displacement_shaking", "rotation_shaking",
                 "penetration", "opening")


def perturb(poses: np.ndarray, rng: np.random.Generator, dist: float = 0.002, angle: float = np.deg2rad(2.0)):
    """Poses moved by a random translation (|t| <= dist m) and rotation (<= angle rad) each."""
    from scipy.spatial.transform import Rotation
    p = np.array(poses, np.float64)
    axis = rng.normal(size=(len(p), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rot = Rotation.from_rotvec(axis * rng.uniform(0, angle, (len(p), 1))).as_matrix()
    p[:, :3, :3] = p[:, :3, :3] @ rot
    p[:, :3, 3] += rng.uniform(-dist, dist, (len(p), 3))
    return p


def sim_stage(args, rec, objects, t0) -> None:
    import hgd_jax.sim as sim
    from hgd_jax.data import label_shards
    from hgd_jax.sim import scenes
    cfg = label_shards.default_config(candidates_per_object=args.candidates_per_object, seed=args.seed)
    if args.sim_objects == "boxes":
        objects = [(o.name, o) for o in scenes.demo_objects(args.objects, seed=args.seed, kind="boxes")]
    else:
        objects = [(name, o) for name, o, _, _ in objects]
    cands = [label_shards.object_candidates(o, name, cfg).poses for name, o in objects]
    groups = [list(range(i, min(i + args.objects_per_call, len(objects))))
              for i in range(0, len(objects), args.objects_per_call)]
    sim_cfg = sim.default_config(chunk_size=args.sim_chunk_size)
    checkers = {}

    def check(group, idx, poses):
        if len(poses) == 0:
            return sim.GraspResult(*(np.zeros(0, np.int32 if k in ("outcome", "warnings") else np.float64)
                                     for k in sim.GraspResult._fields))
        if args.sim == "mujoco":  # one object at a time, results put back in the batch's order
            out = {k: np.zeros(len(idx), np.int32 if k in ("outcome", "warnings") else np.float64)
                   for k in sim.GraspResult._fields}
            for j in range(len(group)):
                sel = np.flatnonzero(idx == j)
                r = sim.reference_check(objects[group[j]][1], poses[sel], sim_cfg)
                for k in out:
                    out[k][sel] = getattr(r, k)
            return sim.GraspResult(**out)
        key = tuple(group)
        if key not in checkers:  # boxes share one layout; the test objects are padded to one
            objs = [objects[j][1] for j in group]
            if args.sim_objects == "test":
                labeller = label_shards.PaddedSimLabeller(sim_cfg, objects_per_call=args.objects_per_call)
                objs = labeller.checker_objects(objs)
            checkers[key] = sim.make_checker(objs, sim_cfg)
        n, c = len(poses), args.sim_chunk_size
        fill = -n % c  # whole chunks: one compiled shape
        r = checkers[key].check(np.concatenate([idx, np.repeat(idx[-1:], fill)]),
                                np.concatenate([poses, np.repeat(poses[-1:], fill, 0)]), prescreen=False)
        return sim.GraspResult(*(np.asarray(x)[:n] for x in r))

    per_call = [sum(len(cands[j]) for j in g) for g in groups]
    if not any(per_call):
        raise SystemExit("the objects have no antipodal candidates")
    total_calls, acc = 0, 0
    while acc < args.trials:  # calls cycle through the groups until the trials are reached
        acc += per_call[total_calls % len(groups)]
        total_calls += 1

    def do_call(i: int) -> dict:
        group = groups[i % len(groups)]
        rng = np.random.default_rng([args.seed, 2, i])
        idx = np.concatenate([np.full(len(cands[j]), b) for b, j in enumerate(group)]).astype(np.int64)
        poses = perturb(np.concatenate([cands[j] for j in group]), rng)
        r = check(group, idx, poses)
        out = np.asarray(r.outcome)
        unstable = out == sim.UNSTABLE
        bad = np.zeros(len(out), bool)
        for f in RESULT_FLOATS:
            bad |= ~np.isfinite(np.asarray(getattr(r, f), np.float64))
        return {"trials": int(len(out)), "objects": [objects[j][0] for j in group],
                "outcomes": {name: int((out == code).sum()) for code, name in enumerate(sim.OUTCOME_NAMES)},
                "nonfinite_unstable": int((bad & unstable).sum()), "nonfinite_other": int((bad & ~unstable).sum()),
                "bad_outcome_codes": int(((out < 0) | (out >= len(sim.OUTCOME_NAMES))).sum()),
                "mujoco_warnings": int(np.asarray(r.warnings).sum())}

    run_calls("sim", rec, args.out, total_calls, do_call, args, t0)


# --------------------------------------------------------------------------- summary


def _growth(rows: list, key: str, start: int = 1):
    vals = [r[key] for r in rows[start:] if r.get(key) is not None]  # the first call compiles
    if len(vals) < 4:
        return None
    q = max(1, len(vals) // 4)
    first, last = float(np.median(vals[:q])), float(np.median(vals[-q:]))
    return {"first_quarter_median": first, "last_quarter_median": last,
            "growth": (last - first) / first if first else None}


def first_repeat_call(rows: list) -> int | None:
    """Index of the first call whose objects all appeared in earlier calls (from there on every
    object's checker exists, so device memory may no longer grow); None before that happens."""
    seen = set()
    for i, r in enumerate(rows):
        objs = set(r.get("objects") or ())
        if i and objs and objs <= seen:
            return i
        seen |= objs
    return None


def summarize(rec: dict) -> dict:
    out = {}
    s = rec["stages"].get("sample")
    if s:
        rows = s["per_call"]
        out["sample"] = {"calls_done": s["calls_done"], "calls": s["calls"], "grasps": sum(r["grasps"] for r in rows),
                         "nonfinite": sum(r["nonfinite"] for r in rows),
                         "flag_disagrees": sum(r["flag_disagrees"] for r in rows),
                         "fallback": sum(r["fallback"] for r in rows), "hands": sum(r["hands"] for r in rows),
                         "device_bytes": _growth(rows, "device_bytes"), "host_rss": _growth(rows, "host_rss_bytes")}
    s = rec["stages"].get("sim")
    if s:
        rows = s["per_call"]
        outcomes = {}
        for r in rows:
            for k, v in r["outcomes"].items():
                outcomes[k] = outcomes.get(k, 0) + v
        out["sim"] = {"calls_done": s["calls_done"], "calls": s["calls"], "trials": sum(r["trials"] for r in rows),
                      "outcomes": outcomes, "nonfinite_unstable": sum(r["nonfinite_unstable"] for r in rows),
                      "nonfinite_other": sum(r["nonfinite_other"] for r in rows),
                      "bad_outcome_codes": sum(r["bad_outcome_codes"] for r in rows),
                      "mujoco_warnings": sum(r["mujoco_warnings"] for r in rows),
                      "device_bytes": _growth(rows, "device_bytes"), "host_rss": _growth(rows, "host_rss_bytes")}
        repeat = first_repeat_call(rows)
        if repeat is not None:  # memory once every object has been checked once
            out["sim"]["after_first_pass"] = {"from_call": repeat,
                                              "device_bytes": _growth(rows, "device_bytes", repeat),
                                              "host_rss": _growth(rows, "host_rss_bytes", repeat)}
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.monotonic()
    import jax
    stages = STAGES if args.stage == "all" else (args.stage,)
    rec = load_record(args.out, args, stages, args.overwrite)
    rec["device"] = str(jax.devices()[0].device_kind)
    rec["jax"] = jax.__version__
    needs_test_objects = "sample" in stages or args.sim_objects == "test"
    objects = prepare_objects(args.objects, args.points, args.seed) if needs_test_objects else []
    for stage in stages:
        (sample_stage if stage == "sample" else sim_stage)(args, rec, objects, t0)
        rec["summary"] = summarize(rec)
        save_record(args.out, rec)
    rec["summary"] = summarize(rec)
    save_record(args.out, rec)
    print(json.dumps(rec["summary"], indent=1), file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
