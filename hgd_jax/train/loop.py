"""Training loop machinery: device-resident data, data parallelism, resumable checkpoints.

- :class:`DeviceDataset`: every training object's cloud and its successful grasps as
  padded arrays on the device; batches are drawn inside the jitted step (no host work
  per step).
- Data parallelism with ``jax.sharding``: a 1-d mesh over all visible devices; the
  batch's object axis is sharded, parameters and optimiser state are replicated.  The
  same code runs on 1 or N devices.
- The random stream depends only on the step number (``fold_in(base_key, step)``), so
  training N steps in one go or in resumed pieces of any size gives the same result.
- Checkpoints (one ``.npz``): params, EMA params, optimiser state, step, base key,
  model / train configs and the data manifest hash; written atomically.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from hgd_jax import files
from hgd_jax.train import checkpoint
from hgd_jax.nn import score_network as model_lib
from hgd_jax.train import step as training

CKPT_FORMAT = "hgd-jax-train-state"
CKPT_VERSION = 1


class DeviceDataset(NamedTuple):
    clouds: jax.Array  # (O, M, 3) float32 metres, object frame
    grasps: jax.Array  # (O, Kmax, 4, 4) float32 successful grasps, padded
    counts: jax.Array  # (O,) int32 number of real grasps per object (>= 1)


def to_device_dataset(records: Sequence, max_grasps: int = 2048, cloud_points: int = 2048,
                      seed: int = 0) -> DeviceDataset:
    """Pack records (objects with ``cloud`` (M, 3) and ``successes()`` (K, 4, 4)) as arrays.

    Objects without a successful grasp are dropped; clouds are resampled to
    ``cloud_points`` points; at most ``max_grasps`` successes per object are kept.
    """
    rng = np.random.default_rng(seed)
    clouds, grasps, counts = [], [], []
    for r in records:
        good = np.asarray(r.successes(), np.float32)
        if len(good) == 0:
            continue
        if len(good) > max_grasps:
            good = good[rng.choice(len(good), max_grasps, replace=False)]
        c = np.asarray(r.cloud, np.float32)
        c = c[rng.choice(len(c), cloud_points, replace=len(c) < cloud_points)]
        pad = np.broadcast_to(np.eye(4, dtype=np.float32), (max_grasps - len(good), 4, 4))
        clouds.append(c)
        grasps.append(np.concatenate([good, pad]))
        counts.append(len(good))
    if not clouds:
        raise ValueError("no object with a successful grasp: nothing to train on")
    return DeviceDataset(jnp.asarray(np.stack(clouds)), jnp.asarray(np.stack(grasps)),
                         jnp.asarray(np.array(counts, np.int32)))


def make_batch_sampler(ds: DeviceDataset, batch_objects: int, grasps_per_object: int, points: int):
    """``sample(key) -> batch`` drawn on device: objects uniformly, their grasps uniformly
    among the real ones, ``points`` cloud points without replacement."""
    num_obj, m = ds.clouds.shape[:2]
    if points > m:
        raise ValueError(f"points={points} > stored cloud size {m}")

    def sample(key):
        ko, kg, kp = jax.random.split(key, 3)
        obj = jax.random.randint(ko, (batch_objects,), 0, num_obj)  # (O,)
        u = jax.random.uniform(kg, (batch_objects, grasps_per_object))
        gi = jnp.minimum((u * ds.counts[obj][:, None]).astype(jnp.int32), ds.counts[obj][:, None] - 1)
        grasps = ds.grasps[obj[:, None], gi]  # (O, K, 4, 4)
        pk = jax.random.split(kp, batch_objects)
        pi = jax.vmap(lambda k: jax.random.permutation(k, m)[:points])(pk)  # (O, N)
        cloud = jnp.take_along_axis(ds.clouds[obj], pi[..., None], axis=1)  # (O, N, 3)
        return {"cloud": cloud, "grasps": grasps}

    return sample


def data_mesh(devices=None) -> Mesh:
    """1-d mesh named 'data' over the given (default: all) devices."""
    devs = np.array(jax.devices() if devices is None else devices)
    return Mesh(devs, ("data",))


def replicate(tree, mesh: Mesh):
    """Place a pytree on every device of the mesh (replicated)."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def make_parallel_train(model_cfg: model_lib.ModelConfig, train_cfg: training.TrainConfig, optimizer,
                        sample_batch, steps_per_call: int, mesh: Mesh):
    """Jitted ``run(state, base_key) -> (state, metrics (steps_per_call,))``.

    Each step draws its batch from ``fold_in(base_key, step)``; the batch's object axis is
    sharded over the mesh (XLA inserts the gradient all-reduce), everything else is
    replicated.  Batch objects must be divisible by the number of devices.
    """
    step_fn = training.make_train_step(model_cfg, optimizer, train_cfg)
    batch_sharding = NamedSharding(mesh, P("data"))
    replicated = NamedSharding(mesh, P())

    def run(state, base_key):
        def body(state, _):
            kb, ks = jax.random.split(jax.random.fold_in(base_key, state.step))
            batch = sample_batch(kb)
            batch = jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, batch_sharding), batch)
            return step_fn(state, batch, ks)

        return jax.lax.scan(body, state, None, length=steps_per_call)

    return jax.jit(run, in_shardings=(replicated, replicated), out_shardings=(replicated, replicated),
                   donate_argnums=(0,))


# --- checkpoints -----------------------------------------------------------------------

def save_train_state(path: str, state: training.TrainState, base_key: jax.Array, model_cfg, train_cfg,
                     extra: dict | None = None) -> None:
    """Atomically write the full training state and its configs to one .npz."""
    arrays = checkpoint.flatten(jax.device_get(state._asdict()), "state")
    record = {"model": model_cfg.to_dict(), "train": dataclasses.asdict(train_cfg),
              "step": int(state.step), "extra": extra or {}}
    arrays["__format__"] = np.array(CKPT_FORMAT)
    arrays["__version__"] = np.array(CKPT_VERSION)
    arrays["__config__"] = np.array(json.dumps(record))
    arrays["__base_key__"] = np.asarray(jax.random.key_data(base_key)
                                        if jax.dtypes.issubdtype(base_key.dtype, jax.dtypes.prng_key) else base_key)
    checkpoint.save_npz(path, arrays)


def load_train_state(path: str, optimizer):
    """-> (state, base_key, model_cfg, train_cfg, record). Clear errors on a foreign file."""
    what = "hgd-jax training checkpoint"
    arrays = checkpoint.read_npz(path, what)
    record = checkpoint.read_record(arrays, path, what, CKPT_FORMAT, CKPT_VERSION)
    try:
        model_cfg = model_lib.ModelConfig.from_dict(record["model"])
        train_cfg = training.TrainConfig(**record["train"])
        base_key = jnp.asarray(files.field(arrays, "__base_key__", path, what))
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, files.FileFormatError):
            raise
        raise files.FileFormatError(path, what, f"bad config record: {type(e).__name__}: {e}") from None
    template = jax.eval_shape(lambda: training.init_state(jax.random.PRNGKey(0), model_cfg, optimizer)._asdict())
    state = training.TrainState(**checkpoint.unflatten_like(template, arrays, "state", source=path, what=what))
    return state, base_key, model_cfg, train_cfg, record


def export_params(ckpt_path: str, out_path: str, optimizer, use_ema: bool = True, meta: dict | None = None):
    """Write the (EMA) parameters of a training checkpoint as a portable parameter file."""
    state, _, model_cfg, _, record = load_train_state(ckpt_path, optimizer)
    params = state.ema_params if use_ema else state.params
    m = {"step": record["step"], "ema": use_ema, **record.get("extra", {}), **(meta or {})}
    checkpoint.save_params(out_path, params, model_cfg, meta=m)
