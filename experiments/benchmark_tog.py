"""Task-oriented grasping benchmark (the paper's Tables I-III): every method on the same
test objects, the same demonstrations, the same device, one run.

    python -m experiments.benchmark_tog --small --out /tmp/tog.json --report /tmp/tog.md
    python -m experiments.benchmark_tog --params P.npz --params-mlp P_mlp.npz \
        --objects-per-category 8 --out experiments/results/benchmark_tog.json \
        --report /tmp/benchmark_tog.md --plots experiments/results/figures

Methods (ids for ``--methods``, :mod:`experiments.tog_methods`):
  hgd_1, hgd_100          HGDiffuser guided sampling, 1 / 100 chains (keep the lowest loss), prior init
  hgd_hand_1, hgd_hand_100 the same from the hand-derived pose (the authors' code)
  ts_100 .. ts_1000       Ours-TS: unguided sampling of N, keep the lowest constraint loss
  demograsp               rule-based conversion of the hand (no sampling)
  rta_sv, rta_mv          two-stage with a non-learned task-agnostic sampler: antipodal pairs
                          from a single-view cloud / 4 views merged, then the same filter
                          (stands in for the Contact-GraspNet based RTAGrasp / RTAGrasp-MV)
  mlp_1                   guided sampling with the MLP backbone (ablation, needs --params-mlp)
  hgdt_N                  N guided chains ranked by the loss + the pads' distance to the demonstrated
                          contacts (hgd_jax.selection)
  hgdg_N                  hgdt_N + the open hand's clearance (its penetration of the cloud, a pad
                          that closes on nothing)
  hgdd_N                  the same + the grasp discriminator (--params-disc)
  hgdv_N                  hgdd_N, then the best --verify-top candidates checked by MJX inside the
                          same jitted call, the best verified one returned

Cases (demonstration, object, clouds, target) come from :mod:`hgd_jax.demos.cases`, scores
from :mod:`hgd_jax.demos.scoring`, the tables and plots from :mod:`experiments.tog_report`.

Per demonstration each method returns one grasp; it is checked in simulation (MJX, or
plain MuJoCo with ``--sim reference``) and for task compliance (:mod:`hgd_jax.metrics`).
Times are wall-clock per object of the jitted call after a warm-up (first object run
once untimed), including the demonstration -> target step.  Outputs: JSON (``--out``),
markdown tables (``--report``), plots (``--plots DIR``: success vs time, per category).

Keys: method ``m`` runs on ``fold_in(PRNGKey(--seed), crc32(m))`` (:func:`experiments.tog_methods.method_key`),
split once per case in case order, so a method's row does not depend on which other methods
run or in what order (``tests/test_demos_benchmark.py`` checks it).

GPU run scored by MJX (docs/tog.md has the command): ``--sim mjx`` checks every method's grasps
with the batched MJX check; the hgdv_* methods use the same checker's pure function inside
their jitted call.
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

from experiments import cli, tog_methods
from experiments.tog_methods import (ALL_METHODS, DEFAULT_COLLISION_GAMMA, DEFAULT_PAD_WEIGHT, DEFAULT_VERIFY_TOP,
                                     DISCRIMINATOR_FAMILIES, PAPER, SMALL_METHODS, build_methods, label,
                                     method_key, parse_method)
from experiments.tog_report import report_markdown, write_plots
from hgd_jax import api, selection
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib
from hgd_jax.demos import scoring
from hgd_jax.hand import loader as hand_loader
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.sim.config import config_record as sim_config_record

SMALL_CATEGORIES = ("knife", "mug", "bottle")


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


def select_knobs_from_args(args) -> selection.SelectKnobs:
    """Selection knobs of the hgdt / hgdg / hgdd / hgdv methods: defaults with every --select-knob NAME=VALUE."""
    over = {}
    for kv in getattr(args, "select_knob", None) or ():
        name, sep, value = kv.partition("=")
        try:
            over[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or name not in selection.SelectKnobs._fields:
            raise SystemExit(f"--select-knob wants NAME=NUMBER, NAME one of {', '.join(selection.SelectKnobs._fields)};"
                             f" got {kv!r}")
    return selection.default_knobs(**over)


def load_discriminator(path, small: bool, seed: int):
    """(params, DiscriminatorConfig, source): the file of --params-disc, else an untrained one
    (a loud warning on stderr)."""
    from hgd_jax.nn import discriminator as disc_lib
    from hgd_jax.train import discriminator as disc_train
    if path:
        params, cfg, _ = disc_train.load_params(path)
        return params, cfg, path
    cfg = disc_lib.small_config() if small else disc_lib.default_config()
    bar = "!" * 78
    print(f"{bar}\n!! WARNING: no --params-disc: the discriminator methods use an UNTRAINED discriminator.\n{bar}",
          file=sys.stderr)
    return jax.jit(disc_lib.init, static_argnums=1)(jax.random.PRNGKey(seed + 2), cfg), cfg, "untrained"


def knobs_dict(knobs) -> dict:
    """Knobs as nested plain floats, for the result's meta."""
    return {g: {k: float(v) for k, v in part._asdict().items()} for g, part in zip(knobs._fields, knobs)}


def phase(msg: str) -> None:
    """One progress line on stderr (also under --quiet, so a bounded GPU call's log shows how far it got)."""
    print(f"[benchmark_tog] {msg}", file=sys.stderr, flush=True)


def sim_config(args):
    """The grasp check's SimConfig for a parsed command line (``--sim-set``, ``--sim``)."""
    return scoring.check_config(getattr(args, "sim_set", None) or [], args.sim)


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
                                          f"{'' if args.split == 'test' else args.split + '_'}{per_cat}_{args.demo_seed}")
    t0 = time.perf_counter()
    cases, t_demos = cases_lib.load_cases(demo_dir, args.split, per_cat, args.demo_seed, cats, tasks, hand_model,
                                          args.num_points, args.seed, args.max_demos, progress=not args.quiet)
    t_cases = time.perf_counter() - t0
    phase(f"{len(cases)} cases ready ({t_demos:.1f} s demo set, {t_cases - t_demos:.1f} s objects and clouds)")
    demo_meta = cases_lib.demo_set_meta(demo_dir)  # now: the set read, whatever happens to the folder later
    params, cfg, src = cli.load_model(args.params, "dit", small, args.seed)
    need_mlp = any(parse_method(m)[0] == "mlp" for m in methods)
    params_mlp, cfg_mlp, src_mlp = cli.load_model(args.params_mlp, "mlp", small, args.seed + 1) if need_mlp else \
        (None, None, None)
    sampler_cfg = cli.sampler_config(args.sampler)
    knobs = knobs_from_args(args)
    select_knobs = select_knobs_from_args(args)
    need_disc = any(parse_method(m)[0] in DISCRIMINATOR_FAMILIES for m in methods)
    disc_params, disc_cfg, src_disc = load_discriminator(args.params_disc, small, args.seed) if need_disc else \
        (None, None, None)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    sim_cfg = sim_config(args)
    checker = scoring.case_checker(cases, sim_cfg) if args.sim == "mjx" else None
    names = list(dict.fromkeys(c.record.spec.object_name for c in cases))  # the checker's object order
    check = None
    if any(parse_method(m)[0] == "hgdv" for m in methods):  # the pure MJX check inside the jitted methods
        if checker is not None:
            check = checker.check_fn
        else:
            from hgd_jax import sim as sim_lib
            objs = [next(c.obj for c in cases if c.record.spec.object_name == n) for n in names]
            check = sim_lib.make_check_fn(objs, scoring.check_config(getattr(args, "sim_set", None) or [], "mjx"))
    t_checker = time.perf_counter() - t0
    if checker is not None or check is not None:
        phase(f"MJX check for {len(names)} objects built in {t_checker:.1f} s")
    fns = build_methods(methods, params, cfg, params_mlp, cfg_mlp, sampler_cfg, hand_model, knobs,
                        args.collision_gamma, args.pad_weight, disc_params=disc_params, disc_cfg=disc_cfg,
                        select_knobs=select_knobs, verify_top=args.verify_top, check=check,
                        object_index=lambda case: names.index(case.record.spec.object_name))
    cats_of = [c.record.spec.category for c in cases]
    res = {"meta": {"small": small, "device": str(jax.devices()[0]), "card": jax.devices()[0].device_kind,
                    "backend": jax.default_backend(),
                    "jax": jax.__version__, "params": src, "params_mlp": src_mlp, "model": cfg.to_dict(),
                    "params_disc": src_disc, "verify_top": args.verify_top,
                    "select_knobs": {k: float(v) for k, v in select_knobs._asdict().items()},
                    "keys": "fold_in(PRNGKey(seed), crc32(method)), split per case",
                    "sampler": dataclasses.asdict(sampler_cfg), "knobs": knobs_dict(knobs), "sim": args.sim,
                    "sim_config": sim_config_record(sim_cfg),
                    "num_points": args.num_points, "mano": args.mano,
                    "demo_set": demo_meta,
                    "num_cases": len(cases), "categories": sorted(set(cats_of)),
                    "tasks": sorted({c.record.spec.task for c in cases}), "seed": args.seed, "split": args.split,
                    "methods_planned": list(methods),
                    "seconds": {"demos": t_demos, "cases": t_cases, "checker_build": t_checker, "sim": 0.0}},
           "paper": {k: {"success": v[0], "time": v[1]} for k, v in PAPER.items()},
           "methods": {}}
    from tqdm import tqdm
    for m in tqdm(methods, desc="methods", disable=args.quiet):
        t0 = time.perf_counter()
        poses, times, extras, _ = tog_methods.run_method(fns[m], cases, method_key(key, m))
        wall = time.perf_counter() - t0
        ev = scoring.evaluate(cases, poses[None], args.sim, checker, sim_cfg)
        t_sim = ev.seconds
        res["meta"]["seconds"]["sim"] += t_sim
        res["methods"][m] = scoring.summarize_method(label(m), cases, ev.outcome[0], ev.compliant[0],
                                                     ev.pads_on_part[0], ev.approach_ok[0], times, extras,
                                                     ev.region_ok[0], ev.pad_parts[0], poses)
        warmup = wall - float(times.sum())  # the untimed first call (compile): wall time less the timed calls
        res["methods"][m]["seconds"] = {"sampling": wall, "warmup": warmup, "sim": t_sim}
        phase(f"{m}: sampled in {wall:.1f} s ({warmup:.1f} s warm-up), simulated in {t_sim:.1f} s, "
              f"success {res['methods'][m]['success']:.1f} %")
        sink(res)
    return res


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Task-oriented grasping benchmark (HGDiffuser and baselines).")
    ap.add_argument("--small", action="store_true", help="CPU smoke mode: 3 categories, small model/sampler")
    cli.add_params_arguments(ap, mlp_help="MLP-backbone checkpoint for mlp_* methods")
    cli.add_demo_set_arguments(ap, None, "demo-set directory (written if missing)", objects_per_category=None,
                               objects_help="test objects per category (default 1)",
                               categories_help="comma-separated (default: all; --small: knife,mug,bottle)",
                               tasks_help="comma-separated (default: all four; --small: use,handover)")
    ap.add_argument("--split", default="test", choices=("test", "val"),
                    help="the demonstrations' objects: test (the reported numbers) or val (for choosing knobs)")
    ap.add_argument("--methods", default=None, help=f"comma-separated (default: {','.join(ALL_METHODS)})")
    ap.add_argument("--mano", default=None, help="MANO_RIGHT.pkl for demos and targets (default built-in hand)")
    cli.add_sampler_argument(ap, None, help="Langevin schedule (default paper; --small: tiny)")
    cli.add_sim_argument(ap, None, help="grasp check: MJX batched (default) or plain MuJoCo (--small default)")
    cli.add_sim_set_argument(ap)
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
    ap.add_argument("--params-disc", default=None,
                    help="grasp discriminator (.npz of experiments.train_discriminator) for hgdd_* / hgdv_*")
    ap.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP,
                    help="hgdv_*: candidates checked by MJX inside the jitted call (at most N)")
    ap.add_argument("--select-knob", action="append", default=[], metavar="NAME=VALUE",
                    help="a knob of hgd_jax.selection.default_knobs for hgdt/hgdg/hgdd/hgdv, e.g. contact_weight=0 (repeatable)")
    cli.add_cloud_and_seed_arguments(ap)
    cli.add_output_arguments(ap, "benchmark_tog.json", report_help="markdown report path")
    ap.add_argument("--plots", default=None, help="directory for the PNG plots")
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
