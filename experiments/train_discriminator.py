"""Train the grasp discriminator on labelled grasps and evaluate it on held-out objects.

CPU run (docs/tog.md, "Grasp discriminator"): a few thousand MuJoCo-labelled world grasps,
every 340th training object and every 64th validation object::

    nice -n 10 python -m experiments.make_dataset --world --split train --labeller mujoco --shard-objects 1 \
        --candidates-per-object 96 --num-processes 340 --process-id 0 --out data_cache/disc_labels
    nice -n 10 python -m experiments.make_dataset --world --split val --labeller mujoco --shard-objects 1 \
        --candidates-per-object 96 --num-processes 64 --process-id 0 --out data_cache/disc_labels
    python -m experiments.make_dataset --merge --out data_cache/disc_labels
    nice -n 10 python -m experiments.train_discriminator --labels data_cache/disc_labels --model small \
        --steps 3000 --grasps-per-object 16 --out runs/discriminator-cpu --result experiments/results/discriminator-cpu.json

GPU (the world's label shards, docs/labels.md)::

    python -m experiments.train_discriminator --labels data/labels --eval-splits val,real_val --num-points 512 \
        --clouds-only --cloud-workers 2             # here: the clouds, once (data_cache/discriminator_clouds_512.npz)
    python -m experiments.train_discriminator --labels data/labels --eval-splits val,real_val --num-points 512 \
        --steps 20000 --steps-per-call 500 --batch-objects 64 --grasps-per-object 64 --time-limit 480 \
        --out runs/discriminator --result experiments/results/discriminator-gpu.json   # add --resume after the first call

Data: ``--labels DIR``, label shards (:func:`hgd_jax.data.label_shards.iter_label_shards`: every
antipodal candidate with its outcome code, failures included; shards labelled with
``--labeller geometric`` read the same way, success vs failure), or ``--dataset DIR``, an
object-record dataset of ``experiments.make_dataset`` (clouds stored).  Label shards carry no
clouds: each object is rebuilt from its world spec and sampled (``--num-points`` surface
points, seeded by the object id, rounded to float16: 0.12 mm), cached in ``--cloud-cache``
(:mod:`hgd_jax.data.label_records`, which ``experiments.train --labels`` shares).  Training
objects come from ``--train-split``, evaluation objects from ``--eval-splits`` (other
objects).  Label: ``outcome == success``; every failure code is a negative.

Outputs in ``--out``: ``state.npz`` (full training state after every call; ``--resume``
continues exactly), ``params.npz`` (the parameters, :func:`hgd_jax.train.discriminator.load_params`),
``log.csv``.  ``--result``: JSON with ROC-AUC (all grasps, and success against each failure
code), precision of the top-scoring grasp per object (against a random pick and the
oracle), per split, and the data and settings.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from hgd_jax.atomic import atomic_write_text
from hgd_jax.data import label_records
from hgd_jax.nn import discriminator as disc_lib
from hgd_jax.train import discriminator as train_lib


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--labels", default=None, help="label-shard folder with manifest.json (docs/labels.md)")
    src.add_argument("--dataset", default=None, help="object-record dataset folder (experiments.make_dataset)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-splits", default="val", help="comma-separated held-out splits")
    p.add_argument("--max-objects", type=int, default=None, help="at most this many training objects")
    p.add_argument("--num-points", type=int, default=1024, help="cloud points per object (the benchmark's 1024)")
    p.add_argument("--cloud-cache", default=None,
                   help="npz of object clouds, read and extended (default data_cache/discriminator_clouds_<N>.npz, "
                        "N = --num-points; '' for none)")
    p.add_argument("--cloud-workers", type=int, default=1, help="processes rebuilding objects for their clouds")
    p.add_argument("--model", choices=("default", "small"), default="default")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--steps-per-call", type=int, default=100)
    p.add_argument("--batch-objects", type=int, default=8)
    p.add_argument("--grasps-per-object", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--perturbed-fraction", type=float, default=0.25,
                   help="share of each object's grasps replaced by perturbed copies with geometric labels")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder: state.npz, params.npz, log.csv (required unless --clouds-only)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an --out that holds a run")
    p.add_argument("--time-limit", type=float, default=None, help="stop after the call that passes this many seconds")
    p.add_argument("--result", default=None, help="evaluation JSON")
    p.add_argument("--eval-only", action="store_true", help="evaluate --out/params.npz, no training")
    p.add_argument("--clouds-only", action="store_true",
                   help="build --cloud-cache for the splits and exit (e.g. here, before carrying it to a GPU)")
    args = p.parse_args(argv)
    if args.cloud_cache is None:
        args.cloud_cache = f"data_cache/discriminator_clouds_{args.num_points}.npz"
    if args.out is None and not args.clouds_only:
        p.error("--out is required (unless --clouds-only)")
    return args


# --------------------------------------------------------------------------- data


class Labelled:
    """Host arrays of one split: object ids, families, clouds (O, N, 3), grasp_object (M,),
    poses (M, 4, 4), outcome (M,) codes, outcome_names, success (M,)."""

    def __init__(self, ids, families, clouds, grasp_object, poses, outcome, outcome_names, success_code):
        self.ids, self.families = list(ids), list(families)
        self.clouds = np.asarray(clouds, np.float32)
        self.grasp_object = np.asarray(grasp_object, np.int64)
        self.poses = np.asarray(poses, np.float32)
        self.outcome = np.asarray(outcome, np.int64)
        self.outcome_names = tuple(outcome_names)
        self.success_code = int(success_code)
        self.success = self.outcome == self.success_code

    def __len__(self):
        return len(self.outcome)


def load_label_split(root: str, split: str, num_points: int, cache: dict, workers: int,
                     max_objects: int | None = None) -> Labelled | None:
    """Every labelled grasp of ``split`` in the label shards of ``root`` (None when it has none);
    clouds from ``cache`` or rebuilt (:mod:`hgd_jax.data.label_records`)."""
    entries = label_records.label_entries(root, split, missing_ok=True)
    if not entries:
        return None
    d = label_records.read_label_split(root, split, entries, max_objects=max_objects, verify=True)
    clouds = label_records.clouds_for(d.specs, d.world, num_points, cache, workers)
    return Labelled([s.object_id for s in d.specs], [s.family for s in d.specs], np.stack(clouds), d.grasp_object,
                    d.poses, d.outcome, d.outcome_names, d.success_code)


def load_dataset_split(root: str, split: str, num_points: int, max_objects: int | None = None) -> Labelled | None:
    """Every grasp of ``split`` in an object-record dataset (clouds subsampled to num_points)."""
    from hgd_jax.data.dataset import load_dataset

    recs = list(load_dataset(root, split=split))[:max_objects or None]
    if not recs:
        return None
    rng = np.random.default_rng(0)
    clouds = [r.cloud[rng.choice(len(r.cloud), num_points, replace=len(r.cloud) < num_points)] for r in recs]
    obj = np.concatenate([np.full(len(r.grasps), i) for i, r in enumerate(recs)])
    names = recs[0].outcome_names
    return Labelled([r.name for r in recs], [r.category for r in recs], np.stack(clouds), obj,
                    np.concatenate([r.grasps for r in recs]), np.concatenate([r.outcome for r in recs]),
                    names, list(names).index("success"))


# --------------------------------------------------------------------------- evaluation


def evaluate(params, model_cfg, data: Labelled) -> dict:
    """ROC-AUC and top-1 precision per object of the discriminator on ``data``."""
    score = train_lib.make_scorer(model_cfg)
    logits = np.zeros(len(data), np.float32)
    for o in range(len(data.ids)):
        sel = np.nonzero(data.grasp_object == o)[0]
        if len(sel):
            logits[sel] = score(params, data.clouds[o], data.poses[sel])
    y = data.success
    by_code = {}
    for k, name in enumerate(data.outcome_names):
        m = data.outcome == k
        if k != data.success_code and m.any():
            sel = y | m
            by_code[name] = {"n": int(m.sum()), "auc": train_lib.roc_auc(logits[sel], y[sel])}
    per_obj = [train_lib.roc_auc(logits[data.grasp_object == o], y[data.grasp_object == o])
               for o in range(len(data.ids))]
    prob = 1.0 / (1.0 + np.exp(-logits))
    return {"objects": len(data.ids), "grasps": len(data), "success_rate": 100.0 * float(y.mean()),
            "outcomes": {n: int((data.outcome == k).sum()) for k, n in enumerate(data.outcome_names)},
            "auc": train_lib.roc_auc(logits, y), "auc_vs_code": by_code,
            "auc_per_object_mean": float(np.nanmean(per_obj)) if np.isfinite(per_obj).any() else float("nan"),
            "precision_at_top1": train_lib.precision_at_top1(logits, y, data.grasp_object),
            "accuracy_at_0.5": 100.0 * float(((prob > 0.5) == y).mean()),
            "families": sorted(set(data.families))}


# --------------------------------------------------------------------------- training


def train(args, data: Labelled, model_cfg, cfg) -> tuple[dict, dict]:
    out = args.out
    os.makedirs(out, exist_ok=True)
    state_path, log_path = os.path.join(out, "state.npz"), os.path.join(out, "log.csv")
    has_run = os.path.exists(state_path) or os.path.exists(log_path)
    if has_run and not (args.resume or args.overwrite):
        raise SystemExit(f"{out} holds a run: pass --resume to continue it or --overwrite to start afresh")
    opt = train_lib.make_optimizer(cfg)
    if args.resume and os.path.exists(state_path):
        state, base_key, model_cfg, cfg, _ = train_lib.load_state(state_path)
        opt = train_lib.make_optimizer(cfg)
        wall0 = 0.0
        if os.path.exists(log_path):
            with open(log_path) as f:
                rows = list(csv.DictReader(f))
            wall0 = float(rows[-1]["wall_s"]) if rows else 0.0
    else:
        key = jax.random.PRNGKey(args.seed)
        k_init, base_key = jax.random.split(key)
        state = train_lib.init_state(k_init, model_cfg, opt)
        wall0 = 0.0
        with open(log_path, "w") as f:
            f.write("step,loss,accuracy,used,grad_norm,wall_s\n")
    dev = train_lib.make_data(data.clouds, data.grasp_object, data.poses, data.success)
    per_call = max(1, min(args.steps_per_call, args.steps))
    run = jax.jit(train_lib.make_train_chunk(model_cfg, opt, cfg, per_call))
    start = int(state.step)
    t0 = time.perf_counter()
    bar = tqdm(total=args.steps, initial=start, desc="train discriminator", unit="step")
    while int(state.step) + per_call <= args.steps:
        state, m = run(state, dev, base_key)
        m = {k: float(np.mean(np.asarray(v))) for k, v in m.items()}
        wall = wall0 + time.perf_counter() - t0
        train_lib.save_state(state_path, state, base_key, model_cfg, cfg)
        with open(log_path, "a") as f:
            f.write(f"{int(state.step)},{m['loss']:.6f},{m['accuracy']:.4f},{m['used']:.4f},"
                    f"{m['grad_norm']:.4f},{wall:.2f}\n")
        bar.update(per_call)
        bar.set_postfix(loss=f"{m['loss']:.3f}", acc=f"{m['accuracy']:.2f}")
        if args.time_limit is not None and time.perf_counter() - t0 > args.time_limit:
            break
    bar.close()
    return state.params, {"steps": int(state.step), "steps_this_call": int(state.step) - start,
                          "wall_s": time.perf_counter() - t0, "model": model_cfg, "train": cfg}


def main(argv=None) -> dict:
    args = parse_args(argv)
    cache = label_records.read_cloud_cache(args.cloud_cache, args.num_points) if args.labels else {}
    n_cache = len(cache)

    def load(split, max_objects=None):
        if args.labels:
            return load_label_split(args.labels, split, args.num_points, cache, args.cloud_workers, max_objects)
        return load_dataset_split(args.dataset, split, args.num_points, max_objects)

    t0 = time.perf_counter()
    tr = load(args.train_split, args.max_objects)
    evals = {s: load(s) for s in args.eval_splits.split(",") if s}
    if len(cache) > n_cache:
        label_records.write_cloud_cache(args.cloud_cache, cache)
    t_data = time.perf_counter() - t0
    if args.clouds_only:
        print(f"{args.cloud_cache}: {len(cache)} clouds of {args.num_points} points", file=sys.stderr)
        return {"clouds": len(cache)}
    if tr is None and not args.eval_only:
        raise SystemExit(f"no labelled grasps of split {args.train_split!r}")
    model_cfg = disc_lib.small_config() if args.model == "small" else disc_lib.default_config()
    cfg = train_lib.default_config(batch_objects=args.batch_objects, grasps_per_object=args.grasps_per_object,
                                   learning_rate=args.lr, perturbed_fraction=args.perturbed_fraction)
    params_path = os.path.join(args.out, "params.npz")
    if args.eval_only:
        params, model_cfg, _ = train_lib.load_params(params_path)
        info = {"steps": None}
    else:
        params, info = train(args, tr, model_cfg, cfg)
        model_cfg, cfg = info.pop("model"), info.pop("train")
    res = {"meta": {"command": "python -m experiments.train_discriminator " + " ".join(sys.argv[1:] if argv is None
                                                                                      else argv),
                    "backend": jax.default_backend(), "device": str(jax.devices()[0]),
                    "source": args.labels or args.dataset, "train_split": args.train_split,
                    "num_points": args.num_points, "model": model_cfg.to_dict(),
                    "num_params": disc_lib.num_params(params), "train": dataclasses.asdict(cfg),
                    "seed": args.seed, "data_seconds": t_data, **info},
           "train": None, "eval": {}}
    if not args.eval_only:
        train_lib.save_params(params_path, params, model_cfg, meta={"steps": info["steps"], "source": res["meta"]["source"]})
    if tr is not None:
        res["train"] = evaluate(params, model_cfg, tr)
    for s, d in evals.items():
        if d is not None:
            res["eval"][s] = evaluate(params, model_cfg, d)
    if args.result:
        atomic_write_text(args.result, json.dumps(res, indent=1))
    for s, r in [("train", res["train"]), *res["eval"].items()]:
        if r:
            p = r["precision_at_top1"]
            print(f"{s}: {r['objects']} objects, {r['grasps']} grasps ({r['success_rate']:.1f} % hold): AUC "
                  f"{r['auc']:.3f}, top-1 {p['top1']:.1f} % (random {p['base']:.1f} %, oracle {p['oracle']:.1f} %)",
                  file=sys.stderr)
    return res


if __name__ == "__main__":
    main()
