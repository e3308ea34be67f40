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
from hgd_jax.objects.antipodal import default_config as antipodal_config
from hgd_jax.objects.procedural import SPLITS, categories, make_object, object_name, object_split


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="data/grasps_cpu", help="dataset directory (created; resumed if it exists)")
    p.add_argument("--split", default="train", choices=(*SPLITS, "all"))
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
    return p.parse_args(argv)


def make_labeller(args):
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
        return SimLabeller(sim.default_config(**cpu_deadlock.with_safe_chunk(over)))  # 128 on an affected CPU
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


def main(argv=None) -> int:
    args = parse_args(argv)
    m = run(args)
    print(f"{args.out}: {m['num_objects']} objects, {m['num_grasps']} grasps, {m['num_success']} successful; "
          f"content hash {m['content_hash'][:16]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
