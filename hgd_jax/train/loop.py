"""Training loop machinery: device-resident data, data parallelism, resumable checkpoints.

- :class:`DeviceDataset`: every training object's cloud and its successful grasps as
  padded arrays on the device; batches are drawn inside the jitted step (no host work
  per step).
- Data parallelism with ``jax.sharding``: a 1-d mesh over all visible devices; the
  batch's object axis is sharded, parameters and optimiser state are replicated.  The
  same code runs on 1 or N devices.
- Several processes (one per host, ``jax.distributed``): :func:`init_distributed` joins the
  run, each process loads only its share of the objects (:func:`load_process_records`,
  object i goes to process i mod P) and :func:`process_dataset` makes them one global array
  whose row p lives on process p's devices (mesh axes "hosts" x "local",
  :func:`process_mesh`).  :func:`make_process_train` draws the global batch as P parts, part p
  from process p's objects with key ``fold_in(key, p)`` (with one process: the batch of
  :func:`make_batch_sampler`, so a one-process run equals :func:`make_parallel_train`); every
  device gathers only its own rows, gradients are averaged over the whole mesh, and only
  process 0 writes checkpoints and parameter files.
- The random stream depends only on the step number (``fold_in(base_key, step)``), so
  training N steps in one go or in resumed pieces of any size gives the same result (over
  several processes: with the same process count, which decides the batch's parts).
- Labelled world shards: :func:`load_process_label_records` gives a process its shards of a
  split (shard i to process i mod P) as records of successful grasps and rebuilt clouds
  (:mod:`hgd_jax.data.label_records`).
- Validation: :func:`fixed_val_batch` (held-out objects, drawn once from a seed) and
  :func:`make_val_loss` (its own jitted DSM loss with the fixed key :func:`val_key`), so the
  same parameters give the same number at every step and after a resume.
- Checkpoints (one ``.npz``): params, EMA params, optimiser state, step, base key,
  model / train configs and what the data was (:func:`data_provenance`: the world's version
  and the data manifest's sha256, carried into the exported parameter file); written
  atomically.
"""
from __future__ import annotations

import dataclasses
import hashlib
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
    normals: jax.Array | None = None  # (O, M, 3) float32 outward unit normals of the cloud points, or None


def _record_normals(r) -> np.ndarray | None:
    """A record's cloud normals (M, 3) float32 when it has finite ones, else None."""
    n = getattr(r, "cloud_normals", None)
    if n is None:
        return None
    n = np.asarray(n, np.float32)
    return n if n.shape == np.shape(r.cloud) and np.all(np.isfinite(n)) else None


def to_device_dataset(records: Sequence, max_grasps: int = 2048, cloud_points: int = 2048,
                      seed: int = 0, with_normals: bool = False) -> DeviceDataset:
    """Pack records (objects with ``cloud`` (M, 3) and ``successes()`` (K, 4, 4)) as arrays.

    Objects without a successful grasp are dropped; clouds are resampled to
    ``cloud_points`` points; at most ``max_grasps`` successes per object are kept.
    ``with_normals``: keep the clouds' normals (``cloud_normals``, the same rows; for the
    partial-view augmentation) when every kept record has finite ones, else ``normals`` is None.
    """
    rng = np.random.default_rng(seed)
    clouds, grasps, counts, normals = [], [], [], []
    for r in records:
        good = np.asarray(r.successes(), np.float32)
        if len(good) == 0:
            continue
        if len(good) > max_grasps:
            good = good[rng.choice(len(good), max_grasps, replace=False)]
        c = np.asarray(r.cloud, np.float32)
        rows = rng.choice(len(c), cloud_points, replace=len(c) < cloud_points)
        pad = np.broadcast_to(np.eye(4, dtype=np.float32), (max_grasps - len(good), 4, 4))
        clouds.append(c[rows])
        n = _record_normals(r) if with_normals else None
        normals.append(None if n is None else n[rows])
        grasps.append(np.concatenate([good, pad]))
        counts.append(len(good))
    if not clouds:
        raise ValueError("no object with a successful grasp: nothing to train on")
    keep_normals = with_normals and all(n is not None for n in normals)
    return DeviceDataset(jnp.asarray(np.stack(clouds)), jnp.asarray(np.stack(grasps)),
                         jnp.asarray(np.array(counts, np.int32)),
                         jnp.asarray(np.stack(normals)) if keep_normals else None)


def make_batch_sampler(ds: DeviceDataset, batch_objects: int, grasps_per_object: int, points: int,
                       partial_views: float = 0.0):
    """``sample(key) -> batch`` drawn on device: objects uniformly, their grasps uniformly
    among the real ones, ``points`` cloud points without replacement.  ``partial_views`` > 0:
    each object's cloud is, with that probability, the ``points`` points of its stored cloud a
    random camera sees (:func:`hgd_jax.perception.partial_views.partial_views`, with
    ``ds.normals`` when present)."""
    num_obj, m = ds.clouds.shape[:2]
    if points > m:
        raise ValueError(f"points={points} > stored cloud size {m}")

    def sample(key):
        if partial_views:
            ko, kg, kp, kv = jax.random.split(key, 4)
        else:
            ko, kg, kp = jax.random.split(key, 3)
        obj = jax.random.randint(ko, (batch_objects,), 0, num_obj)  # (O,)
        u = jax.random.uniform(kg, (batch_objects, grasps_per_object))
        gi = jnp.minimum((u * ds.counts[obj][:, None]).astype(jnp.int32), ds.counts[obj][:, None] - 1)
        grasps = ds.grasps[obj[:, None], gi]  # (O, K, 4, 4)
        pk = jax.random.split(kp, batch_objects)
        if partial_views:
            vk = jax.random.split(kv, batch_objects)
            return {"cloud": _viewed_clouds(ds.clouds[obj], None if ds.normals is None else ds.normals[obj], pk, vk,
                                            points, partial_views), "grasps": grasps}
        pi = jax.vmap(lambda k: jax.random.permutation(k, m)[:points])(pk)  # (O, N)
        cloud = jnp.take_along_axis(ds.clouds[obj], pi[..., None], axis=1)  # (O, N, 3)
        return {"cloud": cloud, "grasps": grasps}

    return sample


def _viewed_clouds(clouds, normals, perm_keys, view_keys, points: int, prob: float):
    """(O, points, 3): each object's stored cloud (O, M, 3) permuted by its ``perm_keys`` row (the
    first ``points`` rows are what a batch without views draws), then, with probability ``prob``,
    replaced by the points a random camera sees (``view_keys``)."""
    from hgd_jax.perception import partial_views as views

    m = clouds.shape[1]
    pi = jax.vmap(lambda k: jax.random.permutation(k, m))(perm_keys)  # (O, M)
    cloud = jnp.take_along_axis(clouds, pi[..., None], axis=1)
    nrm = None if normals is None else jnp.take_along_axis(normals, pi[..., None], axis=1)
    return views.partial_views(cloud, view_keys, prob, points, nrm)


def data_mesh(devices=None) -> Mesh:
    """1-d mesh named 'data' over the given (default: all) devices."""
    devs = np.array(jax.devices() if devices is None else devices)
    return Mesh(devs, ("data",))


def replicate(tree, mesh: Mesh):
    """Place a pytree on every device of the mesh (replicated).  A mesh over several processes
    takes each process's host copy (they must be equal: same seeds, same checkpoint)."""
    sharding = NamedSharding(mesh, P())
    if not sharding.is_fully_addressable:
        tree = host_values(tree)
    return jax.device_put(tree, sharding)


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


# --- several processes (one per host) ----------------------------------------------------

HOSTS, LOCAL = "hosts", "local"  # the mesh axes of :func:`process_mesh`


def _env_int(name: str) -> int | None:
    v = os.environ.get(name, "").strip()
    return int(v) if v else None


def init_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> tuple[int, int]:
    """Join a run of several processes, one per host -> (process index, process count).

    Arguments left None come from ``$JAX_COORDINATOR_ADDRESS`` (host:port of process 0),
    ``$JAX_NUM_PROCESSES`` and ``$JAX_PROCESS_ID``.  ``jax.distributed.initialize`` runs when a
    coordinator is given or more than one process is asked for; otherwise (one process) nothing
    is initialised and the answer is (0, 1).  Call it before anything touches a device.
    """
    addr = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    count = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    pid = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    if addr is None and (count or 1) == 1:
        return 0, 1
    if addr is None:
        raise ValueError(f"{count} processes need a coordinator address (host:port of process 0)")
    if count is not None and count < 1:
        raise ValueError(f"the process count must be >= 1, got {count}")
    if pid is not None and count is not None and not 0 <= pid < count:
        raise ValueError(f"process id {pid} must lie in [0, {count})")
    jax.distributed.initialize(coordinator_address=addr, num_processes=count, process_id=pid)
    return jax.process_index(), jax.process_count()


def is_main_process() -> bool:
    """True in process 0 (the one that writes files), and in a run of one process."""
    return jax.process_index() == 0


def process_share(items: Sequence, process_index: int | None = None, process_count: int | None = None) -> list:
    """This process's share of an ordered sequence: item i when ``i % process_count == process_index``
    (default: ``jax.process_index()`` / ``jax.process_count()``)."""
    p = jax.process_index() if process_index is None else int(process_index)
    n = jax.process_count() if process_count is None else int(process_count)
    if not 0 <= p < n:
        raise ValueError(f"process_index {p} must lie in [0, {n})")
    return list(items)[p::n]


def load_process_records(root, split: str | None = None, process_index: int | None = None,
                         process_count: int | None = None) -> list:
    """This process's objects of a dataset directory (``experiments.make_dataset``): the manifest's
    objects of ``split`` in manifest order, shared by :func:`process_share`; only those shards are
    read."""
    from hgd_jax.data import dataset as data_lib

    m = data_lib.read_manifest(root)
    entries = [e for e in m["objects"] if split is None or e["split"] == split]
    return [data_lib.load_shard(os.path.join(os.fspath(root), e["shard"]))
            for e in process_share(entries, process_index, process_count)]


def load_process_label_records(root, split: str, *, num_points: int, cache_path: str | None = None,
                                min_successes: int = 1, workers: int = 1, max_shards: int | None = None,
                                process_index: int | None = None, process_count: int | None = None,
                                progress: bool = True):
    """This process's objects of a folder of labelled world shards (``experiments.make_dataset
    --world``): the shards of ``split`` in manifest order (``max_shards`` of them evenly spaced,
    :func:`hgd_jax.data.label_records.spread_entries`), shared by :func:`process_share` (shard i
    of those goes to process i mod P, so a process reads only its shards); each object's
    successful grasps and its surface cloud (:func:`hgd_jax.data.label_records.load_success_records`).
    ValueError when there are fewer shards than processes."""
    from hgd_jax.data import label_records

    every = label_records.spread_entries(label_records.label_entries(root, split), max_shards)
    mine = process_share(every, process_index, process_count)
    if not mine:
        n = jax.process_count() if process_count is None else int(process_count)
        raise ValueError(f"{root}: split {split!r} has {len(every)} shards for {n} processes: one process would "
                         "train on nothing (label more shards, or make them smaller)")
    return label_records.load_success_records(root, split, mine, num_points=num_points, cache_path=cache_path,
                                              min_successes=min_successes, workers=workers, progress=progress)


def process_mesh(devices=None) -> Mesh:
    """2-d mesh ("hosts", "local"): row p holds process p's devices (every process must have
    the same number).  One process: one row of all its devices."""
    devs = list(jax.devices() if devices is None else devices)
    procs = sorted({d.process_index for d in devs})
    rows = [sorted((d for d in devs if d.process_index == p), key=lambda d: d.id) for p in procs]
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"processes hold different device counts: {[len(r) for r in rows]}")
    return Mesh(np.array(rows), (HOSTS, LOCAL))


class ProcessDataset(NamedTuple):
    """Training objects of every process as one global array: row p (the leading axis, sharded
    over the mesh's "hosts" axis, replicated over "local") holds process p's objects, padded to
    the largest count; ``num_objects`` (P,) says how many of each row are real."""

    clouds: jax.Array  # (P, O, M, 3) float32 metres, object frame
    grasps: jax.Array  # (P, O, Kmax, 4, 4) float32 successful grasps, padded
    counts: jax.Array  # (P, O) int32 real grasps per object (>= 1; 1 for padding objects)
    num_objects: jax.Array  # (P,) int32
    normals: jax.Array | None = None  # (P, O, M, 3) float32 outward unit normals, or None


def process_dataset(local: DeviceDataset, mesh: Mesh) -> ProcessDataset:
    """This process's :class:`DeviceDataset` as its row of the global :class:`ProcessDataset`.

    Every process calls it (collectively) with its own objects; object counts may differ (rows
    are padded to the largest), cloud sizes and grasp capacities must not."""
    local = jax.tree_util.tree_map(np.asarray, local)
    n_proc = mesh.shape[HOSTS]
    if n_proc != jax.process_count():
        raise ValueError(f"mesh has {n_proc} host rows for {jax.process_count()} processes")
    n = len(local.counts)
    shapes = np.array([n, *local.clouds.shape[1:], *local.grasps.shape[1:2]], np.int64)
    if n_proc > 1:
        from jax.experimental import multihost_utils

        every = np.asarray(multihost_utils.process_allgather(shapes)).reshape(n_proc, -1)
        if np.any(every[:, 1:] != every[0, 1:]):
            raise ValueError(f"processes hold clouds / grasp capacities of different sizes: {every[:, 1:].tolist()}")
        width = int(every[:, 0].max())
    else:
        width = n
    pad = width - n

    def padded(x, fill):
        return np.concatenate([x, np.broadcast_to(fill, (pad, *x.shape[1:]))])[None] if pad else x[None]

    rows = ProcessDataset(padded(local.clouds, np.float32(0)), padded(local.grasps, np.eye(4, dtype=np.float32)),
                          padded(local.counts, np.int32(1)), np.array([n], np.int32),
                          None if local.normals is None else padded(local.normals, np.float32(0)))
    sharding = NamedSharding(mesh, P(HOSTS))
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_process_local_data(sharding, x, (n_proc, *x.shape[1:])), rows)


def make_process_batch_sampler(batch_objects: int, grasps_per_object: int, points: int, mesh: Mesh,
                               partial_views: float = 0.0):
    """``sample(data: ProcessDataset, key) -> batch`` (object axis sharded over the whole mesh).

    Part p of the batch (``batch_objects / P`` objects) is drawn from process p's objects with
    ``fold_in(key, p)`` (``key`` itself when P = 1) exactly as :func:`make_batch_sampler` draws
    a batch (with the same ``partial_views`` probability); each device gathers only its own rows
    of its process's part."""
    n_proc, n_local = mesh.shape[HOSTS], mesh.shape[LOCAL]
    if batch_objects % (n_proc * n_local):
        raise ValueError(f"batch_objects={batch_objects} must be a multiple of the {n_proc * n_local} devices")
    part, rows = batch_objects // n_proc, batch_objects // (n_proc * n_local)

    def local(data: ProcessDataset, key):
        clouds, grasps, counts = data.clouds[0], data.grasps[0], data.counts[0]
        m = clouds.shape[1]
        if points > m:
            raise ValueError(f"points={points} > stored cloud size {m}")
        p, l = jax.lax.axis_index(HOSTS), jax.lax.axis_index(LOCAL)
        key = key if n_proc == 1 else jax.random.fold_in(key, p)
        if partial_views:
            ko, kg, kp, kv = jax.random.split(key, 4)
        else:
            ko, kg, kp = jax.random.split(key, 3)
        mine = lambda x: jax.lax.dynamic_slice_in_dim(x, l * rows, rows)  # noqa: E731 - this device's rows
        obj = mine(jax.random.randint(ko, (part,), 0, data.num_objects[0]))
        u = mine(jax.random.uniform(kg, (part, grasps_per_object)))
        pk = mine(jax.random.split(kp, part))
        gi = jnp.minimum((u * counts[obj][:, None]).astype(jnp.int32), counts[obj][:, None] - 1)
        if partial_views:
            normals = None if data.normals is None else data.normals[0][obj]
            cloud = _viewed_clouds(clouds[obj], normals, pk, mine(jax.random.split(kv, part)), points, partial_views)
            return {"cloud": cloud, "grasps": grasps[obj[:, None], gi]}
        pi = jax.vmap(lambda k: jax.random.permutation(k, m)[:points])(pk)  # (rows, N)
        cloud = jnp.take_along_axis(clouds[obj], pi[..., None], axis=1)
        return {"cloud": cloud, "grasps": grasps[obj[:, None], gi]}

    return jax.shard_map(local, mesh=mesh, in_specs=(P(HOSTS), P()), out_specs=P((HOSTS, LOCAL)))


def make_process_train(model_cfg: model_lib.ModelConfig, train_cfg: training.TrainConfig, optimizer,
                       batch_objects: int, grasps_per_object: int, points: int, steps_per_call: int, mesh: Mesh):
    """Jitted ``run(state, data: ProcessDataset, base_key) -> (state, metrics (steps_per_call,))``
    over a :func:`process_mesh`: step s draws its batch (:func:`make_process_batch_sampler`) and
    its noise from ``fold_in(base_key, s)``, the loss is the mean over the global batch, so the
    gradient is averaged over every device of every process; state and metrics are replicated.
    ``train_cfg.partial_views`` > 0 turns the partial-view augmentation on (``data.normals`` used
    when present)."""
    step_fn = training.make_train_step(model_cfg, optimizer, train_cfg)
    sample = make_process_batch_sampler(batch_objects, grasps_per_object, points, mesh, train_cfg.partial_views)
    replicated = NamedSharding(mesh, P())
    rows = NamedSharding(mesh, P(HOSTS))

    def run(state, data, base_key):
        def body(state, _):
            kb, ks = jax.random.split(jax.random.fold_in(base_key, state.step))
            return step_fn(state, sample(data, kb), ks)

        return jax.lax.scan(body, state, None, length=steps_per_call)

    return jax.jit(run, in_shardings=(replicated, rows, replicated), out_shardings=(replicated, replicated),
                   donate_argnums=(0,))


def host_values(tree):
    """A pytree of (replicated) arrays as numpy on this host, also when the arrays span several
    processes (each process reads its own copy)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.is_fully_replicated:
                raise ValueError(f"array of shape {x.shape} is split over processes; gather it first")
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)
    return jax.tree_util.tree_map(one, tree)


# --- validation ------------------------------------------------------------------------

VAL_STREAM = 0x7A1  # folded into the run's seed for the validation batch and its noise


class ValBatch(NamedTuple):
    """A fixed validation batch in chunks of ``C`` objects (host or device arrays)."""

    cloud: np.ndarray  # (B, C, N, 3) float32 metres, object frame
    grasps: np.ndarray  # (B, C, K, 4, 4) float32 successful grasps
    mask: np.ndarray  # (B, C, K) bool: real grasps (False: padding, and every grasp of a padding object)


def fixed_val_batch(records: Sequence, num_objects: int, grasps_per_object: int, points: int, chunk_objects: int,
                    seed: int = 0) -> ValBatch:
    """The validation batch of held-out ``records`` (with ``cloud`` and ``successes()``): every
    object, or ``num_objects`` of them evenly spaced over the list (the label shards are ordered
    by family, so the pick spans the families); per object ``min(grasps_per_object, successes)``
    distinct successful grasps and ``points`` distinct cloud points, all drawn from
    ``[seed, VAL_STREAM]``; padded to whole chunks of ``chunk_objects`` objects."""
    recs = [r for r in records if len(r.successes())]
    if not recs:
        raise ValueError("no validation object with a successful grasp")
    if num_objects < 1 or grasps_per_object < 1 or chunk_objects < 1:
        raise ValueError("num_objects, grasps_per_object and chunk_objects must be >= 1")
    if len(recs) > num_objects:
        recs = [recs[i] for i in np.unique(np.round(np.linspace(0, len(recs) - 1, num_objects)).astype(int))]
    rng = np.random.default_rng([int(seed), VAL_STREAM])
    n = -(-len(recs) // chunk_objects) * chunk_objects
    cloud = np.zeros((n, points, 3), np.float32)
    grasps = np.broadcast_to(np.eye(4, dtype=np.float32), (n, grasps_per_object, 4, 4)).copy()
    mask = np.zeros((n, grasps_per_object), bool)
    for i, r in enumerate(recs):
        c, g = np.asarray(r.cloud, np.float32), np.asarray(r.successes(), np.float32)
        if len(c) < points:
            raise ValueError(f"validation object {getattr(r, 'name', i)!r} has {len(c)} cloud points, "
                             f"fewer than {points}")
        cloud[i] = c[rng.choice(len(c), points, replace=False)]
        k = min(grasps_per_object, len(g))
        grasps[i, :k] = g[rng.choice(len(g), k, replace=False)]
        mask[i, :k] = True
    for i in range(len(recs), n):  # padding objects: a real cloud, no grasp counted
        cloud[i] = cloud[0]
    shape = lambda x: x.reshape(n // chunk_objects, chunk_objects, *x.shape[1:])  # noqa: E731
    return ValBatch(shape(cloud), shape(grasps), shape(mask))


def val_key(seed: int) -> jax.Array:
    """The validation noise key of a run seeded ``seed`` (the same at every step and on resume)."""
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), VAL_STREAM)


def make_val_loss(model_cfg: model_lib.ModelConfig):
    """Jitted ``val_loss(params, batch: ValBatch, key) -> ()``: the DSM loss of
    :func:`hgd_jax.diffusion.score_matching.dsm_loss` over every real grasp of ``batch``, one
    chunk at a time (``lax.map``; chunk b draws its noise levels and noise from
    ``split(key, B)[b]``), so fixed params, batch and key give one number."""
    from hgd_jax.diffusion import score_matching as diffusion

    def val_loss(params, batch: ValBatch, key):
        keys = jax.random.split(key, batch.cloud.shape[0])

        def chunk(args):
            cloud, grasps, mask, k = args
            loss, _ = diffusion.dsm_loss(params, {"cloud": cloud, "grasps": grasps, "mask": mask}, k, model_cfg)
            return loss * jnp.sum(mask)  # the chunk's error sum (/ 6)

        sums = jax.lax.map(chunk, (batch.cloud, batch.grasps, batch.mask, keys))
        return jnp.sum(sums) / jnp.maximum(jnp.sum(batch.mask), 1)

    return jax.jit(val_loss)


# --- what the data was ------------------------------------------------------------------

def data_provenance(root) -> dict:
    """What a run trains on, for its checkpoints and parameter file: ``data_manifest_sha256``
    (sha256 of the bytes of ``<root>/manifest.json``: a dataset of ``experiments.make_dataset``
    or a folder of labelled world shards) and ``world_version`` (the version of
    ``hgd_jax.objects.world`` the labels were made from, as the manifest records it: a label
    manifest's ``world_version``, or a dataset config's; None when it records none).  Both None
    when ``root`` is None or holds no manifest (e.g. ACRONYM files read directly)."""
    path = None if root is None else os.path.join(os.fspath(root), "manifest.json")
    if path is None or not os.path.isfile(path):
        return {"world_version": None, "data_manifest_sha256": None}
    with open(path, "rb") as f:
        raw = f.read()
    m = files.read_json(path, "data manifest")
    version = m.get("world_version") if isinstance(m, dict) else None
    if version is None and isinstance(m, dict) and isinstance(m.get("config"), dict):
        version = m["config"].get("world_version")
    return {"world_version": None if version is None else str(version),
            "data_manifest_sha256": hashlib.sha256(raw).hexdigest()}


# --- checkpoints -----------------------------------------------------------------------

def save_train_state(path: str, state: training.TrainState, base_key: jax.Array, model_cfg, train_cfg,
                     extra: dict | None = None) -> None:
    """Atomically write the full training state and its configs to one .npz (process 0 only:
    in the other processes of a multi-process run this writes nothing)."""
    if not is_main_process():
        return
    if jax.dtypes.issubdtype(base_key.dtype, jax.dtypes.prng_key):
        base_key = jax.random.key_data(base_key)
    state, base_key = host_values((state, base_key))
    arrays = checkpoint.flatten(state._asdict(), "state")
    record = {"model": model_cfg.to_dict(), "train": dataclasses.asdict(train_cfg),
              "step": int(state.step), "extra": extra or {}}
    arrays["__format__"] = np.array(CKPT_FORMAT)
    arrays["__version__"] = np.array(CKPT_VERSION)
    arrays["__config__"] = np.array(json.dumps(record))
    arrays["__base_key__"] = np.asarray(base_key)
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
    """Write the (EMA) parameters of a training checkpoint as a portable parameter file (process 0
    only).  Its metadata: step, ema, the checkpoint's ``extra`` record and ``meta``; always with
    ``world_version`` and ``data_manifest_sha256`` (None where the run did not record them)."""
    if not is_main_process():
        return
    state, _, model_cfg, _, record = load_train_state(ckpt_path, optimizer)
    params = state.ema_params if use_ema else state.params
    m = {"step": record["step"], "ema": use_ema, **dict.fromkeys(checkpoint.PROVENANCE_KEYS),
         **record.get("extra", {}), **(meta or {})}
    checkpoint.save_params(out_path, params, model_cfg, meta=m)
