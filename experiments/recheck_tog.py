"""Re-check the grasps of a ``benchmark_tog`` result with another simulator.

``benchmark_tog`` stores every method's grasp for every demonstration (``cases[i].pose``,
the top three rows of the 4x4 pose, object frame, metres). This tool rebuilds the same
cases from the same demo set, runs those exact grasps through ``--sim`` (MJX by default,
on whatever device JAX has) and writes a result of the same layout, plus, per method, how
often the new outcome code equals the stored one. So a GPU run checked with plain MuJoCo
can be scored by MJX afterwards, on any machine, without sampling again; times are the
original run's.

    python -m experiments.recheck_tog experiments/results/benchmark_tog.json --sim mjx \\
        --out experiments/results/benchmark_tog_mjx.json --report experiments/results/benchmark_tog_mjx.md
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time

import numpy as np

from experiments import cli
from experiments.tog_methods import label
from experiments.tog_report import report_markdown
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib
from hgd_jax.demos import scoring
from hgd_jax.hand import loader as hand_loader
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.sim.config import config_record as sim_config_record

# per-case keys that summarize_method writes itself; the rest are the method's extras
_OWN_KEYS = {"object", "task", "part", "outcome", "compliant", "time", "demo_region_on_part", "region_ok",
             "pad_parts", "pose"}


def pose_from_rows(rows) -> np.ndarray:
    """(4, 4) pose from the 12 stored numbers (rows 0-2), the rotation re-orthonormalised:
    the JSON rounds (to 1e-9, or to 1e-6 in older files), which a strict rigidity check
    would otherwise reject."""
    top = np.asarray(rows, np.float64).reshape(3, 4)
    u, _, vt = np.linalg.svd(top[:, :3])
    rot = u @ vt
    if np.linalg.det(rot) < 0:  # cannot happen for a stored rotation; kept a rotation anyway
        u[:, -1] *= -1
        rot = u @ vt
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, top[:, 3]
    return pose


def load_result(path: str) -> dict:
    try:
        with open(path) as f:
            res = json.load(f)
    except FileNotFoundError:
        raise SystemExit(f"no benchmark_tog result at {path}")
    if not res.get("methods"):
        raise SystemExit(f"{path} has no methods")
    for m, r in res["methods"].items():
        if not r.get("cases") or "pose" not in r["cases"][0]:
            raise SystemExit(f"{path}: method {m} stores no per-case poses (written before poses were kept)")
    return res


def cases_of(res: dict, demo_dir: str | None = None, mano: str | None = None):
    """The result's cases, rebuilt from its demo set (same order); the digest must match."""
    meta = res["meta"]
    ds = meta["demo_set"]
    demo_dir = demo_dir or ds["dir"]
    have = cases_lib.demo_set_meta(demo_dir)
    if have.get("digest") != ds.get("digest"):
        raise SystemExit(f"demo set at {demo_dir} has digest {have.get('digest')!r}, the result was made on "
                         f"{ds.get('digest')!r}")
    if mano is None and meta.get("mano"):
        raise SystemExit("the result used a MANO model: pass --mano")
    hand = builtin_hand() if mano is None else hand_loader.hand_model(mano)
    cats = meta["categories"] if meta.get("small") else None
    tasks = meta["tasks"] if meta.get("small") else None
    per_cat = -(-meta["num_cases"] // (len(meta["categories"]) * len(meta["tasks"])))  # objects per category
    cases, _ = cases_lib.load_cases(demo_dir, ds.get("split", "test"), per_cat, ds.get("seed", 0), cats, tasks, hand,
                                    meta["num_points"], meta["seed"], meta["num_cases"], progress=False)
    first = next(iter(res["methods"].values()))["cases"]
    got = [(c.record.spec.object_name, c.record.spec.task) for c in cases]
    want = [(c["object"], c["task"]) for c in first]
    if got != want:
        raise SystemExit("the rebuilt cases are not the result's (object, task) sequence")
    return cases


def recheck(res: dict, cases, sim: str, methods=None, chunk_size: int | None = None, overrides=None) -> dict:
    """A copy of ``res`` with every (chosen) method re-simulated by ``sim`` (the default
    SimConfig with ``overrides``, a dict of its fields, and ``chunk_size``); each method gets
    ``agreement`` (fraction of cases whose outcome code is unchanged), ``success_was`` (the
    stored success %) and ``confusion`` (stored outcome x new outcome counts)."""
    from hgd_jax import sim as sim_lib
    methods = list(methods or res["methods"])
    unknown = [m for m in methods if m not in res["methods"]]
    if unknown:
        raise SystemExit(f"not in the result: {', '.join(unknown)}")
    poses = np.stack([[pose_from_rows(c["pose"]) for c in res["methods"][m]["cases"]] for m in methods])
    sim_cfg = scoring.check_config({**dict(overrides or {}), **({"chunk_size": int(chunk_size)} if chunk_size else {})},
                                   sim)
    checker = scoring.case_checker(cases, sim_cfg) if sim == "mjx" else None
    outcome, comp, pads_ok, appr_ok, region_ok, pad_parts, t_sim = scoring.evaluate(cases, poses, sim, checker, sim_cfg)
    out = copy.deepcopy(res)
    out["meta"]["sim"] = sim
    out["meta"]["rechecked_from"] = {"sim": res["meta"]["sim"], "seconds_sim": t_sim}
    out["meta"]["sim_config"] = sim_config_record(sim_cfg)
    out["methods"] = {}
    for mi, m in enumerate(methods):
        old = res["methods"][m]
        times = np.array([c["time"] for c in old["cases"]])
        extras = [{k: v for k, v in c.items() if k not in _OWN_KEYS} for c in old["cases"]]
        new = scoring.summarize_method(label(m), cases, outcome[mi], comp[mi], pads_ok[mi], appr_ok[mi], times, extras,
                                       region_ok[mi], pad_parts[mi], poses[mi])
        was = np.array([c["outcome"] for c in old["cases"]])
        new["seconds"] = old.get("seconds")
        new["agreement"] = float((was == outcome[mi]).mean())
        new["success_was"] = old["success"]
        new["confusion"] = np.bincount(was * len(sim_lib.OUTCOME_NAMES) + outcome[mi],
                                       minlength=len(sim_lib.OUTCOME_NAMES) ** 2).reshape(
                                           len(sim_lib.OUTCOME_NAMES), -1).tolist()
        out["methods"][m] = new
    return out


def agreement_markdown(out: dict) -> str:
    from hgd_jax.sim import OUTCOME_NAMES
    was = out["meta"]["rechecked_from"]["sim"]
    lines = [f"Re-checked with `{out['meta']['sim']}` (the run's check: `{was}`), same grasps:", "",
             f"| method | success %, {was} | success %, {out['meta']['sim']} | same outcome code % |",
             "|---|---|---|---|"]
    for m, r in out["methods"].items():
        lines.append(f"| {r['label']} | {r['success_was']:.1f} | {r['success']:.1f} | {100 * r['agreement']:.1f} |")
    tot = np.sum([r["confusion"] for r in out["methods"].values()], axis=0)
    lines += ["", f"All methods together: {100 * np.trace(tot) / tot.sum():.1f} % same outcome code "
              f"({int(np.trace(tot))} of {int(tot.sum())}). Rows: {was}; columns: {out['meta']['sim']}.", "",
              "| | " + " | ".join(OUTCOME_NAMES) + " |", "|---" * (len(OUTCOME_NAMES) + 1) + "|"]
    lines += [f"| {OUTCOME_NAMES[i]} | " + " | ".join(str(int(x)) for x in row) + " |" for i, row in enumerate(tot)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("result", help="a benchmark_tog JSON")
    cli.add_sim_argument(ap, "mjx")
    ap.add_argument("--methods", default=None, help="comma-separated (default: all in the result)")
    ap.add_argument("--demos", default=None, help="the demo set (default: the result's meta.demo_set.dir)")
    ap.add_argument("--mano", default=None)
    ap.add_argument("--chunk", type=int, default=None,
                    help="MJX grasps per compiled call (default: SimConfig's; 128 on a CPU backend whose "
                         "jaxlib can deadlock, hgd_jax.sim.cpu_deadlock)")
    cli.add_sim_set_argument(ap)
    cli.add_output_arguments(ap, None, quiet=False)
    args = ap.parse_args(argv)
    res = load_result(args.result)
    t0 = time.perf_counter()
    cases = cases_of(res, args.demos, args.mano)
    print(f"[recheck_tog] {len(cases)} cases rebuilt in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    out = recheck(res, cases, args.sim, args.methods.split(",") if args.methods else None, args.chunk, dict(args.sim_set))
    print(f"[recheck_tog] simulated in {out['meta']['rechecked_from']['seconds_sim']:.1f} s", file=sys.stderr)
    atomic_write_text(args.out, json.dumps(out, indent=1))
    md = agreement_markdown(out)
    if args.report:
        atomic_write_text(args.report, md + "\n" + report_markdown(out))
    print(md)
    return out


if __name__ == "__main__":
    main()
