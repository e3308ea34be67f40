"""Data-parallel training and sharded sampling on 1, 2, 4, ... devices of one host.

    python -m benchmarks.multi_gpu --out benchmarks/results/multi-gpu-<machine>.json   # GPU host
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m benchmarks.multi_gpu --small  # CPU check

Training: steps/s and samples/s with the same per-device batch (global batch = per-device
objects x devices), scaling efficiency vs 1 device, and - for one global batch - the loss
curve on n devices against the 1-device curve from the same initial state (they must
match up to float reduction order).  Sampling: objects x grasps split over the devices
(:func:`hgd_jax.diffusion.grasp_sampler.make_sharded_sampler`), grasps/s vs device count.  Synthetic
data (random clouds and grasps): speed does not depend on the data.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.latency import random_cloud, random_targets
from hgd_jax import atomic, se3
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training


def synthetic_dataset(n_obj: int, points: int, grasps: int, seed: int = 0) -> trainer.DeviceDataset:
    rng = np.random.default_rng(seed)
    clouds = (rng.normal(size=(n_obj, points, 3)) * [0.04, 0.03, 0.08]).astype(np.float32)
    rot = np.asarray(se3.random_rotation(jax.random.PRNGKey(seed), (n_obj * grasps,)))
    g = np.tile(np.eye(4, dtype=np.float32), (n_obj * grasps, 1, 1))
    g[:, :3, :3], g[:, :3, 3] = rot, rng.normal(size=(n_obj * grasps, 3)) * 0.05
    return trainer.DeviceDataset(jnp.asarray(clouds), jnp.asarray(g.reshape(n_obj, grasps, 4, 4)),
                                 jnp.full((n_obj,), grasps, jnp.int32))


def _fresh(tree):
    """A copy (the training step donates its state; replicating onto one device may alias)."""
    return jax.tree_util.tree_map(jnp.copy, tree)


def _timed(fn, args, repeats):
    jax.block_until_ready(fn(*args()))  # compile + warm-up
    ts = []
    for _ in range(repeats):
        a = args()
        t = time.perf_counter()
        jax.block_until_ready(fn(*a))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def train_case(cfg, ds, devices, per_dev_objects, grasps, points, steps, repeats, state0, base):
    mesh = trainer.data_mesh(devices)
    tcfg = training.TrainConfig()
    opt = training.make_optimizer(tcfg)
    sample = trainer.make_batch_sampler(ds, per_dev_objects * len(devices), grasps, points)
    run = trainer.make_parallel_train(cfg, tcfg, opt, sample, steps, mesh)
    holder = {"s": trainer.replicate(_fresh(state0), mesh)}
    key = trainer.replicate(base, mesh)

    def call():
        holder["s"], m = run(holder["s"], key)
        return m["loss"]

    med = _timed(call, lambda: (), repeats)
    return dict(devices=len(devices), global_objects=per_dev_objects * len(devices), steps_per_s=steps / med,
                samples_per_s=steps * per_dev_objects * len(devices) * grasps / med)


def loss_curve(cfg, ds, devices, objects, grasps, points, steps, state0, base):
    mesh = trainer.data_mesh(devices)
    tcfg = training.TrainConfig()
    opt = training.make_optimizer(tcfg)
    run = trainer.make_parallel_train(cfg, tcfg, opt, trainer.make_batch_sampler(ds, objects, grasps, points),
                                      steps, mesh)
    _, m = run(trainer.replicate(_fresh(state0), mesh), trainer.replicate(base, mesh))
    return np.asarray(m["loss"])


def sample_case(cfg, sc, params, devices, per_dev_objects, grasps, points, repeats):
    mesh = trainer.data_mesh(devices)
    n_obj = per_dev_objects * len(devices)
    fn = sampling.make_sharded_sampler(cfg, sc, grasps, mesh)
    counter = iter(range(10**9))

    def args():
        k = jax.random.PRNGKey(next(counter))
        kc, kt, ks = jax.random.split(k, 3)
        clouds = jax.vmap(lambda kk: random_cloud(kk, points))(jax.random.split(kc, n_obj))
        return (params, clouds, jax.random.split(ks, n_obj), sampler_lib.default_knobs(), random_targets(kt, n_obj),
                guidance.default_knobs(), jnp.eye(4))

    med = _timed(fn, args, repeats)
    return dict(devices=len(devices), objects=n_obj, grasps=grasps, seconds=med, grasps_per_s=n_obj * grasps / med)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="CPU check: small model, short schedule, tiny batches")
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default 1,2,4,8 up to all)")
    ap.add_argument("--per-device-objects", type=int, default=None, help="training objects per device (paper: 32 on 1 GPU)")
    ap.add_argument("--sample-objects", type=int, default=None, help="sampling objects per device")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    n_all = jax.device_count()
    counts = [int(c) for c in args.devices.split(",")] if args.devices else [c for c in (1, 2, 4, 8) if c <= n_all]
    if max(counts) > n_all:
        raise SystemExit(f"asked for {max(counts)} devices, {n_all} visible")
    small = args.small
    cfg = model_lib.small_config() if small else model_lib.ModelConfig()
    sc = sampler_lib.small_sampler_config() if small else sampler_lib.SamplerConfig()
    pdo = args.per_device_objects or (2 if small else 32)
    spo = args.sample_objects or (2 if small else 16)
    grasps, points = (4, 64) if small else (32, 1024)
    s_grasps = 4 if small else 100
    steps = 4 if small else 50
    repeats = args.repeats or (2 if small else 5)
    ds = synthetic_dataset(max(8, pdo * max(counts)), 2 * points, 64)
    k_init, base = jax.random.split(jax.random.PRNGKey(0))
    opt = training.make_optimizer(training.TrainConfig())
    state0 = training.init_state(k_init, cfg, opt)
    devs = jax.devices()
    dev_name = getattr(devs[0], "device_kind", devs[0].platform)
    rows_t, rows_s = [], []
    for n in counts:
        rows_t.append(train_case(cfg, ds, devs[:n], pdo, grasps, points, steps, repeats, state0, base))
        rows_s.append(sample_case(cfg, sc, state0.params, devs[:n], spo, s_grasps, points, repeats))
        print(json.dumps(rows_t[-1]), json.dumps(rows_s[-1]), flush=True)
    for r in rows_t:
        r["efficiency"] = r["samples_per_s"] / (rows_t[0]["samples_per_s"] * r["devices"] / rows_t[0]["devices"])
    for r in rows_s:
        r["efficiency"] = r["grasps_per_s"] / (rows_s[0]["grasps_per_s"] * r["devices"] / rows_s[0]["devices"])
    # same global batch on 1 and on the most devices: the loss curves must agree
    g_obj = pdo * max(counts)
    c1 = loss_curve(cfg, ds, devs[:1], g_obj, grasps, points, steps, state0, base)
    cn = loss_curve(cfg, ds, devs[:max(counts)], g_obj, grasps, points, steps, state0, base)
    curve = dict(devices=max(counts), global_objects=g_obj, steps=steps, loss_1=c1.tolist(), loss_n=cn.tolist(),
                 max_abs_diff=float(np.max(np.abs(c1 - cn))))
    print(f"\nDevice: {dev_name} x {n_all}; jax {jax.__version__}; model {'small' if small else 'paper'}")
    print("| devices | train steps/s | train samples/s | efficiency | sampling grasps/s | efficiency |")
    print("|---|---|---|---|---|---|")
    for t, s in zip(rows_t, rows_s):
        print(f"| {t['devices']} | {t['steps_per_s']:.2f} | {t['samples_per_s']:.0f} | {t['efficiency']:.2f} | "
              f"{s['grasps_per_s']:.0f} | {s['efficiency']:.2f} |")
    print(f"loss curve, global batch {g_obj} objects, 1 vs {max(counts)} devices: max |diff| {curve['max_abs_diff']:.2e}")
    if args.out:
        atomic.atomic_write_text(args.out, json.dumps(dict(device=dev_name, device_count=n_all, jax=jax.__version__,
                                                           small=small, train=rows_t, sample=rows_s,
                                                           loss_curve=curve), indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
