"""Few-step samplers against the paper's 190-step sampler: unguided simulated success.

    python -m experiments.eval_fewstep --split val --grasps 8 --schedules paper flow \
        "flow:num_steps=6,refine_steps=3" --out experiments/results/eval_fewstep_val.json   # tuning
    python -m experiments.eval_fewstep --split test --grasps 32 --demos data_cache/demos_test_1 \
        --out experiments/results/eval_fewstep.json                                           # report

Every schedule samples the same objects (``--objects-per-category`` procedural instances of
every category of ``--split``) with the same keys (one per object, ``--seed``), the same
checkpoint (default: the shipped DiT, ``hgd_jax.load_pretrained()``), unguided, prior
initialisation; every grasp is checked by plain MuJoCo (``hgd_jax.sim.reference_check``,
default SimConfig).  Reports per schedule: network calls per grasp, simulated success and
outcome rates, per-category success, sampling time per object on this machine, and the
paired difference to the first schedule (success per object, mean and its standard error
over objects).

With ``--demos DIR`` (a demo set of ``--split``, written there if missing: docs/tog.md)
it also scores the task metric of ``experiments.benchmark_tog``'s ``hgd_1`` row for every
schedule: one guided grasp per demonstration (``hgd_jax.sample``'s pipeline, prior init,
paper guidance), success = simulated success (plain MuJoCo) AND both pads on the
demonstrated part AND approach within 45 deg; the same key per demonstration for every
schedule.

A schedule is a name with optional ``key=value`` overrides after a colon:
``paper`` (:class:`SamplerConfig`, 70 x 2 + 50), ``langevin:num_levels=7,refine_steps=1``
(a shorter Langevin schedule), ``flow`` (:func:`hgd_jax.diffusion.probability_flow.default_config`),
``flow:num_steps=6,rho=5,churn=0.3`` or ``flow:solver=euler,num_steps=11`` (a :class:`FlowConfig`).  Keys of
:class:`SamplerKnobs` (``step_size``, ``noise_scale``, ``guidance_scale``,
``refine_guidance``) set that schedule's knobs instead.  Tune on ``val``; report on ``test``.

``--seeds 0 1``: several key sets for the unguided comparison (each its own clouds and keys);
the table shows each and pools the paired differences over every (seed, object) pair.
``--task-schedules``: the task metric's schedules when they differ from ``--schedules``.

Resumable: ``--out`` is rewritten after every (schedule, seed) and every task schedule, and a
re-run with the same settings (split, checkpoint and its sha256, objects, grasps, points,
simulator config, demo set) reuses every row whose schedule resolves to the same config and
knobs, so one command builds the whole table, and a longer schedule list adds rows; a file of
other settings is refused unless ``--overwrite``.  The file holds the rows of the command's
lists only, in their order.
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
from tqdm import tqdm

from experiments import cli
from hgd_jax.atomic import atomic_write_text
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.diffusion import guidance
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.objects import make_object, object_split, sample_surface
from hgd_jax.sim import cpu_deadlock

DEFAULT_SCHEDULES = ("paper", "flow", "langevin:num_levels=7,steps_per_level=2,refine_steps=1")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_params_arguments(p, "DiT parameter file (default: the shipped checkpoint)")
    p.add_argument("--split", choices=["val", "test"], default="test")
    p.add_argument("--objects-per-category", type=int, default=1)
    p.add_argument("--categories", default="all")
    p.add_argument("--grasps", type=int, default=32, help="grasps sampled per object")
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--objects-per-call", type=int, default=8, help="objects vmapped in one sampling call")
    p.add_argument("--schedules", nargs="+", default=list(DEFAULT_SCHEDULES),
                   help="schedules to compare unguided (the first is the reference of the paired differences)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0],
                   help="key sets of the unguided comparison (each: its own clouds and keys); the differences "
                        "pool every (seed, object) pair; the task metric uses the first")
    p.add_argument("--demos", default=None, help="demo set directory: also score the task metric (guided, 1 grasp)")
    p.add_argument("--task-schedules", nargs="+", default=None,
                   help="schedules of the task metric (default: --schedules; the first is the reference)")
    p.add_argument("--demo-seed", type=int, default=0)
    p.add_argument("--no-unguided", action="store_true", help="task metric only (with --demos)")
    cli.add_sim_set_argument(p)
    p.add_argument("--out", default="experiments/results/eval_fewstep.json")
    p.add_argument("--report", default=None, help="markdown table path (default: next to --out)")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh when --out holds a result of other settings (default: refuse)")
    args = p.parse_args(argv)
    if args.task_schedules is not None and not args.demos:
        p.error("--task-schedules needs --demos")
    if args.no_unguided and not args.demos:
        p.error("--no-unguided needs --demos")
    if len(set(args.seeds)) != len(args.seeds):
        p.error(f"--seeds {args.seeds}: each seed once")
    for flag in ("schedules", "task_schedules"):
        specs = getattr(args, flag) or []
        if len(set(specs)) != len(specs):
            p.error(f"--{flag.replace('_', '-')}: each schedule once")
    return args


def sample_all(fn, params, clouds, keys, knobs, per_call):
    """Unguided grasps of every object: (O, G, 4, 4) NumPy, and the sampling seconds (compile excluded)."""
    batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, None, None, None)))
    tgt, gk = sampling.identity_target(), guidance.default_knobs()
    out, secs = [], 0.0
    for s in tqdm(range(0, len(clouds), per_call), desc="sampling", leave=False):
        args = (params, jnp.asarray(clouds[s:s + per_call]), keys[s:s + per_call], knobs, tgt, gk, jnp.eye(4))
        if s == 0 or len(clouds[s:s + per_call]) != per_call:
            jax.block_until_ready(batched(*args))  # compile (first and a short last chunk)
        t = time.perf_counter()
        out.append(np.asarray(jax.block_until_ready(batched(*args))))
        secs += time.perf_counter() - t
    return np.concatenate(out), secs


def file_sha256(path: str) -> str:
    import hashlib
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def schedule_record(cfg, knobs) -> dict:
    """What a schedule string resolved to: a reused row must match it exactly."""
    return {"config": {"type": type(cfg).__name__, **dataclasses.asdict(cfg)},
            "knobs": {k: float(v) for k, v in knobs._asdict().items()}, "network_calls": sampling.num_calls(cfg)}


def load_previous(path: str, settings: dict, overwrite: bool) -> dict:
    """The result at ``path`` when it was made with ``settings`` (its rows are reused), else {}.
    A result of other settings is refused unless ``overwrite``."""
    if not os.path.exists(path):
        return {}
    from hgd_jax import files
    prev = files.read_json(path, "few-step result")
    if isinstance(prev, dict) and prev.get("settings") == settings:
        return prev
    if overwrite:
        return {}
    raise SystemExit(f"{path} holds a result of other settings (split, checkpoint, objects, grasps, points, "
                     "simulator or demo set); pass --overwrite to replace it, or another --out")


def run_settings(args):
    """What a result is comparable by (its ``settings``), the object instances, the objects and
    the simulator config of a command line."""
    from hgd_jax import sim
    from hgd_jax.train import pretrained
    path = args.params or pretrained.pretrained_path("dit")
    cats = None if args.categories == "all" else tuple(args.categories.split(","))
    inst = object_split(args.split, args.objects_per_category, cats)
    objs = [make_object(c, s) for c, s in inst]
    sim_cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(args.sim_set))
    settings = {"split": args.split, "checkpoint": os.path.relpath(path), "checkpoint_sha256": file_sha256(path),
                "labeller": "mujoco", "sim_config": sim.config_record(sim_cfg), "grasps_per_object": args.grasps,
                "points": args.points, "objects": [f"{c}_{s}" for c, s in inst],
                "demo_set": None, "demo_seed": args.demo_seed}
    if args.demos:
        from hgd_jax.demos import cases as cases_lib
        if not os.path.exists(os.path.join(args.demos, "manifest.json")):
            raise SystemExit(f"--demos {args.demos}: no demo set there (python -m experiments.make_demos, docs/tog.md)")
        settings["demo_set"] = cases_lib.demo_set_meta(args.demos)
    return json.loads(json.dumps(settings)), inst, objs, sim_cfg  # settings as they read back (tuples -> lists)


def main(argv=None) -> int:
    args = parse_args(argv)
    from hgd_jax import sim
    from hgd_jax.train import checkpoint, pretrained
    schedules = [(s, *cli.parse_schedule(s)) for s in args.schedules]
    task_schedules = ([(s, *cli.parse_schedule(s)) for s in args.task_schedules]
                      if args.task_schedules is not None else schedules)
    path = args.params or pretrained.pretrained_path("dit")
    params, model_cfg, _ = checkpoint.load_params(path)
    settings, inst, objs, sim_cfg = run_settings(args)
    dev = jax.devices()[0].device_kind
    prev = load_previous(args.out, settings, args.overwrite)
    print(f"{len(objs)} {args.split} objects x {args.grasps} grasps, {len(schedules)} schedules x "
          f"{len(args.seeds)} key sets; {dev}", file=sys.stderr)
    res = {"device": dev, "settings": settings, "seeds": list(args.seeds), "schedules": {}}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    write = lambda: atomic_write_text(args.out, json.dumps(res, indent=1))  # after every piece: a cut run keeps it
    for spec, cfg, knobs in ([] if args.no_unguided else schedules):
        record = schedule_record(cfg, knobs)
        old = prev.get("schedules", {}).get(spec, {})
        row = {**record, "seeds": dict(old.get("seeds", {})) if {k: old.get(k) for k in record} == record else {}}
        res["schedules"][spec] = row
        for seed in args.seeds:
            if str(seed) in row["seeds"]:
                continue
            clouds = np.stack([sample_surface(o, args.points, seed=[seed, i]).points for i, o in enumerate(objs)])
            keys = jax.random.split(jax.random.PRNGKey(seed), len(objs))  # one key per object, shared by all schedules
            fn = sampling.make_grasp_sampler(model_cfg, cfg, args.grasps, guided=False)
            poses, secs = sample_all(fn, params, clouds, keys, knobs, args.objects_per_call)
            outcome = np.stack([np.asarray(sim.reference_check(o, p, sim_cfg).outcome)
                                for o, p in tqdm(list(zip(objs, poses)), desc=f"checking {spec} seed {seed}",
                                                 leave=False)])
            ok = outcome == sim.SUCCESS  # (O, G)
            row["seeds"][str(seed)] = {
                "success_pct": float(ok.mean() * 100),
                "outcome_pct": {n: float((outcome == k).mean() * 100) for k, n in enumerate(sim.OUTCOME_NAMES)},
                "per_object_success_pct": [float(x) for x in ok.mean(1) * 100],
                "sampling_s_per_object": secs / len(objs)}
            print(f"{spec} seed {seed}: {row['network_calls']} calls, success {ok.mean() * 100:.1f}%, "
                  f"{secs / len(objs) * 1e3:.0f} ms/object", file=sys.stderr)
            write()
        row["seeds"] = {str(s): row["seeds"][str(s)] for s in args.seeds}  # this command's seeds, in order
    summarise_unguided(res)
    write()
    if args.demos:
        res["task"] = task_metric(args, task_schedules, params, model_cfg, sim_cfg, prev.get("task", {}),
                                  sink=lambda t: atomic_write_text(args.out, json.dumps({**res, "task": t}, indent=1)))
        write()
    write_report(res, args.report or os.path.splitext(args.out)[0] + ".md")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def summarise_unguided(res: dict) -> None:
    """Pooled figures of every unguided row, from its per-seed records: success and outcome rates
    (mean over key sets) and the paired difference to the first row over every (seed, object)
    pair, with its standard error."""
    rows = list(res["schedules"].values())
    if not rows:
        return
    pairs = lambda r: np.concatenate([r["seeds"][s]["per_object_success_pct"] for s in sorted(r["seeds"], key=int)])
    ref = pairs(rows[0])
    for r in rows:
        per_seed = list(r["seeds"].values())
        diff = pairs(r) - ref
        r["success_pct"] = float(np.mean([s["success_pct"] for s in per_seed]))
        r["outcome_pct"] = {n: float(np.mean([s["outcome_pct"][n] for s in per_seed])) for n in per_seed[0]["outcome_pct"]}
        r["minus_first_pct"] = float(diff.mean())
        r["minus_first_se_pct"] = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        r["sampling_s_per_object"] = float(np.mean([s["sampling_s_per_object"] for s in per_seed]))
        objects = res["settings"]["objects"]
        cats = sorted({o.rsplit("_", 1)[0] for o in objects})
        per_obj = np.stack([s["per_object_success_pct"] for s in per_seed])  # (S, O)
        r["per_category_success_pct"] = {c: float(per_obj[:, [o.rsplit("_", 1)[0] == c for o in objects]].mean())
                                         for c in cats}


def task_metric(args, schedules, params, model_cfg, sim_cfg, prev: dict, sink=lambda t: None) -> dict:
    """benchmark_tog's hgd_1 success for every schedule on the demo set at ``args.demos``; rows of
    ``prev`` (the same settings and key set: the first of ``--seeds``) whose schedule resolves to
    the same config are reused."""
    from hgd_jax import api, sim
    from hgd_jax.demos import cases as cases_lib
    from hgd_jax.demos import scoring
    from hgd_jax.hand.builtin import builtin_hand
    hand = builtin_hand()
    seed = args.seeds[0]
    cases, _ = cases_lib.load_cases(args.demos, args.split, 1, args.demo_seed, None, None, hand, args.points, seed)
    out = {"demo_set": cases_lib.demo_set_meta(args.demos), "num_demos": len(cases), "seed": seed, "schedules": {}}
    if prev.get("seed") != seed:  # other keys and clouds: nothing to reuse
        prev = {}
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), len(cases))  # one key per demonstration
    for spec, cfg, knobs in schedules:
        record = schedule_record(cfg, knobs)
        old = prev.get("schedules", {}).get(spec, {})
        if {k: old.get(k) for k in record} == record and len(old.get("per_demo_success", [])) == len(cases):
            out["schedules"][spec] = old
            continue
        sc = api.SampleConfig(model=model_cfg, select="best",
                              **({"sampler": cfg} if isinstance(cfg, sampler_lib.SamplerConfig) else {"schedule": cfg}))
        fn = jax.jit(api.make_sample_fn(sc, 1, 1))
        kn = api.default_knobs(**{k: float(v) for k, v in knobs._asdict().items()})
        poses = np.stack([np.asarray(fn(params, jnp.asarray(c.cloud, jnp.float32), c.hand, k, kn, hand).grasps[0])
                          for c, k in tqdm(list(zip(cases, keys)), desc=f"task {spec}", leave=False)])
        ev = scoring.evaluate(cases, poses[None], "reference", sim_cfg=sim_cfg)
        held, compliant = ev.outcome[0] == sim.SUCCESS, np.asarray(ev.compliant[0], bool)
        ok = held & compliant
        out["schedules"][spec] = {**record, "success_pct": float(ok.mean() * 100), "sim_pct": float(held.mean() * 100),
                                  "compliant_pct": float(compliant.mean() * 100),
                                  "per_demo_success": ok.astype(int).tolist(), "per_demo_held": held.astype(int).tolist(),
                                  "per_demo_compliant": compliant.astype(int).tolist()}
        print(f"task {spec}: success {ok.mean() * 100:.1f}% (sim {held.mean() * 100:.1f}%, compliant "
              f"{compliant.mean() * 100:.1f}%)", file=sys.stderr)
        sink(out)
    rows = list(out["schedules"].values())
    ref = np.asarray(rows[0]["per_demo_success"], bool)
    for r in rows:  # demonstrations only this schedule holds compliantly, and only the first
        ok = np.asarray(r["per_demo_success"], bool)
        r["only_this"], r["only_first"] = int((ok & ~ref).sum()), int((ref & ~ok).sum())
    return out


def write_report(res: dict, path: str) -> None:
    st = res["settings"]
    lines = []
    if "task" in res:
        t = res["task"]
        first = next(iter(t["schedules"]))
        lines += [f"Task metric: {t['num_demos']} {st['split']} demonstrations (demo set `{t['demo_set'].get('digest')}`), "
                  "one guided grasp each, same key per demonstration.", "",
                  f"| schedule | network calls | task success % | sim % | compliant % | only this / only `{first}` |",
                  "|---|---|---|---|---|---|"]
        for n, r in t["schedules"].items():
            lines.append(f"| `{n}` | {r['network_calls']} | {r['success_pct']:.1f} | {r['sim_pct']:.1f} | "
                         f"{r['compliant_pct']:.1f} | {r['only_this']} / {r['only_first']} |")
        lines.append("")
    if not res["schedules"]:
        atomic_write_text(path, "\n".join(lines) + "\n")
        return
    names, seeds = list(res["schedules"]), [str(s) for s in res["seeds"]]
    per_seed = " / ".join(seeds)
    lines += [f"{st['split']} split: {len(st['objects'])} objects x {st['grasps_per_object']} unguided grasps, "
              f"key sets (seeds) {per_seed}, the same for every schedule, checkpoint `{st['checkpoint']}`, "
              f"plain-MuJoCo check, {res['device']}. Differences: paired over every (seed, object) pair.", "",
              f"| schedule | network calls | simulated success % (seed {per_seed}) | mean | minus `{names[0]}` (SE), "
              f"points | collision % | no contact % | slipped % | ms per object |",
              "|---|---|---|---|---|---|---|---|---|"]
    for n, r in res["schedules"].items():
        o = r["outcome_pct"]
        by_seed = " / ".join(f"{r['seeds'][s]['success_pct']:.1f}" for s in seeds)
        lines.append(f"| `{n}` | {r['network_calls']} | {by_seed} | {r['success_pct']:.1f} | {r['minus_first_pct']:+.1f} "
                     f"({r['minus_first_se_pct']:.1f}) | {o['collision']:.1f} | {o['no_contact']:.1f} | "
                     f"{o['slipped']:.1f} | {r['sampling_s_per_object'] * 1e3:.0f} |")
    cats = list(res["schedules"][names[0]]["per_category_success_pct"])
    lines += ["", "| category | " + " | ".join(f"`{n}`" for n in names) + " |", "|---|" + "---|" * len(names)]
    for c in cats:
        lines.append(f"| {c} | " + " | ".join(f"{res['schedules'][n]['per_category_success_pct'][c]:.0f}"
                                               for n in names) + " |")
    atomic_write_text(path, "\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
