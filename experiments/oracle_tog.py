"""How many demonstrations of a demo set can a Franka hand satisfy at all? (an upper bound)

    python -m experiments.oracle_tog --demos data_cache/demos_val_1 --split val \
        --out experiments/results/oracle_tog_val.json

No learned model: for every object, antipodal candidates on its true surface
(:func:`hgd_jax.objects.antipodal.sample_antipodal`, collision-free by construction);
for every demonstration, the candidates that are task-compliant by the benchmark's own
metric (both pads on the demonstrated part, approach within 45 deg of the demonstrated
one: :func:`hgd_jax.metrics.task_compliance`); up to ``--sim-per-demo`` of them checked in
simulation.  A demonstration is *feasible* when one of them holds.  The share of feasible
demonstrations bounds every method's task-oriented success on that demo set from above
(up to the candidates' coverage: more candidates can only raise it).

Outputs a JSON (``--out``) and a markdown table (``--report``, default ``--out`` with
``.md``): feasible share overall, per category and per task, and where infeasible
demonstrations fail (no compliant candidate vs none that holds).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

import numpy as np

from experiments import cli
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib, scoring
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.metrics import task_compliance
from hgd_jax.objects.antipodal import sample_antipodal
from hgd_jax.sim.config import config_record as sim_config_record


def oracle(cases, num_candidates: int, sim_per_demo: int, sim: str, seed: int, progress: bool = True,
           sim_cfg=None) -> list[dict]:
    """One row per case: candidates, compliant candidates, simulated, held (and feasible)."""
    from tqdm import tqdm
    from hgd_jax import sim as sim_lib
    rows = []
    cand_of = {}
    for ci, case in enumerate(tqdm(cases, desc="demos", disable=not progress)):
        name = case.record.spec.object_name
        if name not in cand_of:
            cand_of[name] = sample_antipodal(case.obj, num_candidates, seed=[seed, case.record.spec.object_seed]).poses
        poses = cand_of[name]
        comp = task_compliance(case.obj, poses, case.record.part, np.asarray(case.target.rot)).compliant \
            if len(poses) else np.zeros(0, bool)
        ok = np.flatnonzero(comp)
        rng = np.random.default_rng([seed, ci])
        pick = rng.permutation(ok)[:sim_per_demo]
        held = 0
        if len(pick):
            if sim == "mjx":
                res = sim_lib.check_grasps(case.obj, poses[pick], sim_cfg)
            else:
                res = sim_lib.reference_check(case.obj, poses[pick], sim_cfg)
            held = int((np.asarray(res.outcome) == sim_lib.SUCCESS).sum())
        rows.append({"object": name, "category": case.record.spec.category, "task": case.record.spec.task,
                     "part": case.record.part, "candidates": int(len(poses)), "compliant": int(len(ok)),
                     "simulated": int(len(pick)), "held": held, "feasible": held > 0})
    return rows


def summarize(rows: list[dict]) -> dict:
    def share(rs):
        return {"n": len(rs), "feasible": 100.0 * sum(r["feasible"] for r in rs) / max(len(rs), 1),
                "no_compliant_candidate": 100.0 * sum(r["compliant"] == 0 for r in rs) / max(len(rs), 1),
                "compliant_none_held": 100.0 * sum(r["compliant"] > 0 and not r["feasible"] for r in rs)
                / max(len(rs), 1)}
    by = collections.defaultdict(lambda: collections.defaultdict(list))
    for r in rows:
        by["category"][r["category"]].append(r)
        by["task"][r["task"]].append(r)
        by["part"][r["part"]].append(r)
    return {"all": share(rows), **{g: {k: share(v) for k, v in sorted(d.items())} for g, d in by.items()}}


def report_markdown(res: dict) -> str:
    m, s = res["meta"], res["summary"]
    out = [f"### Feasibility of the {m['split']} demo set for a Franka hand (oracle, no learned model)", "",
           f"Demo set `{m['demo_set']['dir']}` v{m['demo_set'].get('version')} "
           f"`{str(m['demo_set'].get('digest', ''))[:12]}`, {s['all']['n']} demonstrations; up to "
           f"{m['num_candidates']} antipodal candidates per object on the true surface, up to "
           f"{m['sim_per_demo']} compliant ones per demonstration simulated ({m['sim']}); {m['seconds']:.0f} s, "
           f"{m['backend']}.", "",
           f"**Feasible: {s['all']['feasible']:.1f} %** (no compliant candidate: "
           f"{s['all']['no_compliant_candidate']:.1f} %; compliant candidates but none held: "
           f"{s['all']['compliant_none_held']:.1f} %).", "",
           "| task | n | feasible % | no compliant candidate % | none held % |", "|---|---|---|---|---|"]
    for k, v in s["task"].items():
        out.append(f"| {k} | {v['n']} | {v['feasible']:.1f} | {v['no_compliant_candidate']:.1f} | "
                   f"{v['compliant_none_held']:.1f} |")
    out += ["", "| category | n | feasible % | infeasible demonstrations (task: part, compliant candidates) |",
            "|---|---|---|---|"]
    for k, v in s["category"].items():
        bad = [f"{r['task']}: {r['part']} ({r['compliant']})" for r in res["rows"]
               if r["category"] == k and not r["feasible"]]
        out.append(f"| {k} | {v['n']} | {v['feasible']:.1f} | {', '.join(bad) or '-'} |")
    return "\n".join(out) + "\n"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Upper bound on task-oriented success: feasible demonstrations.")
    cli.add_demo_set_arguments(ap, "data_cache/demos_val_1")
    ap.add_argument("--split", choices=("train", "val", "test"), default="val")
    ap.add_argument("--num-candidates", type=int, default=2000, help="antipodal candidates per object")
    ap.add_argument("--sim-per-demo", type=int, default=16, help="compliant candidates simulated per demonstration")
    cli.add_sim_argument(ap, "reference")
    cli.add_sim_set_argument(ap, "the JSON")
    cli.add_cloud_and_seed_arguments(ap)
    cli.add_output_arguments(ap, "experiments/results/oracle_tog_val.json")
    return ap


def main(argv=None) -> dict:
    import jax
    args = parser().parse_args(argv)
    sim_cfg = scoring.check_config(args.sim_set, args.sim)
    report = args.report or os.path.splitext(args.out)[0] + ".md"
    cases, _ = cases_lib.load_cases(args.demos, args.split, args.objects_per_category, args.demo_seed, None, None,
                                    builtin_hand(), args.num_points, args.seed, args.max_demos,
                                    progress=not args.quiet)
    t0 = time.perf_counter()
    rows = oracle(cases, args.num_candidates, args.sim_per_demo, args.sim, args.seed, progress=not args.quiet,
                  sim_cfg=sim_cfg)
    meta = {"split": args.split, "sim": args.sim, "sim_config": sim_config_record(sim_cfg), "num_candidates": args.num_candidates,
            "sim_per_demo": args.sim_per_demo, "seed": args.seed, "backend": jax.default_backend(),
            "seconds": time.perf_counter() - t0, "argv": sys.argv[1:] if argv is None else list(argv),
            "demo_set": cases_lib.demo_set_meta(args.demos)}
    res = {"meta": meta, "summary": summarize(rows), "rows": rows}
    atomic_write_text(args.out, json.dumps(res, indent=1))
    atomic_write_text(report, report_markdown(res))
    if not args.quiet:
        print(report_markdown(res))
    return res


if __name__ == "__main__":
    main()
