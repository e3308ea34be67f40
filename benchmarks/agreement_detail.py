"""Where MJX and plain MuJoCo part, grasp by grasp, on one procedural object.

    python -m benchmarks.agreement_detail --category scissors --grasps 60 [--set min_mass=0]

The candidates of ``sim_throughput --agree-objects 0 --agree-thin ...`` for the category at
position ``--index`` (validation-split object ``index``, ``objects.sample_antipodal(obj,
grasps, seed=100 + index)``; index 0 by default, as ``--agree-thin scissors``), run through ``make_checker``
(MJX) and ``reference_check`` (plain MuJoCo). Prints, for every grasp whose outcome codes
differ, both simulators' outcome, finger opening at the end of closing (mm, both fingers
summed), object translation (mm) and rotation (deg) while closing and, relative to the
hand, while shaking; then how often each simulator's successes turned the object by more
than ``--turn`` degrees while closing (the object reoriented in the hand before the lift).
``--json`` writes the per-grasp numbers. A diagnostic, not a benchmark: no timings.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from hgd_jax import objects as objects_lib
from hgd_jax import sim
from hgd_jax.atomic import atomic_write_text
from hgd_jax.sim import cpu_deadlock
from hgd_jax.objects import procedural
from experiments.cli import add_sim_set_argument


def per_grasp(r) -> dict:
    """GraspResult -> plain lists in mm / deg."""
    return dict(outcome=np.asarray(r.outcome).astype(int).tolist(),
                opening_mm=(1e3 * np.asarray(r.opening)).round(3).tolist(),
                closing_mm=(1e3 * np.asarray(r.displacement_closing)).round(3).tolist(),
                closing_deg=np.degrees(np.asarray(r.rotation_closing)).round(2).tolist(),
                shaking_mm=(1e3 * np.asarray(r.displacement_shaking)).round(3).tolist(),
                shaking_deg=np.degrees(np.asarray(r.rotation_shaking)).round(2).tolist())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--category", default="scissors", choices=procedural.categories())
    ap.add_argument("--index", type=int, default=0, help="validation-split object index (and candidate seed offset)")
    ap.add_argument("--grasps", type=int, default=60)
    ap.add_argument("--turn", type=float, default=45.0, help="closing rotation (deg) counted as a reorientation")
    add_sim_set_argument(ap, "the JSON (both simulators use them)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(args.sim_set))  # 128 on an affected CPU
    obj = procedural.make_object(args.category, procedural.SPLIT_SEED_OFFSET["val"] + args.index)
    poses = objects_lib.sample_antipodal(obj, args.grasps, seed=100 + args.index).poses[:args.grasps]
    out = {"object": obj.name, "config": dict(args.sim_set), "turn_deg": args.turn,
           "mjx": per_grasp(sim.make_checker([obj], cfg).check(np.zeros(len(poses), np.int64), poses)),
           "mujoco": per_grasp(sim.reference_check(obj, poses, cfg))}
    mo, ro = np.array(out["mjx"]["outcome"]), np.array(out["mujoco"]["outcome"])
    names = sim.OUTCOME_NAMES
    row = lambda s, i: (f"{names[out[s]['outcome'][i]]:>10} open {out[s]['opening_mm'][i]:6.2f} "
                        f"close {out[s]['closing_mm'][i]:5.1f} mm {out[s]['closing_deg'][i]:5.1f} deg "
                        f"shake {out[s]['shaking_mm'][i]:7.1f} mm {out[s]['shaking_deg'][i]:5.1f} deg")
    print(f"{obj.name}: {len(poses)} grasps, same outcome {100 * np.mean(mo == ro):.1f} %")
    for i in np.nonzero(mo != ro)[0]:
        print(f"  {i:3d} MJX {row('mjx', i)} | MuJoCo {row('mujoco', i)}")
    summary = {}
    for s, o in (("mjx", mo), ("mujoco", ro)):
        turned = (o == sim.SUCCESS) & (np.array(out[s]["closing_deg"]) > args.turn)
        summary[s] = {"successes": int(np.sum(o == sim.SUCCESS)), "turned_while_closing": int(turned.sum())}
        print(f"  {s}: {summary[s]['successes']} successes, {summary[s]['turned_while_closing']} of them turned "
              f"> {args.turn:g} deg while closing")
    out["summary"] = summary
    if args.json:
        atomic_write_text(args.json, json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
