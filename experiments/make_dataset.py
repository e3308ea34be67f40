"""Build the grasp dataset: procedural objects -> antipodal candidates -> MJX labels -> npz shards.

CPU smoke size (the default: 1 object per category, 32 candidates each, labelled by plain
MuJoCo on a CPU-only machine, by MJX when JAX sees a GPU)::

    python -m experiments.make_dataset --out data/grasps_cpu

Full size on the GPU (see docs/data.md)::

    python -m experiments.make_dataset --out data/grasps_full --labeller mjx --split train \
        --objects-per-category 64 --grasps-per-object 2000 --objects-per-chunk 32 --sim-chunk-size 4096 --workers 12

and the same with ``--split val --objects-per-category 8`` and ``--split test
--objects-per-category 16`` into the same ``--out`` (split and count are not part of the
config, so the runs share one manifest).

Resumable: re-running with the same settings skips objects already in the manifest.
``--acronym DIR --mesh-root DIR`` converts ACRONYM .h5 files into the same shard format.

World mode (``--world``, docs/labels.md): the world's objects (``hgd_jax.objects.world``; the
procedural objects behind the same interface while it is absent, or with ``--world-source
procedural``) in shards of ``--shard-objects`` consecutive objects of ``object_specs(split)``
(shard i: objects [i*K, (i+1)*K)), each with all its ``--candidates-per-object`` antipodal
candidates and their outcome codes, failures included, 17 bytes per grasp
(``hgd_jax.data.label_shards``)::

    python -m experiments.make_dataset --world --out data/labels --split train --labeller mjx \
        --shard-objects 16 --candidates-per-object 1024 --budget-s 480 --workers 14

``--budget-s`` stops taking new shards when the next one (estimated from this run's mean shard
time) would end after that many seconds; the shard under way is finished.  Re-running skips
shards finished in --out (file hash checked) or listed in a ``--skip-manifest``.  Shard i
belongs to process i mod P: ``--process-id I --num-processes P`` (e.g. one process per GPU) or
``--distributed`` (``jax.distributed.initialize`` with ``--coordinator-address``; flags default
to $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES, $JAX_PROCESS_ID); each process writes
manifest-p<I>.json, and ``--merge [FOLDER ...]`` unions them (and other runs' folders, whose
shards it copies) into manifest.json.  ``--compact-from FOLDER --out DIR [--max-successes N]``
writes the training copy of a label folder (successes only, at most N an object,
``label_shards.compact``): what a lent machine carries for the score network.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os
import sys

from tqdm import tqdm

from experiments import cli
from hgd_jax.data.dataset import DatasetWriter
from hgd_jax.data.generate import (GeometricLabeller, MujocoLabeller, SimLabeller, label_procedural,
                                   prepare_procedural)
from hgd_jax.data.label_shards import DEFAULT_LADDER, SHARD_ORDERS
from hgd_jax.objects.antipodal import default_config as antipodal_config
from hgd_jax.objects.procedural import SPLITS, categories, make_object, object_name, object_split


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None,
                   help="dataset directory (created; resumed if it exists); default data/grasps_cpu, "
                        "data/labels with --world")
    p.add_argument("--split", default="train",
                   help=f"procedural mode: one of {', '.join((*SPLITS, 'all'))}; --world: a split of the world "
                        "(train, val, test, val_families, test_families, real_val)")
    p.add_argument("--objects-per-category", type=int, default=1)
    p.add_argument("--categories", default="all", help="comma-separated category names, or 'all'")
    p.add_argument("--grasps-per-object", type=int, default=32, help="antipodal candidates per object")
    p.add_argument("--cloud-points", type=int, default=2048, help="surface points stored per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--labeller", default="auto", choices=("auto", "mjx", "mujoco", "geometric"),
                   help="mjx: batched MJX check (GPU); mujoco: the same protocol in plain MuJoCo (CPU, no "
                        "compilation); auto: mjx if JAX has a GPU, else mujoco; geometric: physics-free "
                        "heuristic for smoke tests")
    p.add_argument("--objects-per-chunk", type=int, default=4, help="objects labelled by one compiled checker")
    p.add_argument("--sim-chunk-size", type=int, default=None, help="grasps per vmapped simulator call")
    cli.add_sim_set_argument(p, "the manifest")
    p.add_argument("--workers", type=int, default=1,
                   help="processes preparing candidates and clouds (ahead of the simulator); 1 = in-process")
    p.add_argument("--overwrite", action="store_true", help="discard an existing manifest with other settings")
    p.add_argument("--verify", action="store_true", help="re-hash finished shards before skipping them")
    p.add_argument("--acronym", default=None, help="directory of ACRONYM .h5 files to convert instead")
    p.add_argument("--mesh-root", default=None, help="ACRONYM mesh root (with --acronym)")
    w = p.add_argument_group("world mode (--world): compact labelled shards, docs/labels.md")
    w.add_argument("--world", action="store_true",
                   help="label the world's objects into shards of --shard-objects objects each")
    w.add_argument("--world-source", default="auto", choices=("auto", "world", "procedural"),
                   help="auto: hgd_jax.objects.world when it exists, else the procedural objects "
                        "(320 per category in train, 32 in val and test)")
    w.add_argument("--shard-objects", type=int, default=16,
                   help="objects per shard K: shard i holds objects [i*K, (i+1)*K) of object_specs(split)")
    w.add_argument("--candidates-per-object", type=int, default=1024,
                   help="antipodal candidates drawn per object (all labelled and kept, failures included)")
    w.add_argument("--budget-s", type=float, default=None,
                   help="seconds for this run: no new shard starts when this run's mean shard time says it "
                        "would end later (the shard under way is finished); default: no limit")
    w.add_argument("--max-shards", type=int, default=None, help="label at most this many shards")
    w.add_argument("--order", default="increasing", choices=SHARD_ORDERS,
                   help="the order of this process's shards: increasing, or spread (every prefix spans the "
                        "split, so a short run covers every family; the shards and their owners are the same)")
    w.add_argument("--skip-manifest", action="append", default=[], metavar="MANIFEST",
                   help="a label manifest (e.g. of earlier runs, carried without its shards) whose shards "
                        "are skipped; repeatable; a path that does not exist is ignored")
    w.add_argument("--pad-layout", default="/".join(",".join(map(str, lay)) for lay in DEFAULT_LADDER),
                   help="mjx: a ladder of layouts, '/'-separated geoms per kind (box,sphere,capsule,convex); "
                        "each object is checked padded to the first that holds it, so a run compiles once "
                        "per layout and small objects pay few contact pairs (default %(default)s); one "
                        "layout pads every object to it; 'none': each shard's own union layout")
    w.add_argument("--round-shards", type=int, default=1,
                   help="shards labelled together in one labeller call, so that every layout of the ladder "
                        "gets full groups of objects (e.g. 4 on a GPU); the budget is checked per round")
    w.add_argument("--process-id", type=int, default=_env_int("JAX_PROCESS_ID", 0),
                   help="this process's index I (takes shards i with i %% P == I) [$JAX_PROCESS_ID]")
    w.add_argument("--num-processes", type=int, default=_env_int("JAX_NUM_PROCESSES", 1),
                   help="process count P [$JAX_NUM_PROCESSES]")
    w.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize(--coordinator-address, --num-processes, --process-id) and "
                        "take index and count from jax.process_index() / jax.process_count()")
    w.add_argument("--coordinator-address", default=os.environ.get("JAX_COORDINATOR_ADDRESS"),
                   help="host:port of process 0 (with --distributed) [$JAX_COORDINATOR_ADDRESS]")
    w.add_argument("--merge", nargs="*", default=None, metavar="FOLDER",
                   help="merge the manifests of --out (and of these folders, copying their shards) into "
                        "--out/manifest.json, then exit")
    w.add_argument("--compact-from", default=None, metavar="FOLDER",
                   help="write into --out a training copy of the label folder FOLDER (its manifest's shards with "
                        "only successes, at most --max-successes an object), then exit")
    w.add_argument("--max-successes", type=int, default=256, help="successes kept per object by --compact-from")
    w.add_argument("--stats-out", default=None, help="write the run's counts and label rate (JSON) here")
    args = p.parse_args(argv)
    if args.compact_from is not None and args.merge is not None:
        p.error("--compact-from and --merge exclude each other")
    if args.max_successes < 1:
        p.error(f"--max-successes must be >= 1, got {args.max_successes}")
    if args.compact_from is not None and args.out is None:
        p.error("--compact-from needs --out (the folder of the copy)")
    if args.out is None:
        args.out = "data/labels" if (args.world or args.merge is not None) else "data/grasps_cpu"
    if not args.world and args.merge is None and args.split not in (*SPLITS, "all"):
        p.error(f"--split must be one of {', '.join((*SPLITS, 'all'))} without --world, got {args.split!r}")
    return args


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name, "")
    return int(v) if v.strip() else default


def make_labeller(args, padded: bool = False):
    """The labeller of ``args.labeller``; ``padded``: for world shards, MJX padded to one compile
    (``--pad-layout``)."""
    if args.labeller == "geometric":
        return GeometricLabeller()
    import jax

    import hgd_jax.sim as sim
    from hgd_jax.sim import cpu_deadlock

    kind = args.labeller
    if kind == "auto":
        kind = "mujoco" if jax.default_backend() == "cpu" else "mjx"
    over = dict(args.sim_set or [])
    if args.sim_chunk_size is not None:
        over["chunk_size"] = args.sim_chunk_size
    if kind == "mjx":
        cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(over))  # 128 on an affected CPU
        if padded and args.pad_layout != "none":
            from hgd_jax.data.label_shards import PaddedSimLabeller, parse_ladder

            return PaddedSimLabeller(cfg, objects_per_call=args.shard_objects, layouts=parse_ladder(args.pad_layout))
        return SimLabeller(cfg)
    return MujocoLabeller(sim.default_config(**over))


def run_acronym(args) -> dict:
    from hgd_jax.data.acronym import acronym_files, load_acronym_record

    if args.mesh_root is None:
        raise SystemExit("--acronym needs --mesh-root")
    files = acronym_files(args.acronym)
    cfg = {"source": "acronym", "cloud_points": args.cloud_points, "seed": args.seed}
    w = DatasetWriter(args.out, cfg, overwrite=args.overwrite, verify=args.verify)
    todo = [f for f in files if not w.done(os.path.splitext(os.path.basename(f))[0])]
    for i, f in enumerate(tqdm(todo, desc="acronym", unit="obj")):
        w.add(load_acronym_record(f, args.mesh_root, args.cloud_points, seed=[args.seed, i])[0])
    return w.manifest


def _layout(category: str, seed: int) -> tuple:
    """Primitive counts per kind and hull sizes: objects alike in this pad to one small sim layout."""
    o = make_object(category, seed)
    kinds = tuple(sum(p.kind == k for p in o.primitives) for k in ("box", "sphere", "capsule", "convex"))
    return kinds, tuple(sorted(len(p.vertices) for p in o.primitives if p.kind == "convex"))


def run(args) -> dict:
    """Generate (or resume) the dataset described by `args`; returns the manifest."""
    if args.acronym is not None:
        return run_acronym(args)
    cats = categories() if args.categories == "all" else tuple(c.strip() for c in args.categories.split(","))
    splits = SPLITS if args.split == "all" else (args.split,)
    instances = [cs for s in splits for cs in object_split(s, args.objects_per_category, cats)]
    labeller = make_labeller(args)
    anti = antipodal_config()
    cfg = {"source": "procedural", "grasps_per_object": args.grasps_per_object, "cloud_points": args.cloud_points,
           "seed": args.seed, "antipodal": dataclasses.asdict(anti), **labeller.settings()}
    w = DatasetWriter(args.out, cfg, overwrite=args.overwrite, verify=args.verify)
    todo = [(c, s) for c, s in instances if not w.done(object_name(c, s))]
    todo.sort(key=lambda cs: (_layout(*cs), cs))  # same-structure objects share a compiled checker
    skipped = len(instances) - len(todo)
    bar = tqdm(total=len(instances), initial=skipped, desc="objects", unit="obj")
    n = max(1, args.objects_per_chunk)
    chunks = [todo[i:i + n] for i in range(0, len(todo), n)]
    prep = functools.partial(prepare_procedural, grasps_per_object=args.grasps_per_object,
                             cloud_points=args.cloud_points, seed=args.seed, antipodal=anti)
    pool = (concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"))
            if args.workers > 1 and len(todo) > 1 else None)
    try:
        ahead = [pool.submit(prep, cs) for cs in chunks[0]] if pool and chunks else None
        for k, chunk in enumerate(chunks):
            prepared = None
            if pool:
                prepared = [f.result() for f in ahead]
                if k + 1 < len(chunks):  # prepare the next chunk while this one is simulated
                    ahead = [pool.submit(prep, cs) for cs in chunks[k + 1]]
            for rec in label_procedural(chunk, labeller, args.grasps_per_object, args.cloud_points, args.seed,
                                        anti, prepared=prepared):
                w.add(rec)
                bar.update(1)
            m = w.manifest
            bar.set_postfix(grasps=m["num_grasps"], success=f"{m['num_success'] / max(1, m['num_grasps']):.2f}")
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
        bar.close()
    return w.manifest


def process_identity(args) -> tuple[int, int]:
    """(process index, process count) of this run; --distributed initialises jax.distributed."""
    if args.distributed:
        import jax

        if not args.coordinator_address:
            raise SystemExit("--distributed needs --coordinator-address (or $JAX_COORDINATOR_ADDRESS)")
        jax.distributed.initialize(coordinator_address=args.coordinator_address, num_processes=args.num_processes,
                                   process_id=args.process_id)
        return jax.process_index(), jax.process_count()
    return args.process_id, args.num_processes


def run_world(args) -> dict:
    """Label (or resume) world shards of ``args.split`` into ``args.out``; returns the run's stats."""
    import json

    from hgd_jax.atomic import atomic_write_text
    from hgd_jax.data import label_shards as ls

    if args.compact_from is not None:
        m = ls.compact(args.compact_from, args.out, args.max_successes, seed=args.seed)
        return {"compacted": True, "num_shards": m["num_shards"], "num_grasps": m["num_grasps"],
                "num_success": m["num_success"], "bytes": m["bytes"]}
    if args.merge is not None:
        m = ls.merge(args.out, args.merge)
        return {"merged": True, "num_shards": m["num_shards"], "num_grasps": m["num_grasps"],
                "num_success": m["num_success"], "bytes": m["bytes"], "rejected": len(m["rejected"])}
    index, count = process_identity(args)
    config = ls.default_config(shard_objects=args.shard_objects, candidates_per_object=args.candidates_per_object,
                               seed=args.seed, world=args.world_source)
    labeller = make_labeller(args, padded=True)
    skip = [p for p in args.skip_manifest if os.path.isfile(p)]
    r = ls.label_split(args.out, args.split, labeller, config, process_index=index, process_count=count,
                       budget_s=args.budget_s, skip=skip, max_shards=args.max_shards, workers=args.workers,
                       round_shards=args.round_shards, order=args.order)
    if count == 1:
        ls.merge(args.out)
    new = [e for e in r.manifest["shards"] if e["split"] == args.split and e["index"] in set(r.labelled)]
    later = new[1:]  # the first shard of a run compiles
    steady_s = sum(e["label_seconds"] for e in later)
    stats = {"split": args.split, "world": r.manifest["world"], "world_version": r.manifest["world_version"],
             "labeller": labeller.name, "settings_hash": r.manifest["settings_hash"], "process_index": index,
             "process_count": count, "shards_labelled": r.labelled, "shards_skipped": len(r.skipped),
             "shards_remaining": len(r.remaining), "stopped_by_budget": r.stopped_by_budget, "grasps": r.grasps,
             "successes": int(sum(e["num_success"] for e in new)), "bytes": int(sum(e["bytes"] for e in new)),
             "seconds": r.seconds, "label_seconds": r.label_seconds,
             "first_shard_seconds": new[0]["seconds"] if new else None,
             "trials_per_s": r.grasps / r.label_seconds if r.label_seconds > 0 else None,
             "trials_per_s_after_first": (sum(e["num_grasps"] for e in later) / steady_s) if steady_s > 0 else None,
             "grasps_per_s_wall": r.grasps / r.seconds if r.seconds > 0 else None,
             "bytes_per_grasp": (sum(e["bytes"] for e in new) / r.grasps) if r.grasps else None,
             "shard_objects": args.shard_objects, "candidates_per_object": args.candidates_per_object,
             "workers": args.workers, "pad_layout": args.pad_layout, "round_shards": args.round_shards,
             "budget_s": args.budget_s}
    if args.stats_out:
        atomic_write_text(args.stats_out, json.dumps(stats, indent=1))
    return stats


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.world or args.merge is not None or args.compact_from is not None:
        s = run_world(args)
        if s.get("compacted"):
            print(f"{args.out}/manifest.json: {s['num_shards']} shards, {s['num_grasps']} successful grasps, "
                  f"{s['bytes'] / 1e6:.1f} MB", file=sys.stderr)
        elif s.get("merged"):
            print(f"{args.out}/manifest.json: {s['num_shards']} shards, {s['num_grasps']} grasps, "
                  f"{s['rejected']} rejected", file=sys.stderr)
        else:
            rate = s["trials_per_s"]
            print(f"{args.out}: {len(s['shards_labelled'])} shards labelled, {s['shards_skipped']} skipped, "
                  f"{s['shards_remaining']} left; {s['grasps']} grasps, {s['successes']} successful"
                  + (f", {rate:.1f} trials/s in the labeller" if rate else ""), file=sys.stderr)
        return 0
    m = run(args)
    print(f"{args.out}: {m['num_objects']} objects, {m['num_grasps']} grasps, {m['num_success']} successful; "
          f"content hash {m['content_hash'][:16]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
