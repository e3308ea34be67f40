"""Grasp-trial throughput of the MJX grasp check, and MJX-vs-plain-MuJoCo agreement.

    python -m benchmarks.sim_throughput                     # CPU: small defaults (< ~2 min)
    python -m benchmarks.sim_throughput --batch-sizes 1024 4096 8192 --grid 100x100 \\
        --agree-grasps 300                                 # GPU

Trials per second = grasps / wall time of ``checker.check`` (after a warm-up call that
compiles that chunk size).  ``check`` prescreens: grasps whose open hand already penetrates
the object (``collision``, decided by one ``mjx.forward``) skip the protocol, so trials/s
depends on the grasps' collision share, which each row records (``collision_share``), with
``protocol_runs_per_s`` (the grasps that ran the whole 325-step protocol, per second);
``--compare-full`` also times each batch with ``prescreen=False``.  The grid run times
checking O objects x G grasps twice (random boxes - the primitive fast path - unless
--objects mixed, or --objects padded:B,S,C,H, the layout label shards are padded to): the
first call, which compiles again when its chunk is of a new shape, and a second, warm one (``seconds_warm``, and ``trials_per_s`` from it); ``--skip-grid``
leaves it out.  Agreement runs the same grasps through MJX and ``reference_check`` (plain
MuJoCo, CPU): spread-out grasps (``scenes.spread_grasps``) on ``scenes.demo_objects('mixed')``
and antipodal candidates on thin procedural objects (``--agree-thin``), reported per set.
``--set FIELD=VALUE`` overrides :class:`hgd_jax.sim.SimConfig` fields.  Writes JSON to --out.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import time

import jax
import mujoco
import numpy as np

from hgd_jax import atomic, sim
from hgd_jax import objects as objects_lib
from hgd_jax.objects import procedural
from hgd_jax.sim import scenes
from experiments.cli import add_sim_set_argument


def _device_name() -> str:
    d = jax.devices()[0]
    kind = d.device_kind if d.platform != "cpu" else "cpu"
    return re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-")


def _grid(s: str) -> tuple[int, int]:
    o, g = s.lower().split("x")
    return int(o), int(g)


def objects_arg(text: str) -> str:
    """argparse ``type=`` of ``--objects``: boxes, mixed or padded:B,S,C,H (geoms per kind)."""
    if text in ("boxes", "mixed"):
        return text
    kind, _, counts = text.partition(":")
    try:
        layout = tuple(int(c) for c in counts.split(","))
        if kind != "padded" or len(layout) != 4 or min(layout) < 0 or max(layout) == 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected boxes, mixed or padded:B,S,C,H (4 non-negative counts, not all 0), got {text!r}") from None
    return text


def throughput_objects(spec: str, n: int) -> list:
    """``n`` objects of ``--objects``: random boxes or mixed demo objects (``scenes.demo_objects``),
    or ``padded:B,S,C,H``: the labeller's two padding objects of that layout
    (:func:`hgd_jax.data.label_shards.padding_objects`: B boxes, S spheres, C capsules, H hulls
    of 42 / 40 vertices) in turn, i.e. what every grasp of a padded label shard pays."""
    if not spec.startswith("padded:"):
        return scenes.demo_objects(n, seed=1, kind=spec)
    from hgd_jax.data.label_shards import padding_objects
    pads = padding_objects(tuple(int(c) for c in spec.partition(":")[2].split(",")))
    return [pads[i % len(pads)] for i in range(n)]


def throughput(args, cfg, sink=lambda part: None) -> dict:
    """Trials/s per batch size, then the OBJECTSxGRASPS grid's wall time.  `sink` gets the
    partial result after each row, so a run cut short still leaves its finished rows."""
    n_obj, n_grasp = _grid(args.grid)
    objs = throughput_objects(args.objects, n_obj)
    print(f"  building the checker of {len(objs)} objects ({args.objects})", flush=True)  # a cut log says which phase ran
    t0 = time.perf_counter()
    checker = sim.make_checker(objs, cfg)
    build_s = time.perf_counter() - t0
    print(f"  built in {build_s:.1f} s; layout {list(checker.layout.counts)}", flush=True)
    pool = np.concatenate([scenes.spread_grasps(o, n_grasp, seed=i) for i, o in enumerate(objs)])
    pool_idx = np.repeat(np.arange(n_obj), n_grasp)
    rows = []
    part = dict(objects=args.objects, n_objects=n_obj, build_s=build_s, rows=rows)
    for b in args.batch_sizes:
        sel = np.arange(b * args.repeats) % len(pool)
        print(f"  batch {b}: compiling and running once", flush=True)
        t0 = time.perf_counter()
        checker.check(pool_idx[sel], pool[sel], chunk_size=b)  # compile the chunk sizes the timed calls use
        compile_s = time.perf_counter() - t0  # compile + one run
        print(f"  batch {b}: compiled and ran in {compile_s:.1f} s; timing", flush=True)
        for prescreen in (True, False) if args.compare_full else (True,):
            if not prescreen:  # its chunk (b) may not be among those the prescreened warm-up compiled
                checker.check(pool_idx[sel[:b]], pool[sel[:b]], chunk_size=b, prescreen=False)
            t0 = time.perf_counter()
            res = checker.check(pool_idx[sel], pool[sel], chunk_size=b, prescreen=prescreen)
            dt = time.perf_counter() - t0
            free = int((res.outcome != sim.COLLISION).sum())
            rows.append(dict(batch=b, prescreen=prescreen, grasps=len(sel), seconds=dt, trials_per_s=len(sel) / dt,
                             protocol_runs_per_s=(free if prescreen else len(sel)) / dt,
                             collision_share=1.0 - free / len(sel), compile_s=compile_s,
                             outcomes=np.bincount(res.outcome, minlength=5).tolist()))
            print(f"  batch {b:6d}{'' if prescreen else ' (no prescreen)'}: {len(sel) / dt:10.1f} trials/s  "
                  f"({len(sel)} grasps in {dt:.2f} s, {100 * (1 - free / len(sel)):.0f} % collisions, "
                  f"compile {compile_s:.1f} s)", flush=True)
            sink(part)
    out = dict(objects=args.objects, n_objects=n_obj, layout=list(checker.layout.counts), build_s=build_s,
               contacts_per_env=checker.n_contacts, rows=rows, grid=None)
    if args.skip_grid:  # the grid's objects x grasps are still the pool the batches draw from
        return out
    best = max((r for r in rows if r["prescreen"]), key=lambda r: r["trials_per_s"])["batch"]
    t0 = time.perf_counter()
    res = checker.check(pool_idx, pool, chunk_size=best)
    grid_s = time.perf_counter() - t0  # what a first call costs: a chunk of a new shape compiles
    t0 = time.perf_counter()
    checker.check(pool_idx, pool, chunk_size=best)
    grid_warm_s = time.perf_counter() - t0
    print(f"  grid {n_obj} objects x {n_grasp} grasps: {grid_s:.2f} s first call, {grid_warm_s:.2f} s again "
          f"(chunk {best})", flush=True)
    out["grid"] = dict(n_objects=n_obj, n_grasps=n_grasp, chunk=best, seconds=grid_s,
                       seconds_warm=grid_warm_s, trials_per_s=n_obj * n_grasp / grid_warm_s,
                       outcomes=np.bincount(res.outcome, minlength=5).tolist())
    return out


def agreement_objects(n_mixed: int, thin: list[str]) -> tuple[list, list[str]]:
    """The agreement set: ``n_mixed`` demo objects (box, heavy bar, sphere, capsule, mug, cone)
    and one validation-split procedural object per ``thin`` category (pen, pincer, ...: thin,
    light parts, where MJX and plain MuJoCo part most: docs/sim.md, agreement tables);
    -> (objects, set names)."""
    objs = scenes.demo_objects(n_mixed, seed=2, kind="mixed") if n_mixed else []
    val = procedural.SPLIT_SEED_OFFSET["val"]
    objs += [procedural.make_object(c, val + i) for i, c in enumerate(thin)]
    return objs, ["mixed"] * n_mixed + ["thin"] * len(thin)


def agreement(args, cfg, ref_cfg=None) -> dict:
    """MJX (``cfg``) against plain MuJoCo (``ref_cfg``, default ``cfg``) on the same grasps:
    spread-out grasps (:func:`scenes.spread_grasps`) on the mixed objects, antipodal
    candidates (as the training data's) on the thin ones."""
    ref_cfg = ref_cfg or cfg
    thin = [c for c in args.agree_thin.split(",") if c]
    objs, sets = agreement_objects(args.agree_objects, thin)
    per = max(1, args.agree_grasps // len(objs))
    poses = [scenes.spread_grasps(o, per, seed=100 + i) if s == "mixed" else
             objects_lib.sample_antipodal(o, per, seed=100 + i).poses[:per] for i, (o, s) in enumerate(zip(objs, sets))]
    print(f"  agreement: building the MJX checker of {len(objs)} objects", flush=True)
    checker = sim.make_checker(objs, cfg)
    idx = np.concatenate([np.full(len(p), i) for i, p in enumerate(poses)])
    print(f"  agreement: MJX on {len(idx)} grasps (compile included)", flush=True)
    t0 = time.perf_counter()
    mjx_out = checker.check(idx, np.concatenate(poses), chunk_size=min(args.agree_chunk, len(idx))).outcome
    mjx_s = time.perf_counter() - t0
    print(f"  agreement: MJX took {mjx_s:.1f} s; plain MuJoCo next", flush=True)
    t0 = time.perf_counter()
    ref_out = np.concatenate([sim.reference_check(o, p, ref_cfg).outcome for o, p in zip(objs, poses)])
    ref_s = time.perf_counter() - t0
    conf = np.zeros((5, 5), int)
    np.add.at(conf, (ref_out, mjx_out), 1)
    same = mjx_out == ref_out
    per_obj = {o.name: float(np.mean(same[idx == i])) for i, o in enumerate(objs)}
    in_set = np.array(sets)[idx]
    per_set = {s: dict(n_grasps=int(np.sum(in_set == s)), agreement=float(np.mean(same[in_set == s])))
               for s in dict.fromkeys(sets)}
    agree = float(np.mean(same))
    print(f"  MJX vs MuJoCo: {agree * 100:.1f} % of {len(idx)} grasps on {len(objs)} objects agree ("
          + ", ".join(f"{s} {100 * v['agreement']:.1f} % of {v['n_grasps']}" for s, v in per_set.items()) + ")",
          flush=True)
    print("  confusion (rows MuJoCo, cols MJX; " + ", ".join(sim.OUTCOME_NAMES) + "):")
    for r in conf:
        print("   ", " ".join(f"{v:5d}" for v in r))
    return dict(n_grasps=int(len(idx)), n_objects=len(objs), agreement=agree, confusion=conf.tolist(),
                per_set=per_set, per_object=per_obj, mjx_seconds_incl_compile=mjx_s, reference_seconds=ref_s,
                reference_config="default" if ref_cfg == sim.default_config() else "same as MJX",
                reference_trials_per_s=len(idx) / ref_s)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cpu = jax.devices()[0].platform == "cpu"
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 32] if cpu else [256, 1024, 4096, 8192])
    ap.add_argument("--repeats", type=int, default=2, help="timed grasps = batch * repeats")
    ap.add_argument("--grid", default="4x16" if cpu else "100x100", help="OBJECTSxGRASPS for the wall-time run")
    ap.add_argument("--objects", type=objects_arg, default="boxes",
                    help="boxes (random boxes: the primitive fast path), mixed (demo objects of every kind) or "
                         "padded:B,S,C,H (the label shards' padding objects: geoms per kind, e.g. padded:5,1,12,16)")
    ap.add_argument("--agree-grasps", type=int, default=0 if cpu else 300)
    ap.add_argument("--agree-objects", type=int, default=6, help="mixed demo objects in the agreement set")
    ap.add_argument("--agree-thin", default="pen,pincer,toothbrush,wrench",
                    help="categories of the thin procedural objects (validation split) in the agreement set")
    ap.add_argument("--agree-chunk", type=int, default=64 if cpu else 512)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--skip-grid", action="store_true", help="batch rows only (no grid wall-time run)")
    ap.add_argument("--compare-full", action="store_true",
                    help="also time every batch with prescreen=False (every grasp, collisions too, through the "
                         "whole protocol): the ratio on the same card")
    add_sim_set_argument(ap, "the JSON (the whole config)")
    ap.add_argument("--reference-default", action="store_true",
                    help="run the plain-MuJoCo reference with the default config while MJX uses --set's: "
                         "does a cheaper MJX setting still agree with the default protocol?")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = sim.default_config(**dict(args.sim_set))
    dev = _device_name()
    out = args.out or os.path.join("benchmarks", "results", f"sim-throughput-{dev}.json")
    print(f"device {jax.devices()[0]} ({dev}); jax {jax.__version__}, mujoco {mujoco.__version__}; "
          f"{cfg.n_ticks(cfg.close_time) * cfg.substeps + cfg.n_ticks(cfg.lift_time + cfg.shake_time + cfg.hold_time) * cfg.substeps}"
          f" steps of {cfg.timestep * 1e3:g} ms per trial", flush=True)
    report = dict(device=dev, device_str=str(jax.devices()[0]), jax=jax.__version__, mujoco=mujoco.__version__,
                  python=platform.python_version(), cpu_count=os.cpu_count(),
                  config=sim.config_record(cfg))
    save = lambda: atomic.atomic_write_text(out, json.dumps(report, indent=1))  # after each part
    if not args.skip_throughput:
        def save_part(part):
            report["throughput"] = part
            save()
        report["throughput"] = throughput(args, cfg, save_part)
        save()
    if args.agree_grasps > 0:
        report["agreement"] = agreement(args, cfg, sim.default_config() if args.reference_default else cfg)
    save()
    if "throughput" in report:
        print("\n| batch | prescreen | trials/s | protocol runs/s | collisions | grasps | seconds |\n"
              "|---|---|---|---|---|---|---|")
        for r in report["throughput"]["rows"]:
            print(f"| {r['batch']} | {'yes' if r['prescreen'] else 'no'} | {r['trials_per_s']:.1f} | "
                  f"{r['protocol_runs_per_s']:.1f} | {100 * r['collision_share']:.0f} % | {r['grasps']} | "
                  f"{r['seconds']:.2f} |")
        g = report["throughput"]["grid"]
        if g:
            print(f"| grid {g['n_objects']}x{g['n_grasps']} | - | {g['trials_per_s']:.1f} | - | - | "
                  f"{g['n_objects'] * g['n_grasps']} | {g['seconds_warm']:.2f} (first call {g['seconds']:.2f}) |")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
