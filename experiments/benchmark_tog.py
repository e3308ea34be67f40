"""Task-oriented grasping benchmark (the paper's Tables I-III): every method on the same
test objects, the same demonstrations, the same device, one run.

    python -m experiments.benchmark_tog --small --out /tmp/tog.json --report /tmp/tog.md
    python -m experiments.benchmark_tog --params P.npz --params-mlp P_mlp.npz \
        --objects-per-category 8 --out experiments/results/benchmark_tog.json \
        --report /tmp/benchmark_tog.md --plots experiments/results/

Methods (ids for ``--methods``):
  hgd_1, hgd_100          HGDiffuser guided sampling, 1 / 100 chains (keep the lowest loss), prior init
  hgd_hand_1, hgd_hand_100 the same from the hand-derived pose (the authors' code)
  ts_100 .. ts_1000       Ours-TS: unguided sampling of N, keep the lowest constraint loss
  demograsp               rule-based conversion of the hand (no sampling)
  rta_sv, rta_mv          two-stage with a non-learned task-agnostic sampler: antipodal pairs
                          from a single-view cloud / 4 views merged, then the same filter
                          (stands in for the Contact-GraspNet based RTAGrasp / RTAGrasp-MV)
  mlp_1                   guided sampling with the MLP backbone (ablation, needs --params-mlp)

Per demonstration each method returns one grasp; it is checked in simulation (MJX, or
plain MuJoCo with ``--sim reference``) and for task compliance (:mod:`hgd_jax.metrics`).
Times are wall-clock per object of the jitted call after a warm-up (first object run
once untimed), including the demonstration -> target step.  Outputs: JSON (``--out``),
markdown tables (``--report``), plots (``--plots DIR``: success vs time, per category).

Keys: one stream from ``--seed``, split in the order of ``--methods``, so a method's row
reproduces exactly only with the same ``--methods`` list.  The spread this gives the
model-free baselines is a few points: on the test set ``--methods rta_sv`` alone gives
35.2 %, the same method sixth of seven 32.0 %, second of two 32.8 %.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.atomic import atomic_write, atomic_write_text
from hgd_jax.sim.config import add_sim_set_argument
from hgd_jax import api, metrics, se3
from hgd_jax.train import checkpoint
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.baselines.demograsp import demograsp
from hgd_jax.demos import dataset as demo_data
from hgd_jax.hand import loader as hand_loader
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.targets import demo_to_target
from hgd_jax.objects.antipodal import grasp_poses, hand_contains
from hgd_jax.objects.pointcloud import random_camera, sample_partial, sample_surface
from hgd_jax.objects.procedural import make_object

ALL_METHODS = ("hgd_1", "hgd_100", "hgd_hand_1", "hgd_hand_100", "hgdc_1", "hgdc_100",
               "ts_100", "ts_200", "ts_500", "ts_1000", "demograsp", "rta_sv", "rta_mv", "mlp_1")
SMALL_METHODS = ("hgd_1", "hgd_8", "hgd_hand_1", "hgdc_1", "ts_8", "ts_16", "demograsp", "rta_sv", "rta_mv", "mlp_1")
SMALL_CATEGORIES = ("knife", "mug", "bottle")
DEFAULT_COLLISION_GAMMA = 30.0  # 1/m, hgdc_*: picked on the val split (experiments/results/tune_collision_cpu.md)
DEFAULT_PAD_WEIGHT = 0.03  # hgdp_*: weight of L_pads, best on the val split (+1.6 points, noise: tune_pads_cpu.md)
PAPER = {  # the paper's Table I/II (success %, time s; RTX 3090)
    "demograsp": (27.85, None), "rta_sv": (59.06, None), "rta_mv": (71.47, 1.019),
    "ts_100": (71.18, 0.671), "ts_200": (75.35, 1.352), "ts_500": (78.12, 3.428), "ts_1000": (77.68, 6.793),
    "hgd_1": (81.21, 0.191), "hgd_100": (81.38, 0.716), "mlp_1": (71.35, 0.163)}
LABELS = {"demograsp": "DemoGrasp", "rta_sv": "Two-stage antipodal, 1 view (RTAGrasp stand-in)",
          "rta_mv": "Two-stage antipodal, 4 views (RTAGrasp-MV stand-in)", "mlp_1": "HGDiffuser w/o DiT (MLP), 1"}


GUIDED_DIT_FAMILIES = ("hgd", "hgd_hand", "hgdc", "hgdp")  # guided sampling with the DiT checkpoint
SAMPLER_FAMILIES = GUIDED_DIT_FAMILIES + ("ts", "mlp")  # methods run by hgd_jax.api
FAILURE_LABELS = {"success": "success", "demo_region_off_part": "demo's P_region off its part",
                  "held_pads_off_part": "held, a pad off the part", "held_approach_off": "held, approach > 45 deg",
                  "not_held_compliant": "compliant, not held", "not_held_not_compliant": "neither"}


def label(m: str) -> str:
    if m in LABELS:
        return LABELS[m]
    kind, n = m.rsplit("_", 1)
    return {"hgd": f"HGDiffuser, {n} sample(s)", "hgd_hand": f"HGDiffuser hand init, {n} sample(s)",
            "hgdc": f"HGDiffuser + collision term, {n} sample(s)",
            "hgdp": f"HGDiffuser + pad-contact term, {n} sample(s)",
            "ts": f"Ours-TS, {n} samples + filter"}[kind]


def parse_method(m: str):
    """-> (family, n): family in hgd, hgd_hand, hgdc, hgdp, ts, mlp, demograsp, rta_sv, rta_mv.

    hgdc: HGDiffuser whose guidance adds gamma * L_collision (not in the paper; see
    hgd_jax.diffusion.guidance.penetration), gamma = --collision-gamma.  hgdp: adds pad_weight * L_pads
    (not in the paper; hgd_jax.diffusion.guidance.pads_off_contacts), pad_weight = --pad-weight."""
    if m in ("demograsp", "rta_sv", "rta_mv"):
        return m, 1
    head, _, n = m.rpartition("_")
    if head not in SAMPLER_FAMILIES or not n.isdigit() or int(n) < 1:
        raise ValueError(f"unknown method {m!r}; e.g. {', '.join(ALL_METHODS)}")
    return head, int(n)


# --------------------------------------------------------------------------- parameters


def load_model(path: str | None, backbone: str, small: bool, seed: int):
    """(params, ModelConfig, source) from a parameter file, the shipped checkpoint
    (``hgd_jax.load_pretrained(backbone)``, or ``backbone + "-small"`` when ``small``), or a
    fresh untrained model."""
    if path:
        params, cfg, _ = checkpoint.load_params(path)
        return params, cfg, path
    import hgd_jax
    loader = getattr(hgd_jax, "load_pretrained", None)
    name = f"{backbone}-small" if small else backbone
    if loader is not None:
        try:
            out = loader(name)
            return out[0], out[1], f"hgd_jax.load_pretrained({name!r})"
        except Exception as e:  # noqa: BLE001 - no shipped checkpoint: fall back loudly below
            print(f"note: hgd_jax.load_pretrained({name!r}) unavailable: {e}", file=sys.stderr)
    cfg = model_lib.small_config(backbone=backbone) if small else model_lib.ModelConfig(backbone=backbone)
    bar = "!" * 78
    print(f"{bar}\n!! WARNING: no checkpoint for the {backbone} model: using an UNTRAINED model.\n"
          f"!! Numbers are meaningless; pass --params{'-mlp' if backbone == 'mlp' else ''} PATH.\n{bar}",
          file=sys.stderr)
    return model_lib.init(jax.random.PRNGKey(seed), cfg), cfg, "untrained"


# --------------------------------------------------------------------------- the antipodal baseline


def cloud_antipodal(points, normals, num: int, rng: np.random.Generator, max_width: float = 0.08,
                    min_width: float = 0.003, radius: float = 0.004, cone: float = np.deg2rad(20.0),
                    attempts: int = 4) -> np.ndarray:
    """Non-learned task-agnostic grasp candidates from a cloud with normals (object frame, m).

    For random points p (normal n) find the nearest cloud point q within `radius` of the
    line p - s n (min_width < s < max_width) whose normal is within `cone` of -n; the
    jaws close along q - p, the approach is a random direction perpendicular to it, the
    grasp centre at the pair's midpoint pushed 0..2 cm deeper.  Candidates whose open hand
    contains cloud points are dropped.  Returns (K <= num, 4, 4), possibly empty.
    """
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    out = []
    for _ in range(attempts):
        i = rng.choice(len(pts), size=min(len(pts), 2 * num), replace=False)
        p, n = pts[i], nrm[i]
        rel = pts[None] - p[:, None]  # (M, N, 3)
        s = -np.einsum("mnc,mc->mn", rel, n)
        perp = np.linalg.norm(rel + s[..., None] * n[:, None], axis=-1)
        opp = -np.einsum("nc,mc->mn", nrm, n) >= np.cos(cone)
        ok = (s > min_width) & (s < max_width) & (perp < radius) & opp
        s = np.where(ok, s, np.inf)
        j = s.argmin(1)
        has = np.isfinite(s[np.arange(len(p)), j])
        if not has.any():
            continue
        p, q = p[has], pts[j[has]]
        k = len(p)
        poses = grasp_poses(p, q, rng.uniform(0, 2 * np.pi, k), rng.uniform(0.0, 0.02, k), rng.random(k) < 0.5)
        poses = poses[~hand_contains(poses, pts)]
        out.append(poses)
        if sum(len(o) for o in out) >= num:
            break
    if not out:
        return np.zeros((0, 4, 4))
    return np.concatenate(out)[:num]


def best_by_loss(poses: np.ndarray, target, knobs) -> tuple[np.ndarray, float]:
    """Lowest constraint-loss pose among candidates (identity-free: None when empty)."""
    p = jnp.asarray(poses, jnp.float32)
    loss = np.asarray(guidance.constraint_loss(se3.pose_rot(p), se3.pose_trans(p), target, knobs))
    i = int(np.argmin(loss))
    return np.asarray(poses[i]), float(loss[i])


# --------------------------------------------------------------------------- runner


@dataclasses.dataclass
class Case:
    """One demonstration on one object, with every input the methods need."""

    obj: object
    record: demo_data.DemoRecord
    cloud: np.ndarray  # (N, 3) full surface cloud, for the learned methods and the target
    views: list  # 4 partial PointClouds
    target: object  # guidance.GraspTarget from the full cloud (for the metric: D_direct)


def make_cases(records, num_points: int, seed: int, hand_model):
    cases = []
    objs = {}
    # jitted once (the hand model closed over): eager, the hand forward dominated this loop
    to_target = jax.jit(lambda hand, cloud: demo_to_target(hand, cloud, model=hand_model))
    for r in records:
        if r.spec.object_name not in objs:
            objs[r.spec.object_name] = make_object(r.spec.category, r.spec.object_seed)
        obj = objs[r.spec.object_name]
        rng = np.random.default_rng([seed, r.spec.object_seed, len(cases)])
        cloud = sample_surface(obj, num_points, seed=rng).points
        cams = [random_camera(np.random.default_rng([seed, r.spec.object_seed, k])) for k in range(4)]
        views = [sample_partial(obj, num_points, camera=c, seed=rng) for c in cams]
        tgt = to_target(mano_lib.ManoParams(*(jnp.asarray(x) for x in r.params)), jnp.asarray(cloud))
        cases.append(Case(obj, r, cloud, views, guidance.GraspTarget(tgt.point, tgt.rot)))
    return cases


def build_methods(methods, params, cfg, params_mlp, cfg_mlp, sampler_cfg, hand_model, knobs,
                  collision_gamma: float = DEFAULT_COLLISION_GAMMA, pad_weight: float = DEFAULT_PAD_WEIGHT):
    """method id -> fn(case, key) -> (pose (4, 4) numpy, extra dict); all jitted once."""
    fns = {}
    family_knobs = {"hgdc": knobs._replace(guidance=knobs.guidance._replace(gamma=jnp.float32(collision_gamma))),
                    "hgdp": knobs._replace(guidance=knobs.guidance._replace(pad_weight=jnp.float32(pad_weight)))}
    for m in methods:
        fam, n = parse_method(m)
        if fam in SAMPLER_FAMILIES:
            p, c = (params_mlp, cfg_mlp) if fam == "mlp" else (params, cfg)
            sc = api.SampleConfig(model=c, sampler=sampler_cfg, init="hand" if fam == "hgd_hand" else "prior",
                                  guided=fam != "ts", select="best", collision=fam == "hgdc", pads=fam == "hgdp")
            f = jax.jit(api.make_sample_fn(sc, n, 1))

            def run(case, key, kn=None, f=f, p=p, base=family_knobs.get(fam, knobs)):
                # kn: Knobs override (traced, no recompile)
                r = f(p, jnp.asarray(case.cloud, jnp.float32), case.record.params_j, key,
                      base if kn is None else kn, hand_model)
                r = jax.device_get(r)  # one transfer, then numpy indexing (no per-field device ops)
                return np.asarray(r.grasps[0]), {"loss": float(r.loss[0]), "region_distance": float(r.region_distance[0]),
                                                 "angle": float(r.angle[0]), "penetration": float(r.penetration[0])}
            fns[m] = run
        elif fam == "demograsp":
            f = jax.jit(lambda cloud, mano: demograsp(cloud, mano, model=hand_model))

            def run(case, key, f=f):
                return np.asarray(f(jnp.asarray(case.cloud, jnp.float32), case.record.params_j)), {}
            fns[m] = run
        else:
            nviews = 1 if fam == "rta_sv" else 4
            tgt_fn = jax.jit(lambda cloud, mano: demo_to_target(mano, cloud, knobs.contact, model=hand_model))

            def run(case, key, nviews=nviews, tgt_fn=tgt_fn):
                pts = np.concatenate([v.points for v in case.views[:nviews]])
                nrm = np.concatenate([v.normals for v in case.views[:nviews]])
                rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
                t = tgt_fn(jnp.asarray(pts[:: nviews], jnp.float32), case.record.params_j)
                cands = cloud_antipodal(pts, nrm, 100, rng)
                if len(cands) == 0:  # nothing found: the hand-derived pose as a last resort
                    return np.asarray(api.hand_pose(guidance.GraspTarget(t.point, t.rot))), {"candidates": 0}
                g, loss = best_by_loss(cands, guidance.GraspTarget(t.point, t.rot), knobs.guidance)
                return g, {"loss": loss, "candidates": int(len(cands))}
            fns[m] = run
    return fns


def case_checker(cases, sim_cfg=None):
    """One MJX checker for the cases' distinct objects (in first-seen order), for :func:`simulate`."""
    from hgd_jax import sim as sim_lib
    names = [c.record.spec.object_name for c in cases]
    return sim_lib.make_checker([cases[names.index(u)].obj for u in dict.fromkeys(names)], sim_cfg)


def simulate(cases, poses, sim: str, sim_cfg=None, checker=None):
    """Outcome codes (M, C) for poses (M, C, 4, 4) (method x case); ``checker``: a
    :func:`case_checker` of these cases to reuse (MJX only; built when None)."""
    from hgd_jax import sim as sim_lib
    names = [c.record.spec.object_name for c in cases]
    uniq = list(dict.fromkeys(names))
    M, C = poses.shape[:2]
    out = np.zeros((M, C), np.int64)
    if sim == "mjx":
        checker = checker or case_checker(cases, sim_cfg)
        idx = np.tile(np.array([uniq.index(n) for n in names]), M)
        res = checker.check(idx, poses.reshape(-1, 4, 4))
        return np.asarray(res.outcome).reshape(M, C)
    for u in uniq:
        cols = [i for i, n in enumerate(names) if n == u]
        res = sim_lib.reference_check(cases[cols[0]].obj, poses[:, cols].reshape(-1, 4, 4), sim_cfg)
        out[:, cols] = np.asarray(res.outcome).reshape(M, len(cols))
    return out


def knobs_from_args(args) -> api.Knobs:
    """Runtime knobs: library defaults, with --guidance-scale / --beta and every --knob NAME=VALUE."""
    over = {k: float(v) for k, v in (("guidance_scale", getattr(args, "guidance_scale", None)),
                                     ("beta", getattr(args, "beta", None))) if v is not None}
    for kv in getattr(args, "knob", None) or ():
        name, sep, value = kv.partition("=")
        try:
            over[name] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise SystemExit(f"--knob wants NAME=NUMBER (a field of hgd_jax.api.default_knobs), got {kv!r}")
    try:
        return api.default_knobs(**over)
    except ValueError as e:
        raise SystemExit(f"--knob: {e}")


def knobs_dict(knobs) -> dict:
    return {g: {k: float(v) for k, v in part._asdict().items()} for g, part in zip(knobs._fields, knobs)}


def sampler_config(name: str) -> sampler_lib.SamplerConfig:
    if name == "paper":
        return sampler_lib.SamplerConfig()
    if name == "small":
        return sampler_lib.small_sampler_config()
    return sampler_lib.SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2)


def demo_set_meta(demo_dir: str) -> dict:
    """The record of a demo set that result files carry: its dir and manifest identity."""
    manifest = demo_data.read_manifest(demo_dir)
    return {"dir": demo_dir, **{k: v for k, v in manifest.items()
                                if k in ("version", "digest", "seed", "num_demos", "split")}}


def load_cases(demo_dir: str, split: str, per_cat: int, demo_seed: int, cats, tasks, hand_model, num_points: int,
               seed: int, max_demos=None, progress: bool = True):
    """(cases, seconds for the demo set) for the demo set at demo_dir (written if missing)."""
    t0 = time.perf_counter()
    records = demo_data.load_or_write(demo_dir, split, per_cat, demo_seed, cats, tasks, model=hand_model,
                                      progress=progress)
    if max_demos:
        records = records[:max_demos]
    t_demos = time.perf_counter() - t0
    cases = make_cases(records, num_points, seed, hand_model)
    for c in cases:
        c.record = _WithJax(c.record)
    return cases, t_demos


def run_method(fn, cases, key, **kw):
    """One method on every case: warm-up (compile, untimed) then one call per case.
    -> (poses (C, 4, 4), times (C,), extras, key after the splits)."""
    key, kw_key = jax.random.split(key)
    fn(cases[0], kw_key, **kw)  # warm-up (compile), untimed
    poses = np.zeros((len(cases), 4, 4))
    times = np.zeros(len(cases))
    extras = [None] * len(cases)
    for ci, case in enumerate(cases):
        key, k = jax.random.split(key)
        t1 = time.perf_counter()
        g, extra = fn(case, k, **kw)
        times[ci] = time.perf_counter() - t1
        poses[ci], extras[ci] = g, extra
    return poses, times, extras, key


def evaluate(cases, poses, sim: str, checker=None, sim_cfg=None):
    """Simulation outcome and task compliance of poses (M, C, 4, 4) (``sim_cfg``: the check's
    SimConfig, default when None; an MJX ``checker`` brings its own).
    -> (outcome, compliant, pads_on_part, approach_ok, region_ok, pad_parts), (M, C) each but
    pad_parts (M, C, 2) part labels ('-': none); seconds of simulation.  region_ok is the
    authors' looser criterion (:func:`hgd_jax.metrics.region_criterion`)."""
    t2 = time.perf_counter()
    outcome = simulate(cases, poses, sim, sim_cfg, checker=checker)
    t_sim = time.perf_counter() - t2
    M = poses.shape[0]
    comp = np.zeros((M, len(cases)), bool)
    pads_ok = np.zeros_like(comp)
    appr_ok = np.zeros_like(comp)
    region_ok = np.zeros_like(comp)
    pad_parts = np.full((M, len(cases), 2), "-", object)
    for ci, case in enumerate(cases):
        rot = np.asarray(case.target.rot)
        c = metrics.task_compliance(case.obj, poses[:, ci], case.record.part, rot)
        comp[:, ci], pads_ok[:, ci], appr_ok[:, ci] = c.compliant, c.pads_on_part, c.approach_ok
        region_ok[:, ci] = metrics.region_criterion(poses[:, ci], np.asarray(case.target.point), rot)
        names = np.array(list(case.obj.parts) + ["-"], object)
        pad_parts[:, ci] = names[c.pad_parts]  # -1 -> "-"
    return outcome, comp, pads_ok, appr_ok, region_ok, pad_parts, t_sim


def failure_breakdown(held, pads_ok, appr_ok, region_on_part) -> dict:
    """Counts of why grasps (1-d rows) are not task-oriented successes, one reason each, in
    this order: the demo's own P_region is off its part (the generator's flag), held but
    the pads off the part, held but the approach off, not held though compliant, neither."""
    held, pads_ok, appr_ok = (np.asarray(x, bool) for x in (held, pads_ok, appr_ok))
    bad_demo = ~np.asarray(region_on_part, bool)
    ok = held & pads_ok & appr_ok
    rest = ~ok & ~bad_demo
    comp = pads_ok & appr_ok
    return {"success": int(ok.sum()), "demo_region_off_part": int((~ok & bad_demo).sum()),
            "held_pads_off_part": int((rest & held & ~pads_ok).sum()),
            "held_approach_off": int((rest & held & pads_ok & ~appr_ok).sum()),
            "not_held_compliant": int((rest & ~held & comp).sum()),
            "not_held_not_compliant": int((rest & ~held & ~comp).sum())}


def summarize_method(m: str, cases, outcome, comp, pads_ok, appr_ok, times, extras, region_ok=None,
                     pad_parts=None, poses=None) -> dict:
    """The result entry of one method (1-d rows over the cases; pad_parts (C, 2), poses (C, 4, 4))."""
    from hgd_jax.sim import OUTCOME_NAMES, SUCCESS
    cats_of = [c.record.spec.category for c in cases]
    s = metrics.summarize(outcome == SUCCESS, comp, cats_of)
    on_part = [bool(c.record.meta.get("region_on_part", True)) for c in cases]
    per_case = [{"demo_region_on_part": on_part[ci],
                 **({} if region_ok is None else {"region_ok": bool(region_ok[ci])}),
                 **({} if pad_parts is None else {"pad_parts": [str(x) for x in pad_parts[ci]]}),
                 **({} if poses is None else {"pose": [round(float(x), 9) for x in np.asarray(poses[ci])[:3].ravel()]})}
                for ci in range(len(cases))]
    authors = None if region_ok is None else np.asarray(region_ok, bool)
    return {
        "label": label(m), **{k: s[k] for k in ("n", "sim", "compliant", "success")},
        "success_authors": None if authors is None else 100.0 * float(((outcome == SUCCESS) & authors).mean()),
        "region_ok": None if authors is None else 100.0 * float(authors.mean()),
        "failures": failure_breakdown(outcome == SUCCESS, pads_ok, appr_ok, on_part),
        "pads_on_part": 100.0 * float(pads_ok.mean()), "approach_ok": 100.0 * float(appr_ok.mean()),
        "time_mean": float(times.mean()), "time_median": float(np.median(times)),
        "outcomes": {OUTCOME_NAMES[k]: int((outcome == k).sum()) for k in range(len(OUTCOME_NAMES))},
        "per_category": {k: v["success"] for k, v in s["per_group"].items()},
        "per_category_detail": s["per_group"],
        "cases": [{"object": c.record.spec.object_name, "task": c.record.spec.task, "part": c.record.part,
                   "outcome": int(outcome[ci]), "compliant": bool(comp[ci]),
                   "time": float(times[ci]), **(extras[ci] or {}), **per_case[ci]} for ci, c in enumerate(cases)]}


def phase(msg: str) -> None:
    """One progress line on stderr (also under --quiet, so a bounded GPU call's log shows how far it got)."""
    print(f"[benchmark_tog] {msg}", file=sys.stderr, flush=True)


def check_config(overrides, sim: str):
    """The grasp check's SimConfig: the default with ``overrides`` (a dict of its fields); an
    MJX check on a CPU backend whose jaxlib can deadlock on large chunks runs
    ``hgd_jax.sim.cpu_deadlock.CPU_SAFE_CHUNK`` grasps per call unless ``chunk_size`` is given."""
    from hgd_jax import sim as sim_lib
    from hgd_jax.sim import cpu_deadlock
    over = cpu_deadlock.with_safe_chunk(overrides) if sim == "mjx" else dict(overrides or {})
    return sim_lib.default_config(**over)


def sim_config(args):
    """The grasp check's SimConfig for a parsed command line (``--sim-set``, ``--sim``)."""
    return check_config(getattr(args, "sim_set", None) or [], args.sim)


def run_benchmark(args, sink=lambda res: None) -> dict:
    """Every method on every case; each method is sampled, simulated and summarised before
    the next, and ``sink(res)`` gets the result so far after each (a cut run keeps its rows)."""
    small = args.small
    methods = tuple(args.methods.split(",")) if args.methods else (SMALL_METHODS if small else ALL_METHODS)
    for m in methods:
        parse_method(m)
    cats = tuple(args.categories.split(",")) if args.categories else (SMALL_CATEGORIES if small else None)
    tasks = tuple(args.tasks.split(",")) if args.tasks else (("use", "handover") if small else None)
    per_cat = args.objects_per_category or 1
    hand_model = builtin_hand() if args.mano is None else hand_loader.hand_model(args.mano)
    demo_dir = args.demos or os.path.join(tempfile.gettempdir(), f"hgd_demos_{'small' if small else 'full'}_"
                                          f"{per_cat}_{args.demo_seed}")
    t0 = time.perf_counter()
    cases, t_demos = load_cases(demo_dir, "test", per_cat, args.demo_seed, cats, tasks, hand_model,
                                args.num_points, args.seed, args.max_demos, progress=not args.quiet)
    t_cases = time.perf_counter() - t0
    phase(f"{len(cases)} cases ready ({t_demos:.1f} s demo set, {t_cases - t_demos:.1f} s objects and clouds)")
    demo_meta = demo_set_meta(demo_dir)  # now: the set read, whatever happens to the folder later
    params, cfg, src = load_model(args.params, "dit", small, args.seed)
    need_mlp = any(parse_method(m)[0] == "mlp" for m in methods)
    params_mlp, cfg_mlp, src_mlp = load_model(args.params_mlp, "mlp", small, args.seed + 1) if need_mlp else \
        (None, None, None)
    sampler_cfg = sampler_config(args.sampler)
    knobs = knobs_from_args(args)
    fns = build_methods(methods, params, cfg, params_mlp, cfg_mlp, sampler_cfg, hand_model, knobs,
                        args.collision_gamma, args.pad_weight)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    sim_cfg = sim_config(args)
    checker = case_checker(cases, sim_cfg) if args.sim == "mjx" else None
    t_checker = time.perf_counter() - t0
    if checker is not None:
        phase(f"MJX checker for {len(checker.objects)} objects built in {t_checker:.1f} s")
    cats_of = [c.record.spec.category for c in cases]
    res = {"meta": {"small": small, "device": str(jax.devices()[0]), "card": jax.devices()[0].device_kind,
                    "backend": jax.default_backend(),
                    "jax": jax.__version__, "params": src, "params_mlp": src_mlp, "model": cfg.to_dict(),
                    "sampler": dataclasses.asdict(sampler_cfg), "knobs": knobs_dict(knobs), "sim": args.sim,
                    "sim_config": dataclasses.asdict(sim_cfg),
                    "num_points": args.num_points, "mano": args.mano,
                    "demo_set": demo_meta,
                    "num_cases": len(cases), "categories": sorted(set(cats_of)),
                    "tasks": sorted({c.record.spec.task for c in cases}), "seed": args.seed,
                    "methods_planned": list(methods),
                    "seconds": {"demos": t_demos, "cases": t_cases, "checker_build": t_checker, "sim": 0.0}},
           "paper": {k: {"success": v[0], "time": v[1]} for k, v in PAPER.items()},
           "methods": {}}
    from tqdm import tqdm
    for m in tqdm(methods, desc="methods", disable=args.quiet):
        t0 = time.perf_counter()
        poses, times, extras, key = run_method(fns[m], cases, key)
        wall = time.perf_counter() - t0
        outcome, comp, pads_ok, appr_ok, region_ok, pad_parts, t_sim = evaluate(cases, poses[None], args.sim,
                                                                                 checker, sim_cfg)
        res["meta"]["seconds"]["sim"] += t_sim
        res["methods"][m] = summarize_method(m, cases, outcome[0], comp[0], pads_ok[0], appr_ok[0], times, extras,
                                             region_ok[0], pad_parts[0], poses)
        warmup = wall - float(times.sum())  # the untimed first call (compile): wall time less the timed calls
        res["methods"][m]["seconds"] = {"sampling": wall, "warmup": warmup, "sim": t_sim}
        phase(f"{m}: sampled in {wall:.1f} s ({warmup:.1f} s warm-up), simulated in {t_sim:.1f} s, "
              f"success {res['methods'][m]['success']:.1f} %")
        sink(res)
    return res


class _WithJax:
    """A DemoRecord with its hand as jnp arrays (``params_j``) for the jitted methods."""

    def __init__(self, r):
        self._r = r
        self.params_j = mano_lib.ManoParams(*(jnp.asarray(x, jnp.float32) for x in r.params))

    def __getattr__(self, k):
        return getattr(self._r, k)


# --------------------------------------------------------------------------- outputs


def _f(x, nd=1):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def report_markdown(res: dict) -> str:
    meth = res["methods"]
    meta = res["meta"]
    out = [f"### Task-oriented grasping ({meta['num_cases']} demonstrations, {len(meta['categories'])} categories, "
           f"{meta['backend']}: {meta.get('card', meta['device'])})", "",
           f"Checkpoint: `{meta['params']}`" + (f", MLP: `{meta['params_mlp']}`" if meta.get("params_mlp") else "")
           + f"; sim: {meta['sim']}; sampler {meta['sampler']['num_levels']} x {meta['sampler']['steps_per_level']}"
           f" + {meta['sampler']['refine_steps']}; demo set v{meta['demo_set'].get('version')} "
           f"`{str(meta['demo_set'].get('digest', ''))[:12]}`.", "",
           "| method | success % | sim % | compliant % | success, authors' criterion % | time / object (s) "
           "| paper success % | paper time (s) |",
           "|---|---|---|---|---|---|---|---|"]
    for m, r in meth.items():
        p = res["paper"].get(m, {})
        out.append(f"| {r['label']} | {_f(r['success'])} | {_f(r['sim'])} | {_f(r['compliant'])} | "
                   f"{_f(r.get('success_authors'))} | "
                   f"{_f(r['time_mean'], 3)} | {_f(p.get('success'), 2)} | {_f(p.get('time'), 3)} |")
    counts = sorted({parse_method(m)[1] for m in meth if parse_method(m)[0] in ("ts", "hgd")})
    if counts:
        out += ["", "| samples | Ours-TS success % | Ours-TS time (s) | HGDiffuser success % | HGDiffuser time (s) |",
                "|---|---|---|---|---|"]
        for n in counts:
            ts, hg = meth.get(f"ts_{n}"), meth.get(f"hgd_{n}")
            out.append(f"| {n} | {_f(ts and ts['success'])} | {_f(ts and ts['time_mean'], 3)} | "
                       f"{_f(hg and hg['success'])} | {_f(hg and hg['time_mean'], 3)} |")
    if all("failures" in r for r in meth.values()):
        keys = list(next(iter(meth.values()))["failures"])
        out += ["", "| why not a success (count of demos) | " + " | ".join(meth) + " |", "|---" * (len(meth) + 1) + "|"]
        out += [f"| {FAILURE_LABELS.get(k, k)} | " + " | ".join(str(meth[m]["failures"][k]) for m in meth) + " |"
                for k in keys]
    cats = meta["categories"]
    out += ["", "| category | " + " | ".join(meth) + " |", "|---" * (len(meth) + 1) + "|"]
    for c in cats:
        out.append(f"| {c} | " + " | ".join(_f(meth[m]["per_category"].get(c)) for m in meth) + " |")
    out += ["", "success = simulated success AND task-compliant (both pads on the demonstrated part, approach "
            "within 45 deg of the demonstrated wrist approach); authors' criterion = simulated success AND grasp "
            "centre within 5 cm of P_region AND approach within 45 deg (the authors' evaluation, no part labels, "
            "what the paper's numbers used); time per object, jitted, after warm-up."]
    return "\n".join(out) + "\n"


def write_plots(res: dict, outdir: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(outdir, exist_ok=True)
    meth = res["methods"]
    paths = []
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for m, r in meth.items():
        ax.scatter(max(r["time_mean"], 1e-4), r["success"], s=30)
        ax.annotate(m, (max(r["time_mean"], 1e-4), r["success"]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("time per object [s]")
    ax.set_ylabel("task-oriented success [%]")
    ax.set_title(f"success vs time ({res['meta']['backend']})")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, os.path.join(outdir, "tog_success_vs_time.png")))
    cats = res["meta"]["categories"]
    fig, ax = plt.subplots(figsize=(max(6, 0.5 * len(cats) * max(1, len(meth)) / 3), 4))
    w = 0.8 / max(1, len(meth))
    for k, (m, r) in enumerate(meth.items()):
        vals = [r["per_category"].get(c, np.nan) for c in cats]
        ax.bar(np.arange(len(cats)) + k * w, vals, w, label=m)
    ax.set_xticks(np.arange(len(cats)) + 0.4 - w / 2)
    ax.set_xticklabels(cats, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("success [%]")
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    paths.append(_save(fig, os.path.join(outdir, "tog_per_category.png")))
    return paths


def _save(fig, path):
    import matplotlib.pyplot as plt
    try:
        return atomic_write(path, lambda f: fig.savefig(f, dpi=110, format="png"))
    finally:
        plt.close(fig)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Task-oriented grasping benchmark (HGDiffuser and baselines).")
    ap.add_argument("--small", action="store_true", help="CPU smoke mode: 3 categories, small model/sampler")
    ap.add_argument("--params", default=None, help="DiT checkpoint (.npz); default load_pretrained / untrained")
    ap.add_argument("--params-mlp", default=None, help="MLP-backbone checkpoint for mlp_* methods")
    ap.add_argument("--objects-per-category", type=int, default=None, help="test objects per category (default 1)")
    ap.add_argument("--categories", default=None, help="comma-separated (default: all; --small: knife,mug,bottle)")
    ap.add_argument("--tasks", default=None, help="comma-separated (default: all four; --small: use,handover)")
    ap.add_argument("--methods", default=None, help=f"comma-separated (default: {','.join(ALL_METHODS)})")
    ap.add_argument("--max-demos", type=int, default=None, help="use only the first N demonstrations")
    ap.add_argument("--demos", default=None, help="demo-set directory (written if missing)")
    ap.add_argument("--demo-seed", type=int, default=0)
    ap.add_argument("--mano", default=None, help="MANO_RIGHT.pkl for demos and targets (default built-in hand)")
    ap.add_argument("--sampler", choices=("paper", "small", "tiny"), default=None,
                    help="Langevin schedule (default paper; --small: tiny)")
    ap.add_argument("--sim", choices=("mjx", "reference"), default=None,
                    help="grasp check: MJX batched (default) or plain MuJoCo (--small default)")
    add_sim_set_argument(ap)
    ap.add_argument("--guidance-scale", type=float, default=None,
                    help="guidance scale alpha (default: hgd_jax.diffusion.langevin.default_knobs, 20)")
    ap.add_argument("--beta", type=float, default=None,
                    help="weight of L_region [1/m] (default: hgd_jax.diffusion.guidance.default_knobs, 10)")
    ap.add_argument("--collision-gamma", type=float, default=DEFAULT_COLLISION_GAMMA,
                    help="gamma [1/m] of the hgdc_* methods' collision term (chosen on the validation split)")
    ap.add_argument("--pad-weight", type=float, default=DEFAULT_PAD_WEIGHT,
                    help="weight of the hgdp_* methods' pad-contact term (hgd_jax.diffusion.guidance.pads_off_contacts)")
    ap.add_argument("--knob", action="append", default=[], metavar="NAME=VALUE",
                    help="any runtime knob of hgd_jax.api.default_knobs, e.g. approach_only=1 (repeatable)")
    ap.add_argument("--num-points", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmark_tog.json")
    ap.add_argument("--report", default=None, help="markdown report path")
    ap.add_argument("--plots", default=None, help="directory for the PNG plots")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    if args.sampler is None:
        args.sampler = "tiny" if args.small else "paper"
    if args.sim is None:
        args.sim = "reference" if args.small else "mjx"
    def save(res):  # after every method: a run cut short keeps the methods it finished
        atomic_write_text(args.out, json.dumps(res, indent=1, sort_keys=False))
        if args.report:
            atomic_write_text(args.report, report_markdown(res))

    res = run_benchmark(args, save)  # saved after its last method too
    md = report_markdown(res)
    if args.plots:
        res_paths = write_plots(res, args.plots)
        print("plots:", ", ".join(res_paths))
    if not args.quiet:
        print(md)
    return res


if __name__ == "__main__":
    main()
