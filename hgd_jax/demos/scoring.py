"""Scoring grasps on benchmark cases: simulated outcome and task compliance per case.

A grasp (4, 4, gripper -> object frame, metres) for a :class:`hgd_jax.demos.cases.Case` is
checked in simulation (MJX batched, or plain MuJoCo with ``sim="reference"``) and for task
compliance with the demonstration (:func:`hgd_jax.metrics.task_compliance`: both pads on
the demonstrated part, approach within 45 deg of the demonstrated one).  A task-oriented
success is both.  Poses come as (M, C, 4, 4): M methods (or samples) x C cases.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from hgd_jax import metrics


class Evaluation(NamedTuple):
    """Scores of poses (M, C, 4, 4): outcome (M, C) int outcome codes of the simulator;
    compliant, pads_on_part, approach_ok, region_ok (M, C) bool (region_ok: the authors'
    looser criterion, :func:`hgd_jax.metrics.region_criterion`); pad_parts (M, C, 2) part
    names under the pads ('-': none); seconds of simulation."""

    outcome: np.ndarray
    compliant: np.ndarray
    pads_on_part: np.ndarray
    approach_ok: np.ndarray
    region_ok: np.ndarray
    pad_parts: np.ndarray
    seconds: float


def check_config(overrides, sim: str):
    """The grasp check's SimConfig: the default with ``overrides`` (a dict of its fields); an
    MJX check on a CPU backend whose jaxlib can deadlock on large chunks runs
    ``hgd_jax.sim.cpu_deadlock.CPU_SAFE_CHUNK`` grasps per call unless ``chunk_size`` is given."""
    from hgd_jax import sim as sim_lib
    from hgd_jax.sim import cpu_deadlock
    over = cpu_deadlock.with_safe_chunk(overrides) if sim == "mjx" else dict(overrides or {})
    return sim_lib.default_config(**over)


def _object_names(cases) -> tuple[list[str], list[str]]:
    names = [c.record.spec.object_name for c in cases]
    return names, list(dict.fromkeys(names))


def case_checker(cases, sim_cfg=None):
    """One MJX checker for the cases' distinct objects (in first-seen order), for :func:`simulate`."""
    from hgd_jax import sim as sim_lib
    names, uniq = _object_names(cases)
    return sim_lib.make_checker([cases[names.index(u)].obj for u in uniq], sim_cfg)


def simulate(cases, poses, sim: str, sim_cfg=None, checker=None) -> np.ndarray:
    """Outcome codes (M, C) for poses (M, C, 4, 4) (method x case); ``checker``: a
    :func:`case_checker` of these cases to reuse (MJX only; built when None)."""
    from hgd_jax import sim as sim_lib
    names, uniq = _object_names(cases)
    M, C = poses.shape[:2]
    if sim == "mjx":
        checker = checker or case_checker(cases, sim_cfg)
        idx = np.tile(np.array([uniq.index(n) for n in names]), M)
        res = checker.check(idx, poses.reshape(-1, 4, 4))
        return np.asarray(res.outcome).reshape(M, C)
    out = np.zeros((M, C), np.int64)
    for u in uniq:
        cols = [i for i, n in enumerate(names) if n == u]
        res = sim_lib.reference_check(cases[cols[0]].obj, poses[:, cols].reshape(-1, 4, 4), sim_cfg)
        out[:, cols] = np.asarray(res.outcome).reshape(M, len(cols))
    return out


def evaluate(cases, poses, sim: str, checker=None, sim_cfg=None) -> Evaluation:
    """Simulation outcome and task compliance of poses (M, C, 4, 4) (``sim_cfg``: the check's
    SimConfig, default when None; an MJX ``checker`` brings its own)."""
    t0 = time.perf_counter()
    outcome = simulate(cases, poses, sim, sim_cfg, checker=checker)
    t_sim = time.perf_counter() - t0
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
    return Evaluation(outcome, comp, pads_ok, appr_ok, region_ok, pad_parts, t_sim)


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


def summarize_method(label: str, cases, outcome, comp, pads_ok, appr_ok, times, extras, region_ok=None,
                     pad_parts=None, poses=None) -> dict:
    """The result entry of one method called `label` (1-d rows over the cases; times (C,) s;
    extras: per-case dicts of the method's own numbers or None; pad_parts (C, 2); poses
    (C, 4, 4), stored as their top three rows rounded to 1e-9)."""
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
        "label": label, **{k: s[k] for k in ("n", "sim", "compliant", "success")},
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
