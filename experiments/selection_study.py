"""How much could picking the right one of N guided samples gain? (VALIDATION split)

    python -m experiments.selection_study --demos data_cache/demos_val_1 --num-grasps 16 \
        --out experiments/results/selection_study.json

For every validation demonstration, HGDiffuser draws N guided chains (one sampler call, the
same guidance as ``hgd_N``); *every* chain's grasp is checked in simulation and for task
compliance as the benchmark scores them (:mod:`hgd_jax.demos.scoring`).  Then selection rules are
scored on the same grasps:

- ``first``: chain 0, what HGDiffuser-1 returns (same distribution, not the same key);
- ``lowest loss``: the lowest guidance loss, what ``hgd_N`` returns;
- ``lowest loss, clear``: the lowest loss among the grasps whose open hand does not
  penetrate the cloud by more than ``--clear-mm`` (``hgd_jax.diffusion.guidance.penetration``, no
  simulation; the lowest loss when none is clear);
- ``any`` (oracle): a success among the N if there is one -- the ceiling of any rule.

The rules see only what a user has at run time (loss, penetration), except the oracle.
Writes JSON (``--out``) and a markdown table (``--report``, default: --out with .md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from hgd_jax import api
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib
from hgd_jax.demos import scoring
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.sim import OUTCOME_NAMES, SUCCESS
from hgd_jax.sim.config import config_record as sim_config_record

SPLIT = "val"


def choose(loss: np.ndarray, pen: np.ndarray, clear: float) -> dict[str, np.ndarray]:
    """Rule -> chosen sample index per case, from loss and penetration (N, C) (chain order)."""
    order = np.argsort(loss, axis=0, kind="stable")  # (N, C) lowest loss first
    lowest = order[0]
    is_clear = np.take_along_axis(pen, order, 0) <= clear  # (N, C) in loss order
    first_clear = np.where(is_clear.any(0), np.take_along_axis(order, is_clear.argmax(0)[None], 0)[0], lowest)
    return {"first": np.zeros(loss.shape[1], int), "lowest loss": lowest, "lowest loss, clear": first_clear}


def score(rules: dict, outcome: np.ndarray, comp: np.ndarray) -> dict[str, dict]:
    """Success / sim / compliant % of each rule's picks, plus the oracle (any success)."""
    cols = np.arange(outcome.shape[1])
    held, ok = outcome == SUCCESS, (outcome == SUCCESS) & comp
    out = {}
    for name, idx in rules.items():
        out[name] = {"success": 100.0 * float(ok[idx, cols].mean()), "sim": 100.0 * float(held[idx, cols].mean()),
                     "compliant": 100.0 * float(comp[idx, cols].mean()),
                     "collision": 100.0 * float((outcome[idx, cols] == OUTCOME_NAMES.index("collision")).mean())}
    out["any (oracle)"] = {"success": 100.0 * float(ok.any(0).mean()), "sim": 100.0 * float(held.any(0).mean()),
                           "compliant": 100.0 * float(comp.any(0).mean()), "collision": float("nan")}
    return out


def report_markdown(res: dict) -> str:
    m = res["meta"]
    out = [f"### Selection among {m['num_grasps']} guided samples, {m['split']} split ({m['num_cases']} "
           f"demonstrations, {m['backend']})", "",
           f"Checkpoint `{m['params']}`; sampler {m['sampler']['num_levels']} x {m['sampler']['steps_per_level']} + "
           f"{m['sampler']['refine_steps']}; sim: {m['sim']}; demo set `{m['demo_set']['dir']}` "
           f"`{str(m['demo_set'].get('digest', ''))[:12]}`; clear = penetration <= {m['clear_mm']:g} mm; "
           f"per-sample success {res['per_sample']['success']:.1f} %, sim {res['per_sample']['sim']:.1f} %, "
           f"compliant {res['per_sample']['compliant']:.1f} %.", "",
           "| rule | success % | sim % | compliant % | collision % |", "|---|---|---|---|---|"]
    for name, r in res["rules"].items():
        col = "-" if not np.isfinite(r["collision"]) else f"{r['collision']:.1f}"
        out.append(f"| {name} | {r['success']:.1f} | {r['sim']:.1f} | {r['compliant']:.1f} | {col} |")
    return "\n".join(out) + "\n"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Selection rules among N guided samples (validation split).")
    cli.add_demo_set_arguments(ap, "data_cache/demos_val_1", "validation demo-set dir (written if missing)")
    cli.add_params_arguments(ap, "DiT checkpoint (default: the shipped one)")
    cli.add_sampler_argument(ap, "paper")
    ap.add_argument("--num-grasps", type=int, default=16)
    ap.add_argument("--clear-mm", type=float, default=1.0, help="penetration [mm] that still counts as clear")
    cli.add_sim_argument(ap, "reference")
    cli.add_sim_set_argument(ap, "the JSON")
    cli.add_cloud_and_seed_arguments(ap)
    cli.add_output_arguments(ap, "experiments/results/selection_study.json")
    return ap


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    sim_cfg = scoring.check_config(args.sim_set, args.sim)
    if args.num_grasps < 1 or not args.clear_mm >= 0:
        raise SystemExit("--num-grasps must be >= 1 and --clear-mm >= 0")
    hand_model = builtin_hand()
    cases, _ = cases_lib.load_cases(args.demos, SPLIT, args.objects_per_category, args.demo_seed, None, None,
                                    hand_model, args.num_points, args.seed, args.max_demos, progress=not args.quiet)
    params, cfg, src = cli.load_model(args.params, "dit", False, args.seed)
    sampler_cfg = cli.sampler_config(args.sampler)
    knobs = api.default_knobs()
    f = jax.jit(api.make_sample_fn(api.SampleConfig(model=cfg, sampler=sampler_cfg), args.num_grasps))
    N, C = args.num_grasps, len(cases)
    poses, loss, pen = np.zeros((N, C, 4, 4)), np.zeros((N, C)), np.zeros((N, C))
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    from tqdm import tqdm
    for ci, case in enumerate(tqdm(cases, desc="sampling", disable=args.quiet)):
        key, k = jax.random.split(key)
        r = f(params, jnp.asarray(case.cloud, jnp.float32), case.hand, k, knobs, hand_model)
        poses[:, ci], loss[:, ci], pen[:, ci] = np.asarray(r.grasps), np.asarray(r.loss), np.asarray(r.penetration)
    t_sample = time.perf_counter() - t0
    outcome, comp, *_, t_sim = scoring.evaluate(cases, poses, args.sim, sim_cfg=sim_cfg)
    rules = choose(loss, pen, args.clear_mm * 1e-3)
    held = outcome == SUCCESS
    res = {"meta": {"split": SPLIT, "backend": jax.default_backend(), "device": str(jax.devices()[0]),
                    "params": src, "sampler": dataclasses.asdict(sampler_cfg), "sim": args.sim, "sim_config": sim_config_record(sim_cfg),
                    "num_grasps": N, "num_cases": C, "clear_mm": args.clear_mm, "seed": args.seed,
                    "demo_set": cases_lib.demo_set_meta(args.demos), "seconds": {"sample": t_sample, "sim": t_sim},
                    "argv": sys.argv[1:] if argv is None else list(argv)},
           "per_sample": {"success": 100.0 * float((held & comp).mean()), "sim": 100.0 * float(held.mean()),
                          "compliant": 100.0 * float(comp.mean())},
           "rules": score(rules, outcome, comp),
           "cases": [{"object": c.record.spec.object_name, "task": c.record.spec.task,
                      "outcome": outcome[:, ci].tolist(), "compliant": comp[:, ci].tolist(),
                      "loss": loss[:, ci].round(6).tolist(), "penetration": pen[:, ci].round(6).tolist()}
                     for ci, c in enumerate(cases)]}
    atomic_write_text(args.out, json.dumps(res, indent=1))
    md = report_markdown(res)
    atomic_write_text(args.report or os.path.splitext(args.out)[0] + ".md", md)
    if not args.quiet:
        print(md)
    return res


if __name__ == "__main__":
    main()
