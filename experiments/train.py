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
ACRONYM), ``--acronym DIR --mesh-root DIR`` to read ACRONYM .h5 files directly, or ``--labels
DIR`` (labelled world shards of ``experiments.make_dataset --world``, docs/labels.md): each
object's successful grasps of ``--split``, its cloud rebuilt from the world
(:mod:`hgd_jax.data.label_records`, cached in ``--cloud-cache``), objects with fewer than
``--min-successes`` successes skipped and counted (docs/training.md)::

    python -m experiments.train --labels data/labels --val-labels data/labels --val-split val \
        --val-every 1000 --val-sim-every 5000 --out runs/dit-labels

Fine-tuning: ``--init-params FILE`` (or ``shipped``, the ``--backbone``'s shipped checkpoint) starts
from a parameter file of the run's architecture (the optimiser and the EMA start from it afresh;
file, sha256 and the file's own step and data go into the run's ``init_params`` record).
``--partial-views P``: each batch object's cloud is, with probability P, the points a random
camera sees (``hgd_jax.perception.partial_views``, back faces culled with the data's normals where
it has them; recorded as ``TrainConfig.partial_views`` and in ``partial_views``); docs/camera.md.
``--local-k K`` (DiT): each gripper token also reads its K nearest cloud points
(``ModelConfig.local_k``, hgd_jax.nn.score_network); ``--init-params`` may then name a model
without them, whose run starts as that model (the new layers' last weights are zero)::

    python -m experiments.train --config paper --data data_cache/grasps_cpu8 --init-params shipped \
        --partial-views 0.5 --out runs/partial

Validation (``--val-labels DIR --val-split S``): every ``--val-every`` steps and at the last
step, the DSM loss of the EMA parameters on a fixed batch of held-out objects with fixed noise
(``val_loss``: the same number for the same parameters, across steps and resumes); every
``--val-sim-every`` steps, unguided grasps of the EMA parameters on ``--val-sim-objects``
held-out objects checked in simulation (MJX on a GPU, plain MuJoCo on the CPU; ``val_success``,
% held).  Calls end at those steps; a ``--val-every`` that is a multiple of ``--steps-per-call``
adds no compile.  Validation runs in process 0 only, outside the training jit.
Outputs in ``--out``: ``state.npz`` (full training state, atomic), ``params.npz`` (EMA
parameters, portable), ``log.csv`` (step, loss, grad norm, wall time; ``val_loss`` and
``val_success`` columns with validation, empty on the other rows) and ``loss.png``.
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
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hgd_jax.atomic import atomic_write, atomic_write_text
from hgd_jax.nn import score_network as model_lib
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", choices=["tiny", "small", "paper"], default="small",
                   help="model and batch sizes (tiny: the test suite's)")
    p.add_argument("--backbone", choices=["dit", "mlp"], default="dit")
    p.add_argument("--data", default="data/grasps_cpu", help="dataset directory (built small if missing)")
    p.add_argument("--acronym", default=None, help="ACRONYM .h5 directory (instead of --data)")
    p.add_argument("--mesh-root", default=None)
    p.add_argument("--split", default="train", help="the split trained on (--data, --labels)")
    lab = p.add_argument_group("labelled world shards (--labels, docs/labels.md)")
    lab.add_argument("--labels", default=None, help="label-shard folder with manifest.json (instead of --data)")
    lab.add_argument("--min-successes", type=int, default=1,
                     help="objects with fewer successful grasps are skipped (and counted)")
    lab.add_argument("--cloud-points", type=int, default=None,
                     help="surface points stored per object (tiny: 64, small and paper: 2048)")
    lab.add_argument("--cloud-cache", default=None,
                     help="npz of the objects' clouds, read and extended (default data_cache/label_clouds/"
                          "<world>-<version>-<points>.npz, -p<i>of<P> added over several processes; '' for none)")
    lab.add_argument("--cloud-workers", type=int, default=1, help="processes rebuilding objects for their clouds")
    lab.add_argument("--max-shards", type=int, default=None,
                     help="train on at most N of the split's shards, evenly spaced over the manifest (default all)")
    lab.add_argument("--clouds-only", action="store_true",
                     help="build the cloud cache of the training (and validation) shards, print their files and exit")
    val = p.add_argument_group("validation on held-out labelled objects")
    val.add_argument("--val-labels", default=None, help="label-shard folder of the validation objects")
    val.add_argument("--val-split", default="val")
    val.add_argument("--val-max-shards", type=int, default=None,
                     help="at most N of the validation split's shards, evenly spaced (default all)")
    val.add_argument("--val-every", type=int, default=1000, help="steps between val_loss rows (0: the last step only)")
    val.add_argument("--val-objects", type=int, default=64, help="held-out objects in the val_loss batch")
    val.add_argument("--val-grasps", type=int, default=32, help="successful grasps per object in the val_loss batch")
    val.add_argument("--val-sim-every", type=int, default=0,
                     help="steps between simulated-success estimates (0: none)")
    val.add_argument("--val-sim-grasps", type=int, default=256, help="grasps sampled per estimate, over its objects")
    val.add_argument("--val-sim-objects", type=int, default=4, help="held-out objects of the estimate")
    val.add_argument("--val-sim-sampler", default="paper",
                     help="Langevin schedule of the estimate's unguided sampler: paper, small or tiny "
                          "(experiments.cli.sampler_config)")
    val.add_argument("--val-sim", choices=["auto", "mjx", "reference"], default="auto",
                     help="grasp check of the estimate (auto: MJX on a GPU, plain MuJoCo on the CPU)")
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
    p.add_argument("--local-k", type=int, default=0, metavar="K",
                   help="DiT: each gripper token also reads its K nearest cloud points (0: the paper's network)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--partial-views", type=float, default=0.0, metavar="P",
                   help="probability per batch object of the single-view partial cloud a random camera sees "
                        "instead of the full cloud (hgd_jax.perception.partial_views; 0: off)")
    p.add_argument("--init-params", default=None, metavar="FILE",
                   help="start from this parameter file (its architecture must be the run's; 'shipped': "
                        "hgd_jax.load_pretrained(--backbone)); the optimiser starts afresh; recorded in the run")
    p.add_argument("--out", default=None, help="run directory (default runs/<backbone>-<config>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an --out that holds a run (deletes its log)")
    p.add_argument("--ckpt-every", type=int, default=None, help="steps between checkpoints (default: every call)")
    p.add_argument("--time-limit", type=float, default=None,
                   help="stop (checkpoint + export) after the call that passes this many seconds since the command "
                        "started (data loading and validation count)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--coordinator", default=None,
                   help="host:port of process 0, for a run over several hosts [$JAX_COORDINATOR_ADDRESS]")
    p.add_argument("--num-processes", type=int, default=None, help="processes, one per host [$JAX_NUM_PROCESSES]")
    p.add_argument("--process-id", type=int, default=None, help="this process's index [$JAX_PROCESS_ID]")
    args = p.parse_args(argv)
    if args.labels and args.acronym:
        p.error("--labels and --acronym exclude each other")
    for flag in ("min_successes", "val_objects", "val_grasps", "val_sim_grasps", "val_sim_objects", "cloud_workers"):
        if getattr(args, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be >= 1")
    for flag in ("val_every", "val_sim_every"):
        if getattr(args, flag) < 0:
            p.error(f"--{flag.replace('_', '-')} must be >= 0")
    if args.val_sim_every and not args.val_labels:
        p.error("--val-sim-every needs --val-labels")
    if args.clouds_only and not args.labels:
        p.error("--clouds-only needs --labels")
    for flag in ("max_shards", "val_max_shards"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be >= 1")
    if not 0.0 <= args.partial_views <= 1.0:
        p.error("--partial-views must be a probability in [0, 1]")
    return args


def init_params(path: str, backbone: str, model_cfg: model_lib.ModelConfig):
    """(params, provenance) of ``--init-params``: a parameter file, or ``shipped`` for
    ``hgd_jax.load_pretrained(backbone)``'s file; SystemExit when its architecture is not the
    run's (the compute dtype may differ)."""
    import dataclasses
    import hashlib

    from hgd_jax.train import checkpoint, pretrained

    file = pretrained.pretrained_path(backbone) if path == "shipped" else path
    if os.path.abspath(file).startswith(os.getcwd() + os.sep):
        file = os.path.relpath(file)  # a path inside the working folder is recorded relative to it
    params, cfg, meta = checkpoint.load_params(file)
    same = dataclasses.replace(cfg, compute_dtype=model_cfg.compute_dtype, local_k=model_cfg.local_k) == model_cfg
    if not same or cfg.local_k not in (0, model_cfg.local_k):
        raise SystemExit(f"--init-params {file}: its model {cfg} is not this run's {model_cfg} (pick --config / "
                         f"--backbone / --local-k to match)")
    if cfg.local_k != model_cfg.local_k:  # a model without local geometry: fresh local layers, zero at the end
        params = model_lib.init_from(jax.random.PRNGKey(0), params, model_cfg)
    with open(file, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    return params, {"file": file, "sha256": digest, "step": meta.get("step"), "data": meta.get("data"),
                    "data_hash": meta.get("data_hash")}


SIZES = {
    "tiny": dict(steps=4, steps_per_call=2, batch_objects=2, grasps_per_object=4, points=32, lr=1e-3, ema=0.9,
                 warmup=0, cloud_points=64),
    "small": dict(steps=600, steps_per_call=50, batch_objects=4, grasps_per_object=16, points=256, lr=1e-3,
                  ema=0.99, warmup=0, cloud_points=2048),
    "paper": dict(steps=20000, steps_per_call=500, batch_objects=32, grasps_per_object=32, points=1024, lr=1e-4,
                  ema=0.999, warmup=500, cloud_points=2048),
}
# The tiny model (test suite): a few thousand parameters
TINY_MODEL = dict(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16, mlp_hidden=32, mlp_layers=2,
                  vn=model_lib.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))
VAL_FIELDS = ("val_loss", "val_success")  # log columns written by runs with validation


def model_config(config: str, backbone: str, dtype: str, local_k: int = 0) -> model_lib.ModelConfig:
    """The score network of a size config."""
    if config == "paper":
        return model_lib.ModelConfig(backbone=backbone, compute_dtype=dtype, local_k=local_k)
    extra = TINY_MODEL if config == "tiny" else {}
    return model_lib.small_config(backbone=backbone, compute_dtype=dtype, local_k=local_k, **extra)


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


def write_log(path: str, rows: list[dict], fields: list[str] | None = None) -> None:
    """Write the whole log (header ``fields``, default :data:`LOG_FIELDS`, + ``rows``; a field a
    row lacks is left empty) atomically: a killed run leaves the previous log or this one, never
    a half-written row."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=fields or LOG_FIELDS, restval="", extrasaction="ignore")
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
    """The loss curve (per-call mean DSM loss), the validation loss where the log has one and
    the simulated success on a second axis, as a PNG (atomic)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no loss plot", file=sys.stderr)
        return
    data = np.atleast_1d(np.genfromtxt(log_path, delimiter=",", names=True))
    if data.size < 2:
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(data["step"], data["loss"], lw=0.8, label="DSM loss (per call mean)")
    names = data.dtype.names or ()
    if "val_loss" in names and np.isfinite(data["val_loss"]).any():
        ok = np.isfinite(data["val_loss"])
        ax.plot(data["step"][ok], data["val_loss"][ok], "o-", ms=3, lw=1.0, label="val DSM loss (EMA, fixed batch)")
    ax.set_xlabel("step"); ax.set_ylabel("loss"); ax.set_yscale("log"); ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if "val_success" in names and np.isfinite(data["val_success"]).any():
        ok = np.isfinite(data["val_success"])
        ax2 = ax.twinx()
        ax2.plot(data["step"][ok], data["val_success"][ok], "s--", ms=3, lw=1.0, color="tab:green",
                 label="val simulated success (%)")
        ax2.set_ylabel("held (%)"); ax2.set_ylim(0, 100)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.set_title(title); ax.legend(handles, labels, fontsize=8)
    fig.tight_layout()
    atomic_write(png_path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)


def last_wall_s(rows: list[dict]) -> float:
    """The last row's wall_s of a training log's rows (0 when there is none)."""
    try:
        return float(rows[-1]["wall_s"]) if rows else 0.0
    except (KeyError, TypeError, ValueError):
        return 0.0


# --- labelled world shards ---------------------------------------------------------------


def cloud_cache_path(args, world: str, version: str, num_points: int) -> str:
    """The cloud cache file of a run: ``--cloud-cache``, or
    ``data_cache/label_clouds/<world>-<version>-<points>.npz``; over several processes each
    process keeps its own file (``-p<i>of<P>`` before the suffix), so no two write one file."""
    path = args.cloud_cache
    if path is None:
        path = os.path.join("data_cache", "label_clouds", f"{world}-{version}-{int(num_points)}.npz")
    if path and jax.process_count() > 1:
        stem, ext = os.path.splitext(path)
        path = f"{stem}-p{jax.process_index()}of{jax.process_count()}{ext or '.npz'}"
    return path


def load_label_data(args, num_points: int):
    """(LabelTrainingData of this process's shards, data hash of the shards trained on (every
    process's), the shard files trained on, cache path)."""
    from hgd_jax.data import label_records

    try:
        m = label_records.label_manifest(args.labels)
        cache = cloud_cache_path(args, str(m.get("world")), str(m.get("world_version")), num_points)
        data = trainer.load_process_label_records(args.labels, args.split, num_points=num_points, cache_path=cache,
                                                  min_successes=args.min_successes, workers=args.cloud_workers,
                                                  max_shards=args.max_shards, progress=trainer.is_main_process())
        used = label_records.spread_entries(label_records.label_entries(args.labels, args.split), args.max_shards)
        data_hash = label_records.entries_hash(used)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"--labels: {e}") from None
    if not data.records:
        raise SystemExit(f"--labels {args.labels}: none of the {data.objects} objects of split {args.split!r} "
                         f"(this process's shards) has {args.min_successes} successful grasps")
    return data, data_hash, [e["file"] for e in used], cache


def run_totals(values) -> list[int]:
    """Integer counts summed over the processes of the run (collective: every process calls it)."""
    v = np.asarray(values, np.int64)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        v = np.asarray(multihost_utils.process_allgather(v)).reshape(jax.process_count(), -1).sum(0)
    return [int(x) for x in v]


def label_sim_settings(manifest: dict) -> dict:
    """SimConfig fields of the labeller that made a label folder ({} for the geometric labeller)."""
    import dataclasses

    from hgd_jax import sim

    got = (manifest.get("settings") or {}).get("sim")
    if not isinstance(got, dict):
        return {}
    names = {f.name for f in dataclasses.fields(sim.SimConfig)} - {"chunk_size"}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in got.items() if k in names}


class Validation:
    """Held-out objects of a label folder: ``loss(params)`` (the DSM loss on a fixed batch with
    fixed noise) and, with ``--val-sim-every``, ``success(params)`` (% of unguided grasps held in
    simulation); both take host parameters and run on this process's first device.  ``world``:
    the (world, version) of the training labels, which the validation labels must share (None:
    a --data run, any).  The data is read here (errors before any model exists);
    :meth:`prepare` builds the jitted functions for the run's model."""

    def __init__(self, args, sz: dict, world: tuple[str, str] | None):
        from hgd_jax.data import label_records

        try:
            m = label_records.label_manifest(args.val_labels)
            cache = cloud_cache_path(args, str(m.get("world")), str(m.get("world_version")), sz["cloud_points"])
            entries = label_records.spread_entries(label_records.label_entries(args.val_labels, args.val_split),
                                                   args.val_max_shards)
            val = label_records.load_success_records(args.val_labels, args.val_split, entries,
                                                     num_points=sz["cloud_points"], cache_path=cache,
                                                     min_successes=args.min_successes, workers=args.cloud_workers)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"--val-labels: {e}") from None
        if world is not None and (val.world, val.world_version) != tuple(world):
            raise SystemExit(f"--val-labels {args.val_labels}: objects of world {val.world!r} version "
                             f"{val.world_version!r}, the training labels' are {world[0]!r} version {world[1]!r}")
        if not val.records:
            raise SystemExit(f"--val-labels {args.val_labels}: no object of split {args.val_split!r} has "
                             f"{args.min_successes} successful grasps")
        if args.labels and os.path.abspath(args.val_labels) == os.path.abspath(args.labels) and \
                args.val_split == args.split:
            print(f"warning: the validation objects are the training objects (split {args.split!r})", file=sys.stderr)
        batch = trainer.fixed_val_batch(val.records, args.val_objects, args.val_grasps, sz["points"],
                                        sz["batch_objects"], seed=args.seed)
        self.args, self.sz, self.data, self.manifest, self.batch = args, sz, val, m, batch
        self.files = [e["file"] for e in entries]
        self.key = trainer.val_key(args.seed)
        self._sim = None
        self.info = {"labels": args.val_labels, "split": args.val_split, "shards": len(entries),
                     "every": args.val_every,
                     "objects": int(batch.mask.any(-1).sum()), "grasps": int(batch.mask.sum()),
                     "skipped": len(val.skipped), **{f"data_{k}": v for k, v in
                                                    trainer.data_provenance(args.val_labels).items()}}

    def prepare(self, model_cfg) -> "Validation":
        """The jitted validation loss (and the simulated-success estimate) of ``model_cfg``."""
        self.batch = jax.device_put(self.batch)
        self._loss = trainer.make_val_loss(model_cfg)
        if self.args.val_sim_every:
            self._sim = self._make_sim(self.args, self.sz, model_cfg, self.data, self.manifest)
            self.info.update(sim_every=self.args.val_sim_every, sim_grasps=self._sim_grasps,
                             sim_objects=self._sim_objects, sim_check=self._sim_check,
                             sim_sampler=self.args.val_sim_sampler)
        return self

    def loss(self, params) -> float:
        return float(self._loss(params, self.batch, self.key))

    @property
    def has_sim(self) -> bool:
        return self._sim is not None

    def success(self, params) -> float:
        return self._sim(params)

    def _make_sim(self, args, sz, model_cfg, val, manifest):
        import jax.numpy as jnp

        from experiments import cli
        from hgd_jax import sim
        from hgd_jax.data.label_shards import resolve_world
        from hgd_jax.diffusion import grasp_sampler as sampling
        from hgd_jax.diffusion import guidance
        from hgd_jax.diffusion import langevin as sampler_lib
        from hgd_jax.sim import cpu_deadlock

        try:
            schedule = cli.sampler_config(args.val_sim_sampler)
        except ValueError as e:
            raise SystemExit(f"--val-sim-sampler: {e}") from None
        recs = val.records
        pick = [recs[i] for i in np.unique(np.round(np.linspace(0, len(recs) - 1,
                                                                  min(args.val_sim_objects, len(recs)))).astype(int))]
        per = -(-args.val_sim_grasps // len(pick))
        world = resolve_world(val.world)
        objs = [world.make(r.spec) for r in pick]
        rng = np.random.default_rng([int(args.seed), trainer.VAL_STREAM, 1])
        clouds = jnp.asarray(np.stack([r.cloud[rng.choice(len(r.cloud), sz["points"], replace=False)] for r in pick]))
        cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(label_sim_settings(manifest)))
        sample = sampling.make_grasp_sampler(model_cfg, schedule, per, guided=False)
        batched = jax.jit(jax.vmap(sample, in_axes=(None, 0, 0, None, None, None, None)))
        knobs, gknobs, target = sampler_lib.default_knobs(), guidance.default_knobs(), sampling.identity_target()
        keys = jax.random.split(jax.random.fold_in(self.key, 1), len(pick))
        use_mjx = args.val_sim == "mjx" or (args.val_sim == "auto" and jax.default_backend() != "cpu")
        index = np.repeat(np.arange(len(pick)), per)
        # no collision prescreen: every estimate runs one batch shape, so the protocol compiles once
        checker = sim.make_checker(objs, cfg) if use_mjx else None
        self._sim_grasps, self._sim_objects = per * len(pick), [r.name for r in pick]
        self._sim_check = "mjx" if use_mjx else "mujoco"

        def success(params) -> float:
            poses = np.asarray(batched(params, clouds, keys, knobs, target, gknobs, jnp.eye(4)), np.float64)
            if not np.all(np.isfinite(poses)):
                return float("nan")
            if checker is not None:
                outcome = np.asarray(checker.check(index, poses.reshape(-1, 4, 4), prescreen=False).outcome)
            else:
                outcome = np.concatenate([np.asarray(sim.reference_check(o, p, cfg).outcome)
                                          for o, p in zip(objs, poses)])
            return 100.0 * float(np.mean(outcome == sim.SUCCESS))

        return success


def call_length(step: int, total: int, steps_per_call: int, every: tuple) -> int:
    """Steps of the next jitted call: ``steps_per_call``, cut to end at ``total`` and at the next
    multiple of each non-zero period in ``every`` (the validation steps)."""
    n = min(steps_per_call, total - step)
    for e in every:
        if e:
            n = min(n, e - step % e)
    return n


def log_fields(rows: list[dict], validation: bool, sim: bool) -> list[str]:
    """The log's columns: step, loss, grad_norm, wall_s, then the validation columns this run
    writes or the kept rows hold."""
    held = set().union(*(r.keys() for r in rows)) if rows else set()
    want = {"val_loss": validation, "val_success": sim}
    return LOG_FIELDS + [f for f in VAL_FIELDS if want[f] or f in held]


def main(argv=None) -> int:
    t_start = time.perf_counter()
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

    model_cfg = model_config(args.config, args.backbone, args.dtype, args.local_k)
    train_cfg = training.TrainConfig(learning_rate=sz["lr"], weight_decay=args.weight_decay, ema_decay=sz["ema"],
                                     warmup_steps=sz["warmup"], partial_views=args.partial_views)
    labels = None
    if args.labels:
        labels, data_hash, label_files, cache = load_label_data(args, sz["cloud_points"])
        records = labels.records
        totals = run_totals([labels.objects, len(labels.records), len(labels.skipped), labels.grasps,
                             labels.successes, labels.clouds_built])
        if trainer.is_main_process():
            print(f"{args.labels} {args.split}: {totals[0]} objects, {totals[3]} labelled grasps ({totals[4]} "
                  f"successful); {totals[2]} objects with fewer than {args.min_successes} successes skipped; "
                  f"{totals[5]} clouds built, cache {cache or 'none'}", file=sys.stderr)
        if labels.skipped:
            shown = ", ".join(labels.skipped[:8]) + (" ..." if len(labels.skipped) > 8 else "")
            print(f"skipped (process {jax.process_index()}): {shown}", file=sys.stderr)
    else:
        records, data_hash = load_records(args)
    # validation data: read in process 0 (which alone validates) before any model exists
    validation = None
    if args.val_labels and trainer.is_main_process():
        validation = Validation(args, sz, None if labels is None else (labels.world, labels.world_version))
    if args.clouds_only:
        if trainer.is_main_process():
            for f in label_files:
                print(os.path.join(args.labels, f))
            for f in validation.files if validation is not None else []:
                print(os.path.join(args.val_labels, f))
            print(f"clouds in {cache or '(no cache)'}; the shard files above are the ones this run reads",
                  file=sys.stderr)
        return 0
    n_dev = jax.device_count()
    if sz["batch_objects"] % n_dev:
        raise SystemExit(f"--batch-objects {sz['batch_objects']} must be divisible by the {n_dev} devices")
    views = args.partial_views > 0  # the partial views use the clouds' normals where the data has them
    if labels is not None:
        ds = trainer.to_device_dataset(records, max_grasps=labels.capacity, cloud_points=sz["cloud_points"],
                                       seed=args.seed, with_normals=views)
    else:
        ds = trainer.to_device_dataset(records, cloud_points=sz["cloud_points"], seed=args.seed, with_normals=views)
    if views:
        how = "back faces culled by the clouds' normals" if ds.normals is not None else \
            "no normals in the data: depth buffer only"
        print(f"partial views: p = {args.partial_views}, {how}", file=sys.stderr)
    print(f"{len(records)} objects ({int(ds.counts.shape[0])} with successful grasps, "
          f"{int(ds.counts.sum())} grasps); {n_dev} device(s): {jax.devices()[0].device_kind}", file=sys.stderr)

    optimizer = training.make_optimizer(train_cfg)
    init_record = None
    if args.resume and os.path.exists(state_path):
        state, base_key, model_cfg, train_cfg, record = trainer.load_train_state(state_path, optimizer)
        optimizer = training.make_optimizer(train_cfg)
        if record["extra"].get("data_hash") not in (None, data_hash):
            print("warning: the data manifest hash differs from the checkpoint's", file=sys.stderr)
        if train_cfg.partial_views != args.partial_views:
            raise SystemExit(f"{state_path} trains with --partial-views {train_cfg.partial_views}: pass the same to "
                             f"--resume it")
        init_record = record["extra"].get("init_params")
        print(f"resuming {state_path} at step {int(state.step)}", file=sys.stderr)
    else:
        if args.resume:
            print(f"--resume: no checkpoint at {state_path}, starting fresh", file=sys.stderr)
        key = jax.random.PRNGKey(args.seed)
        k_init, base_key = jax.random.split(key)
        if args.init_params:
            params, init_record = init_params(args.init_params, args.backbone, model_cfg)
            fresh = jax.eval_shape(lambda: model_lib.init(k_init, model_cfg))
            if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(fresh) or any(
                    np.shape(a) != b.shape for a, b in zip(jax.tree_util.tree_leaves(params),
                                                           jax.tree_util.tree_leaves(fresh))):
                raise SystemExit(f"--init-params {init_record['file']}: its parameters do not fit this run's model")
            params = jax.tree_util.tree_map(lambda a, b: np.asarray(a, b.dtype), params, fresh)
            state = training.TrainState(params, jax.tree_util.tree_map(np.copy, params), optimizer.init(params),
                                        jnp.zeros((), jnp.int32))
            print(f"initial parameters: {init_record['file']} (step {init_record['step']})", file=sys.stderr)
        else:
            state = training.init_state(k_init, model_cfg, optimizer)
        if os.path.exists(log_path) and trainer.is_main_process():
            os.remove(log_path)
    print(f"model: {model_cfg.backbone}, {model_lib.num_params(state.params):,} parameters", file=sys.stderr)

    # validation: the same periods in every process (they cut the calls), computed in process 0
    val_every = args.val_every if args.val_labels else 0
    sim_every = args.val_sim_every if args.val_labels else 0
    if validation is not None:
        validation.prepare(model_cfg)
        print(f"validation: {validation.info['objects']} objects of {args.val_labels} {args.val_split}, "
              f"{validation.info['grasps']} grasps, every {val_every or 'last'} step(s)"
              + (f"; simulated success of {validation.info['sim_grasps']} grasps ({validation.info['sim_check']}) "
                 f"every {sim_every} steps" if validation.has_sim else ""), file=sys.stderr)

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
    extra = {"data_hash": data_hash, "data": args.labels or args.acronym or args.data, "sizes": sz,
             **trainer.data_provenance(None if args.acronym else (args.labels or args.data))}
    if train_cfg.partial_views:
        extra["partial_views"] = {"prob": train_cfg.partial_views, "normals": ds.normals is not None}
    if init_record is not None:
        extra["init_params"] = init_record
    if labels is not None:
        extra["labels"] = {"split": args.split, "shards": len(label_files), "max_shards": args.max_shards,
                           "objects": totals[0], "trained_objects": totals[1],
                           "skipped_objects": totals[2], "min_successes": args.min_successes, "grasps": totals[3],
                           "successes": totals[4], "world": labels.world, "settings_hash": labels.settings_hash,
                           "processes": jax.process_count()}
    if validation is not None:
        extra["validation"] = validation.info
    bar = tqdm(total=total, initial=start, desc=f"train {model_cfg.backbone}", unit="step",
               disable=not trainer.is_main_process())
    t0 = time.perf_counter()
    log_rows = log_until(log_path, start)  # a resume keeps the rows up to its checkpoint
    fields = log_fields(log_rows, bool(args.val_labels), bool(sim_every))
    wall_before = last_wall_s(log_rows)  # seconds the run had taken before this call (resume)
    last_ckpt = start
    step = start
    while step < total:
        n = call_length(step, total, spc, (val_every, sim_every))
        if n not in runners:
            runners[n] = trainer.make_process_train(model_cfg, train_cfg, optimizer, sz["batch_objects"],
                                                    sz["grasps_per_object"], sz["points"], n, mesh)
        state, metrics = runners[n](state, data, base_key)
        m = trainer.host_values(metrics)
        step = int(state.step)
        if not np.all(np.isfinite(m["loss"])):
            bar.close()
            raise SystemExit(f"non-finite loss near step {step}; last good checkpoint: {state_path}")
        row = {"step": step, "loss": float(np.mean(m["loss"])), "grad_norm": float(np.mean(m["grad_norm"])),
               "wall_s": wall_before + time.perf_counter() - t0}
        if validation is not None:
            due = lambda every: step >= total or (every and step % every == 0)  # noqa: E731
            ema = None
            if due(val_every):
                ema = trainer.host_values(state.ema_params)
                row["val_loss"] = validation.loss(ema)
                bar.set_postfix(loss=f"{row['loss']:.4f}", val=f"{row['val_loss']:.4f}")
            if validation.has_sim and due(sim_every):
                ema = trainer.host_values(state.ema_params) if ema is None else ema
                row["val_success"] = validation.success(ema)
            row["wall_s"] = wall_before + time.perf_counter() - t0
        log_rows.append(row)
        if trainer.is_main_process():
            write_log(log_path, log_rows, fields)
        bar.update(n)
        if "val_loss" not in row:
            bar.set_postfix(loss=f"{row['loss']:.4f}")
        if step - last_ckpt >= ckpt_every or step >= total:
            trainer.save_train_state(state_path, state, base_key, model_cfg, train_cfg, extra)
            last_ckpt = step
        if args.time_limit is not None and time.perf_counter() - t_start > args.time_limit:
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
