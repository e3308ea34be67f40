"""Train the HGDiffuser score network by denoising score matching.

Smoke run on a fresh machine (CPU, a few minutes; builds make_dataset's default dataset in
``data/grasps_cpu`` if missing, plain MuJoCo labels on a CPU)::

    python -m experiments.train

Paper-size model on the GPU (DiT depth 4, width 128, 30 gripper points, 32 objects a batch)::

    python -m experiments.train --config paper --data data/grasps_full --steps 20000 --out runs/dit
    python -m experiments.train --config paper --backbone mlp --data data/grasps_full --out runs/mlp

``--resume`` continues a run exactly (same batches, same noise) from ``<out>/state.npz``;
``log.csv`` keeps its rows up to the checkpoint's step and its wall time goes on from there.
Every file is written atomically, so a run killed at any point resumes to the files an
uninterrupted run writes (``tests/test_reliability_kill.py``).  A ``--out`` folder that holds a run
(``state.npz`` or ``log.csv``) is refused unless ``--resume`` or ``--overwrite`` is given.
Data: a dataset directory made by ``experiments.make_dataset`` (procedural or converted
ACRONYM), or ``--acronym DIR --mesh-root DIR`` to read ACRONYM .h5 files directly.
Outputs in ``--out``: ``state.npz`` (full training state, atomic), ``params.npz`` (EMA
parameters, portable), ``log.csv`` (step, loss, grad norm, wall time) and ``loss.png``.
Data parallel over all visible devices (batch objects sharded, parameters replicated).
Several hosts: the same command on each, with ``--coordinator HOST:PORT --num-processes P
--process-id I`` (or ``$JAX_COORDINATOR_ADDRESS``, ``$JAX_NUM_PROCESSES``, ``$JAX_PROCESS_ID``):
each process reads only its share of the objects (``hgd_jax.train.loop``), the batch and the
gradient average span every device of every host, and only process 0 writes ``--out``
(``--resume`` reads ``state.npz`` in every process: a folder every host sees).
"""
from __future__ import annotations

import argparse
import csv
import io
import os
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from hgd_jax.atomic import atomic_write, atomic_write_text
from hgd_jax.nn import score_network as model_lib
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", choices=["small", "paper"], default="small")
    p.add_argument("--backbone", choices=["dit", "mlp"], default="dit")
    p.add_argument("--data", default="data/grasps_cpu", help="dataset directory (built small if missing)")
    p.add_argument("--acronym", default=None, help="ACRONYM .h5 directory (instead of --data)")
    p.add_argument("--mesh-root", default=None)
    p.add_argument("--split", default="train")
    p.add_argument("--steps", type=int, default=None, help="total steps (small: 600, paper: 20000)")
    p.add_argument("--steps-per-call", type=int, default=None, help="steps per jitted call (small: 50, paper: 500)")
    p.add_argument("--batch-objects", type=int, default=None, help="objects per batch (small: 4, paper: 32)")
    p.add_argument("--grasps-per-object", type=int, default=None, help="small: 16, paper: 32")
    p.add_argument("--points", type=int, default=None, help="cloud points (small: 256, paper: 1024)")
    p.add_argument("--lr", type=float, default=None, help="small: 1e-3, paper: 1e-4 (the paper's)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--ema", type=float, default=None, help="EMA decay (small 0.99, paper 0.999)")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/<backbone>-<config>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an --out that holds a run (deletes its log)")
    p.add_argument("--ckpt-every", type=int, default=None, help="steps between checkpoints (default: every call)")
    p.add_argument("--time-limit", type=float, default=None,
                   help="stop (checkpoint + export) after the call that passes this many seconds")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--coordinator", default=None,
                   help="host:port of process 0, for a run over several hosts [$JAX_COORDINATOR_ADDRESS]")
    p.add_argument("--num-processes", type=int, default=None, help="processes, one per host [$JAX_NUM_PROCESSES]")
    p.add_argument("--process-id", type=int, default=None, help="this process's index [$JAX_PROCESS_ID]")
    return p.parse_args(argv)


SIZES = {
    "small": dict(steps=600, steps_per_call=50, batch_objects=4, grasps_per_object=16, points=256, lr=1e-3,
                  ema=0.99, warmup=0),
    "paper": dict(steps=20000, steps_per_call=500, batch_objects=32, grasps_per_object=32, points=1024, lr=1e-4,
                  ema=0.999, warmup=500),
}


def load_records(args):
    if args.acronym:
        from hgd_jax.data.acronym import acronym_files, load_acronym_record
        if not args.mesh_root:
            raise SystemExit("--acronym needs --mesh-root")
        return [load_acronym_record(f, args.mesh_root)[0]
                for f in trainer.process_share(acronym_files(args.acronym))], "acronym"
    from hgd_jax.data.dataset import read_manifest
    if not os.path.exists(os.path.join(args.data, "manifest.json")):
        if args.config != "small":
            raise SystemExit(f"no dataset at {args.data}: run python -m experiments.make_dataset first")
        print(f"no dataset at {args.data}: building make_dataset's default one ({default_labels()})", file=sys.stderr)
        from experiments import make_dataset
        make_dataset.main(default_dataset_argv(args.data))
    records = trainer.load_process_records(args.data, split=args.split)  # this process's share: all, with one
    return records, read_manifest(args.data).get("content_hash", "")


def default_dataset_argv(out: str) -> list[str]:
    """The make_dataset arguments of the dataset a small run builds when ``--data`` has none:
    make_dataset's defaults, so ``python -m experiments.make_dataset`` and this share one
    folder (``data/grasps_cpu``) with one config, in either order."""
    return ["--out", out]


def default_labels() -> str:
    """Which labeller make_dataset's default (``--labeller auto``) uses on this machine."""
    backend = jax.default_backend()
    return "plain MuJoCo labels on the CPU" if backend == "cpu" else f"MJX labels on the {backend.upper()}"


LOG_FIELDS = ["step", "loss", "grad_norm", "wall_s"]


def read_log(path: str) -> list[dict]:
    """The rows of a training log (``[]`` when there is none)."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_log(path: str, rows: list[dict]) -> None:
    """Write the whole log (header + ``rows``) atomically: a killed run leaves the previous log
    or this one, never a half-written row."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=LOG_FIELDS)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def log_until(path: str, step: int) -> list[dict]:
    """The log's rows up to ``step`` (a resumed run drops the rows of calls after its checkpoint,
    which it runs again)."""
    keep = []
    for r in read_log(path):
        try:
            if int(r["step"]) <= step:
                keep.append(r)
        except (KeyError, TypeError, ValueError):
            continue
    return keep


def plot_log(log_path: str, png_path: str, title: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no loss plot", file=sys.stderr)
        return
    data = np.genfromtxt(log_path, delimiter=",", names=True)
    if data.size < 2:
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(data["step"], data["loss"], lw=0.8, label="DSM loss (per call mean)")
    ax.set_xlabel("step"); ax.set_ylabel("loss"); ax.set_yscale("log"); ax.grid(alpha=0.3)
    ax.set_title(title); ax.legend()
    fig.tight_layout()
    atomic_write(png_path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)


def last_wall_s(rows: list[dict]) -> float:
    """The last row's wall_s of a training log's rows (0 when there is none)."""
    try:
        return float(rows[-1]["wall_s"]) if rows else 0.0
    except (KeyError, TypeError, ValueError):
        return 0.0


def main(argv=None) -> int:
    args = parse_args(argv)
    trainer.init_distributed(args.coordinator, args.num_processes, args.process_id)
    sz = dict(SIZES[args.config])
    for k in sz:
        v = getattr(args, k)
        if v is not None:
            sz[k] = v
    out = args.out or os.path.join("runs", f"{args.backbone}-{args.config}")
    os.makedirs(out, exist_ok=True)
    state_path, log_path = os.path.join(out, "state.npz"), os.path.join(out, "log.csv")
    if args.resume and args.overwrite:
        raise SystemExit("--resume and --overwrite exclude each other")
    held = [f for f in (state_path, log_path) if os.path.exists(f)]
    if held and not (args.resume or args.overwrite):
        raise SystemExit(f"{out} holds a run ({', '.join(os.path.basename(f) for f in held)}): pass --resume to "
                         f"continue it or --overwrite to start afresh there")

    if args.config == "paper":
        model_cfg = model_lib.ModelConfig(backbone=args.backbone, compute_dtype=args.dtype)
    else:
        model_cfg = model_lib.small_config(backbone=args.backbone, compute_dtype=args.dtype)
    train_cfg = training.TrainConfig(learning_rate=sz["lr"], weight_decay=args.weight_decay, ema_decay=sz["ema"],
                                     warmup_steps=sz["warmup"])
    records, data_hash = load_records(args)
    n_dev = jax.device_count()
    if sz["batch_objects"] % n_dev:
        raise SystemExit(f"--batch-objects {sz['batch_objects']} must be divisible by the {n_dev} devices")
    ds = trainer.to_device_dataset(records, seed=args.seed)
    print(f"{len(records)} objects ({int(ds.counts.shape[0])} with successful grasps, "
          f"{int(ds.counts.sum())} grasps); {n_dev} device(s): {jax.devices()[0].device_kind}", file=sys.stderr)

    optimizer = training.make_optimizer(train_cfg)
    if args.resume and os.path.exists(state_path):
        state, base_key, model_cfg, train_cfg, record = trainer.load_train_state(state_path, optimizer)
        optimizer = training.make_optimizer(train_cfg)
        if record["extra"].get("data_hash") not in (None, data_hash):
            print("warning: the data manifest hash differs from the checkpoint's", file=sys.stderr)
        print(f"resuming {state_path} at step {int(state.step)}", file=sys.stderr)
    else:
        if args.resume:
            print(f"--resume: no checkpoint at {state_path}, starting fresh", file=sys.stderr)
        key = jax.random.PRNGKey(args.seed)
        k_init, base_key = jax.random.split(key)
        state = training.init_state(k_init, model_cfg, optimizer)
        if os.path.exists(log_path) and trainer.is_main_process():
            os.remove(log_path)
    print(f"model: {model_cfg.backbone}, {model_lib.num_params(state.params):,} parameters", file=sys.stderr)

    mesh = trainer.process_mesh()
    # commit the state to its (replicated) sharding once, so the first call's output
    # has the same signature as its input and the step compiles only once
    state, base_key = trainer.replicate((state, base_key), mesh)
    data = trainer.process_dataset(ds, mesh)
    start = int(state.step)
    total = sz["steps"]
    spc = sz["steps_per_call"]
    runners = {}
    ckpt_every = args.ckpt_every or spc
    extra = {"data_hash": data_hash, "data": args.acronym or args.data, "sizes": sz,
             **trainer.data_provenance(None if args.acronym else args.data)}
    bar = tqdm(total=total, initial=start, desc=f"train {model_cfg.backbone}", unit="step",
               disable=not trainer.is_main_process())
    t0 = time.perf_counter()
    log_rows = log_until(log_path, start)  # a resume keeps the rows up to its checkpoint
    wall_before = last_wall_s(log_rows)  # seconds the run had taken before this call (resume)
    last_ckpt = start
    step = start
    while step < total:
        n = min(spc, total - step)
        if n not in runners:
            runners[n] = trainer.make_process_train(model_cfg, train_cfg, optimizer, sz["batch_objects"],
                                                    sz["grasps_per_object"], sz["points"], n, mesh)
        state, metrics = runners[n](state, data, base_key)
        m = trainer.host_values(metrics)
        step = int(state.step)
        if not np.all(np.isfinite(m["loss"])):
            bar.close()
            raise SystemExit(f"non-finite loss near step {step}; last good checkpoint: {state_path}")
        log_rows.append({"step": step, "loss": float(np.mean(m["loss"])), "grad_norm": float(np.mean(m["grad_norm"])),
                         "wall_s": wall_before + time.perf_counter() - t0})
        if trainer.is_main_process():
            write_log(log_path, log_rows)
        bar.update(n)
        bar.set_postfix(loss=f"{float(np.mean(m['loss'])):.4f}")
        if step - last_ckpt >= ckpt_every or step >= total:
            trainer.save_train_state(state_path, state, base_key, model_cfg, train_cfg, extra)
            last_ckpt = step
        if args.time_limit is not None and time.perf_counter() - t0 > args.time_limit:
            print(f"time limit reached at step {step}; --resume continues", file=sys.stderr)
            break
    bar.close()
    trainer.save_train_state(state_path, state, base_key, model_cfg, train_cfg, extra)
    trainer.export_params(state_path, os.path.join(out, "params.npz"), optimizer)
    if not args.no_plot and trainer.is_main_process():
        plot_log(log_path, os.path.join(out, "loss.png"), f"{model_cfg.backbone} ({args.config})")
    print(f"done: {step - start} steps in {time.perf_counter() - t0:.1f} s (step {step} of {total}) -> "
          f"{out}/params.npz", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
