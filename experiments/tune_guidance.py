"""Tune the guidance knobs of HGDiffuser on the VALIDATION split (never the test split).

    python -m experiments.tune_guidance --demos data_cache/demos_val_1 \
        --out experiments/results/tune_guidance.json

For every setting of the grid (the product of ``--alphas`` x ``--betas`` x ``--step-sizes``
x ``--noise-scales`` x ``--gammas``, the collision term's weight) the ``--method`` of
:mod:`experiments.benchmark_tog` (default ``hgd_1``: guided sampling from the prior, 1 chain;
``hgd_100``: 100 chains, the lowest guidance loss kept) runs on every validation demonstration with the *same*
PRNG key sequence (the one benchmark_tog gives its first method), then every grasp is
checked in simulation and for task compliance as the benchmark scores them
(:mod:`hgd_jax.demos.scoring`).  All
knobs are traced, so the sampler is compiled once for the whole sweep.

Outputs: JSON (``--out``, rewritten after every setting; ``--resume`` keeps the settings
already there when the demo set, seed and sampler match) and a markdown table (``--report``,
default: the JSON path with ``.md``).  A DemoGrasp row (rule-based, no sampling) is added as
a reference for where the hand itself points (``--no-demograsp`` to skip).
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time

import jax
import numpy as np

from experiments import cli, tog_methods
from hgd_jax import api
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib
from hgd_jax.demos import dataset as demo_data
from hgd_jax.demos import scoring
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.sim import OUTCOME_NAMES
from hgd_jax.sim.config import config_record as sim_config_record

# The swept knobs: (knob field, --option dest, key tag, always in the key, report column).  Optional
# tags enter a setting's key only when that knob is off its default, so older keys stay valid.
SWEPT = (("guidance_scale", "alphas", "a", True, "alpha"), ("beta", "betas", "b", True, "beta"),
         ("step_size", "step_sizes", "step", True, "step"), ("noise_scale", "noise_scales", "noise", True, "noise"),
         ("gamma", "gammas", "g", True, "gamma"), ("pad_weight", "pad_weights", "p", False, "pad weight"),
         ("refine_guidance", "refine_guidances", "r", False, "refine alpha x"),
         ("tau_direct", "tau_directs", "td", False, "tau_direct"),
         ("approach_only", "approach_only", "ao", False, "approach only"),
         ("pad_region_weight", "pad_region_weights", "pr", False, "pad-region weight"),
         ("pad_region_radius", "pad_region_radii", "prr", False, "pad-region radius"),
         ("pad_gap_weight", "pad_gap_weights", "pg", False, "pad-gap weight"))


def _library_defaults() -> dict:
    """The swept knobs' library defaults (float32 values shown to 6 digits, as the grid is parsed)."""
    kn = api.default_knobs()
    values = {**kn.sampler._asdict(), **kn.guidance._asdict()}
    return {n: float(f"{float(values[n]):.6g}") for n, *_ in SWEPT}


DEFAULT = _library_defaults()  # {"guidance_scale": 20, "beta": 10, "step_size": 0.001, "noise_scale": 0.5, "gamma": 0,
#                                   "pad_weight": 0, "refine_guidance": 1, "tau_direct": 0.35, "approach_only": 0,
#                                   "pad_region_weight": 0, "pad_region_radius": 0.03, "pad_gap_weight": 0}
SPLIT = "val"


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x.strip()]


def _knob(st: dict, name: str) -> float:
    return st.get(name, DEFAULT[name])  # results written before a knob was swept lack its key


def is_default(st: dict) -> bool:
    return all(_knob(st, n) == DEFAULT[n] for n in DEFAULT)


def setting_key(st: dict) -> str:
    return " ".join(f"{tag}={_knob(st, n):g}" for n, _, tag, always, _ in SWEPT
                    if always or _knob(st, n) != DEFAULT[n])


def grid(args) -> list[dict]:
    names = [n for n, *_ in SWEPT]
    return [dict(zip(names, vals)) for vals in itertools.product(*(_floats(getattr(args, d)) for _, d, *_ in SWEPT))]


def entry(name: str, st: dict | None, cases, outcome, comp, pads, appr, times, extras, seconds: float,
          method: str = "hgd_1") -> dict:
    s = scoring.summarize_method(tog_methods.label(method if st else name), cases, outcome, comp, pads, appr, times,
                                 extras)
    n = len(cases)
    out = {"name": name, "knobs": st, **{k: s[k] for k in ("n", "success", "sim", "compliant", "pads_on_part",
                                                            "approach_ok", "time_mean")},
           "collision": 100.0 * float((outcome == OUTCOME_NAMES.index("collision")).sum()) / n,
           "outcomes": s["outcomes"], "per_category": s["per_category"], "seconds": seconds,
           "case_outcome": [int(x) for x in outcome], "case_compliant": [bool(x) for x in comp]}
    if extras and extras[0] and "loss" in extras[0]:
        for k in ("loss", "region_distance", "angle"):
            out[f"median_{k}"] = float(np.median([e[k] for e in extras]))
    return out


def report_markdown(res: dict) -> str:
    meta = res["meta"]
    rows = res["settings"]
    dflt = next((r for r in rows if is_default(r["knobs"])), None)
    best = res.get("best")
    out = [f"### Guidance-knob sweep, {tog_methods.label(meta.get('method', 'hgd_1'))}, {meta['split']} split "
           f"({meta['num_cases']} demonstrations, {len(meta['categories'])} categories, {meta['backend']})", "",
           f"Checkpoint `{meta['params']}`; sampler {meta['sampler']['num_levels']} x "
           f"{meta['sampler']['steps_per_level']} + {meta['sampler']['refine_steps']}; sim: {meta['sim']}; "
           f"demo set `{meta['demo_set']['dir']}` v{meta['demo_set'].get('version')} "
           f"`{str(meta['demo_set'].get('digest', ''))[:12]}`; seed {meta['seed']} (same key sequence for every "
           f"setting); tau_region {meta['fixed']['tau_region']:g} m.",
           "",
           "| " + " | ".join(col for *_, col in SWEPT) + " | success % | sim % | compliant % | "
           "collision % | slipped % | d success | median region dist (cm) | median angle (deg) |",
           "|---" * (len(SWEPT) + 8) + "|"]
    for r in rows:
        k = r["knobs"]
        tag = (" (default)" if is_default(k) else "") + (" **best**" if best == r["name"] else "")
        d = "-" if dflt is None else f"{r['success'] - dflt['success']:+.1f}"
        knobs = [f"{_knob(k, n):g}" for n, *_ in SWEPT]
        knobs[0] += tag
        out.append("| " + " | ".join(knobs) + f" | {r['success']:.1f} | {r['sim']:.1f} | {r['compliant']:.1f} | "
                   f"{r['collision']:.1f} | "
                   f"{100.0 * r['outcomes'].get('slipped', 0) / r['n']:.1f} | {d} | "
                   f"{100 * r.get('median_region_distance', np.nan):.2f} | "
                   f"{np.rad2deg(r.get('median_angle', np.nan)):.1f} |")
    for r in res.get("reference", []):
        out.append(f"| {r['name']} (reference) |" + " - |" * (len(SWEPT) - 1) + f" {r['success']:.1f} | {r['sim']:.1f} | "
                   f"{r['compliant']:.1f} | {r['collision']:.1f} | "
                   f"{100.0 * r['outcomes'].get('slipped', 0) / r['n']:.1f} | - | - | - |")
    out += ["", "success = simulated success AND task-compliant; collision / slipped: simulated outcome shares. "
            "Best = highest validation success (ties: fewer collisions, then closer to the default knobs)."]
    if best and dflt:
        b = next(r for r in rows if r["name"] == best)
        out.append(f"Best `{best}`: {b['success']:.1f} % vs default {dflt['success']:.1f} % "
                   f"({b['success'] - dflt['success']:+.1f} points on {b['n']} demonstrations).")
    return "\n".join(out) + "\n"


def pick_best(rows: list[dict]) -> str | None:
    if not rows:
        return None

    def dist(k):  # closeness to the defaults, log scale
        return sum(abs(np.log((k.get(n, DEFAULT[n]) + 1e-3) / (DEFAULT[n] + 1e-3))) if DEFAULT[n]
                   else abs(np.log1p(k.get(n, 0.0))) for n in DEFAULT)
    return max(rows, key=lambda r: (round(r["success"], 6), -r["collision"], -dist(r["knobs"])))["name"]


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Guidance-knob sweep of HGDiffuser-1 on the validation split.")
    cli.add_demo_set_arguments(ap, "data_cache/demos_val_1", "validation demo-set dir (written if missing)",
                               categories_help="comma-separated (default all)",
                               tasks_help="comma-separated (default all four)")
    cli.add_params_arguments(ap, "DiT checkpoint (default: the shipped one)")
    cli.add_sampler_argument(ap, "paper")
    ap.add_argument("--method", default="hgd_1",
                    help="hgd_N (N chains, lowest guidance loss kept), hgd_hand_N, hgdc_N (+ collision term) "
                         "or hgdp_N (+ pad-contact term)")
    cli.add_sim_argument(ap, "reference")
    cli.add_sim_set_argument(ap, "the JSON")
    cli.add_cloud_and_seed_arguments(ap)
    ap.add_argument("--alphas", default="5,10,20,40", help="guidance scales alpha")
    ap.add_argument("--betas", default="3,10", help="beta [1/m] (weight of L_region)")
    ap.add_argument("--step-sizes", default="1e-3")
    ap.add_argument("--noise-scales", default="0.5")
    ap.add_argument("--gammas", default="0", help="weights of the collision term [1/m] (0: the paper's guidance)")
    ap.add_argument("--pad-weights", default="0", help="weights of the pad-contact term (hgdp_N; 0: the paper's guidance)")
    ap.add_argument("--refine-guidances", default="1",
                    help="alpha's multiplier in the noise-free refine steps (1: the paper; 0: unguided refine)")
    ap.add_argument("--tau-directs", default=f"{DEFAULT['tau_direct']:g}",
                    help="tau_direct [rad] (the orientation tolerance of L_direct)")
    ap.add_argument("--approach-only", default="0",
                    help="0: L_direct on the whole rotation (paper); 1: on the approach axis only (authors' code)")
    ap.add_argument("--pad-region-weights", default="0",
                    help="weights of the pad-region term [1/m] (hgdp_N; 0: the paper's guidance)")
    ap.add_argument("--pad-region-radii", default=f"{DEFAULT['pad_region_radius']:g}",
                    help="pad-region radius [m]: how far from P_region a pad may meet the cloud")
    ap.add_argument("--pad-gap-weights", default="0",
                    help="weights of the pad-gap term [1/m] (hgdp_N; 0: the paper's guidance)")
    ap.add_argument("--no-default", action="store_true", help="do not add the library-default setting")
    ap.add_argument("--no-demograsp", action="store_true", help="skip the DemoGrasp reference row")
    ap.add_argument("--resume", action="store_true", help="keep matching settings already in --out")
    cli.add_output_arguments(ap, "experiments/results/tune_guidance.json",
                             report_help="markdown path (default: --out with .md)")
    return ap


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    sim_cfg = scoring.check_config(args.sim_set, args.sim)
    report = args.report or os.path.splitext(args.out)[0] + ".md"
    settings = grid(args)
    if not args.no_default and DEFAULT not in settings:
        settings.append(dict(DEFAULT))
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    hand_model = builtin_hand()
    cases, t_demos = cases_lib.load_cases(args.demos, SPLIT, args.objects_per_category, args.demo_seed,
                                          None if args.categories is None else args.categories.split(","),
                                          None if args.tasks is None else args.tasks.split(","),
                                          hand_model, args.num_points, args.seed, args.max_demos,
                                          progress=not args.quiet)
    manifest = demo_data.read_manifest(args.demos)
    if manifest.get("split") != SPLIT:
        raise SystemExit(f"{args.demos} is a {manifest.get('split')!r} demo set; tuning uses {SPLIT!r} only")
    log(f"{len(cases)} {SPLIT} demonstrations ({t_demos:.1f} s)")
    params, cfg, src = cli.load_model(args.params, "dit", False, args.seed)
    sampler_cfg = cli.sampler_config(args.sampler)
    base = api.default_knobs()
    fam, _ = tog_methods.parse_method(args.method)
    if fam not in tog_methods.GUIDED_DIT_FAMILIES:
        raise SystemExit(f"--method must be a guided DiT method (hgd_N, hgd_hand_N, hgdc_N, hgdp_N), got {args.method!r}")
    if fam != "hgdc" and any(st["gamma"] != 0 for st in settings):
        raise SystemExit("--gammas acts only with the collision term: use --method hgdc_N")
    if fam != "hgdp" and any(st["pad_weight"] != 0 for st in settings):
        raise SystemExit("--pad-weights acts only with the pad-contact term: use --method hgdp_N")
    if fam != "hgdp" and any(st["pad_region_weight"] != 0 or st["pad_gap_weight"] != 0 for st in settings):
        raise SystemExit("--pad-region-weights / --pad-gap-weights act only with the pad terms: use --method hgdp_N")
    fns = tog_methods.build_methods((args.method,) + (() if args.no_demograsp else ("demograsp",)), params, cfg, None, None,
                                    sampler_cfg, hand_model, base)
    cats = sorted({c.record.spec.category for c in cases})
    meta = {"split": SPLIT, "device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
            "params": src, "model": cfg.to_dict(), "sampler": dataclasses.asdict(sampler_cfg), "sim": args.sim,
            "sim_config": sim_config_record(sim_cfg),
            "num_points": args.num_points, "seed": args.seed, "method": args.method,
            "demo_set": cases_lib.demo_set_meta(args.demos),
            "num_cases": len(cases), "categories": cats, "tasks": sorted({c.record.spec.task for c in cases}),
            "fixed": {k: float(v) for k, v in base.guidance._asdict().items() if k not in DEFAULT},
            "argv": sys.argv[1:] if argv is None else list(argv)}
    res = {"meta": meta, "settings": [], "reference": [], "best": None}
    if args.resume and os.path.exists(args.out):
        old = json.load(open(args.out))
        same = all(old["meta"].get(k) == meta[k] for k in ("demo_set", "seed", "sampler", "sim", "num_points",
                                                              "method", "num_cases", "params"))
        if same:
            res["settings"], res["reference"] = old.get("settings", []), old.get("reference", [])
            log(f"resume: {len(res['settings'])} settings from {args.out}")
        else:
            log(f"resume: {args.out} is from another setup; starting afresh")

    def save():
        res["best"] = pick_best(res["settings"])
        atomic_write_text(args.out, json.dumps(res, indent=1))
        atomic_write_text(report, report_markdown(res))

    if not args.no_demograsp and not res["reference"]:
        t0 = time.perf_counter()
        poses, times, extras, _ = tog_methods.run_method(fns["demograsp"], cases, jax.random.PRNGKey(args.seed))
        o, c, p, a, *_ = scoring.evaluate(cases, poses[None], args.sim, sim_cfg=sim_cfg)
        res["reference"].append(entry("demograsp", None, cases, o[0], c[0], p[0], a[0], times, extras,
                                      time.perf_counter() - t0))
        r = res["reference"][-1]
        log(f"demograsp (reference): success {r['success']:.1f}  sim {r['sim']:.1f}  "
            f"compliant {r['compliant']:.1f}  collision {r['collision']:.1f}")
        save()
    done = {r["name"] for r in res["settings"]}
    t_all = time.perf_counter()
    for i, st in enumerate(settings):
        name = setting_key(st)
        if name in done:
            continue
        t0 = time.perf_counter()
        kn = api.default_knobs(**st)  # traced float32 leaves: no recompile
        # same key for every setting: the sequence benchmark_tog gives its first method
        poses, times, extras, _ = tog_methods.run_method(fns[args.method], cases, jax.random.PRNGKey(args.seed), kn=kn)
        o, c, p, a, *_ = scoring.evaluate(cases, poses[None], args.sim, sim_cfg=sim_cfg)
        res["settings"].append(entry(name, st, cases, o[0], c[0], p[0], a[0], times, extras,
                                     time.perf_counter() - t0, args.method))
        done.add(name)
        save()
        r = res["settings"][-1]
        log(f"[{i + 1}/{len(settings)}] {name}: success {r['success']:.1f}  sim {r['sim']:.1f}  compliant "
            f"{r['compliant']:.1f}  collision {r['collision']:.1f}  ({r['seconds']:.0f} s)")
    meta["seconds_total"] = time.perf_counter() - t_all
    save()
    if not args.quiet:
        print(report_markdown(res))
    return res


if __name__ == "__main__":
    main()
