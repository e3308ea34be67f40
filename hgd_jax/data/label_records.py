"""Training data from labelled world shards: per object, its labelled grasps and a cloud on its surface.

Label shards (:mod:`hgd_jax.data.label_shards`) hold object ids, seeds and grasps with outcome
codes, no clouds.  Each object is rebuilt from its world spec
(``resolve_world(shard.world).make(spec)``) and sampled: :func:`object_cloud`, ``num_points``
points on the surface the simulator sees, seeded by the object id (:func:`cloud_seed`), object
frame, metres, rounded to float16 (0.12 mm for |x| < 0.5 m: the cache's precision, so a cloud
read back from the cache equals a fresh one bit for bit).  The world is deterministic from
seeds, so the clouds are a function of (world, world version, object id, num_points).

- :func:`label_entries`: the manifest entries of one split, in order (clear errors for a folder
  without ``manifest.json`` and for a split without shards); :func:`spread_entries` picks some
  of them evenly spaced (so that a folder carrying only those shards trains the same).
- :func:`read_label_split`: the grasps of those shards as one :class:`LabelSplit` (object
  specs, poses, outcome codes); every shard must carry the manifest's settings hash, and the
  world's code must build the version the labels were made from (else the rebuilt clouds are
  not the labelled objects).
- cloud cache: :func:`read_cloud_cache` / :func:`write_cloud_cache` (one compressed npz of
  float16 clouds, keys :func:`cloud_key` ``world|object_id``, written atomically) and
  :func:`clouds_for` (cached clouds, the missing ones rebuilt, optionally in worker processes).
- :func:`success_records`: every object with its successful grasps (``outcome ==
  success_code``) as a :class:`LabelRecord` (what :func:`hgd_jax.train.loop.to_device_dataset`
  packs); objects with fewer than ``min_successes`` are left out and named;
  :func:`load_success_records` does all of it for some shards of a split (the trainer's entry).

Used by ``experiments.train --labels`` (the score network: successes only) and
``experiments.train_discriminator --labels`` (every grasp with its code).
"""
from __future__ import annotations

import concurrent.futures
import io
import multiprocessing
import os
import zlib
from typing import NamedTuple, Sequence

import numpy as np

from hgd_jax import files

CLOUD_DTYPE = np.float16  # stored clouds (cache and training arrays alike)
CLOUD_STREAM = 17  # first word of every object's cloud seed
CACHE_WHAT = "label cloud cache"


def cloud_seed(object_id: str) -> list:
    """The seed of an object's cloud: ``[17, crc32(object_id)]``."""
    return [CLOUD_STREAM, zlib.crc32(object_id.encode())]


def object_cloud(world_name: str, spec, num_points: int) -> np.ndarray:
    """The (num_points, 3) float32 surface cloud of one world object (object frame, metres),
    rounded to float16; picklable, for worker processes."""
    from hgd_jax.data.label_shards import resolve_world
    from hgd_jax.objects.pointcloud import sample_surface

    obj = resolve_world(world_name).make(spec)
    pts = sample_surface(obj, int(num_points), seed=cloud_seed(spec.object_id)).points
    return np.asarray(pts, np.float32).astype(CLOUD_DTYPE).astype(np.float32)


def cloud_key(world_name: str, object_id: str) -> str:
    """Cache key of an object's cloud (npz keys hold no '/')."""
    return f"{world_name}|{object_id}".replace("/", ":")


def read_cloud_cache(path, num_points: int, damaged_ok: bool = False) -> dict:
    """``{cloud_key: (num_points, 3) float32}`` of a cache file ({} when ``path`` is empty or
    missing; entries of another size are left out).  A damaged file raises
    :class:`hgd_jax.files.FileFormatError`, or reads as {} with ``damaged_ok``."""
    if not path or not os.path.isfile(path):
        return {}
    try:
        arrays = files.read_npz(path, CACHE_WHAT)
    except files.FileFormatError:
        if damaged_ok:
            return {}
        raise
    return {k: v.astype(np.float32) for k, v in arrays.items() if v.shape == (int(num_points), 3)}


def write_cloud_cache(path, clouds: dict) -> None:
    """Write ``clouds`` (``{cloud_key: (N, 3)}``) as one compressed float16 npz, atomically
    (nothing when ``path`` is empty)."""
    if not path:
        return
    from hgd_jax.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v).astype(CLOUD_DTYPE) for k, v in clouds.items()})
    atomic_write_bytes(os.fspath(path), buf.getvalue())


def clouds_for(specs: Sequence, world_name: str, num_points: int, cache: dict, workers: int = 1,
               progress: bool = True) -> list:
    """The clouds of world ``specs`` (list of (num_points, 3) float32), from ``cache`` or rebuilt
    by :func:`object_cloud` (in ``workers`` processes when > 1) and added to ``cache``."""
    todo = [s for s in specs if cloud_key(world_name, s.object_id) not in cache]
    if todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="object clouds", unit="obj", disable=not progress)
        if workers > 1 and len(todo) > 1:
            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as ex:
                futs = {ex.submit(object_cloud, world_name, s, num_points): s for s in todo}
                for f in concurrent.futures.as_completed(futs):
                    cache[cloud_key(world_name, futs[f].object_id)] = f.result()
                    bar.update(1)
        else:
            for s in todo:
                cache[cloud_key(world_name, s.object_id)] = object_cloud(world_name, s, num_points)
                bar.update(1)
        bar.close()
    return [cache[cloud_key(world_name, s.object_id)] for s in specs]


# --------------------------------------------------------------------------- label folders


def _manifest_path(root) -> str:
    """``root/manifest.json``; FileNotFoundError naming the process parts to merge when there are some."""
    from hgd_jax.data import label_shards as ls

    root = os.fspath(root)
    path = os.path.join(root, ls.MANIFEST)
    if not os.path.isfile(path):
        parts = [os.path.basename(p) for p in ls.folder_manifests(root)] if os.path.isdir(root) else []
        hint = (f"it holds {', '.join(parts)}: merge them with python -m experiments.make_dataset --merge --out {root}"
                if parts else "label one with python -m experiments.make_dataset --world --out DIR (docs/labels.md)")
        raise FileNotFoundError(f"{root}: no {ls.MANIFEST}, not a label folder; {hint}")
    return path


def label_manifest(root) -> dict:
    """``root/manifest.json`` of a label folder (FileNotFoundError as :func:`label_entries`)."""
    from hgd_jax.data import label_shards as ls

    return ls.read_label_manifest(_manifest_path(root))


def label_entries(root, split: str, missing_ok: bool = False) -> list:
    """The entries of ``root/manifest.json`` for ``split``, in manifest order (by shard index).

    FileNotFoundError for a folder without ``manifest.json`` (naming the process parts to
    merge when there are some); ValueError when the split has no shard (naming the splits
    that have), or [] with ``missing_ok``."""
    m = label_manifest(root)
    entries = [e for e in m.get("shards", []) if e.get("split") == split]
    if not entries and not missing_ok:
        have = {}
        for e in m.get("shards", []):
            have[e.get("split")] = have.get(e.get("split"), 0) + 1
        listed = ", ".join(f"{s} ({n} shards)" for s, n in sorted(have.items())) or "none"
        raise ValueError(f"{os.fspath(root)}: no shards of split {split!r} in manifest.json (splits there: {listed})")
    return sorted(entries, key=lambda e: int(e["index"]))


def spread_entries(entries: Sequence[dict], max_shards: int | None) -> list:
    """At most ``max_shards`` of ``entries``, evenly spaced over their order (all when None or
    enough): a split's shards are ordered by family, so the pick spans the families."""
    entries = list(entries)
    if max_shards is None or len(entries) <= int(max_shards):
        return entries
    if int(max_shards) < 1:
        raise ValueError(f"max_shards must be >= 1, got {max_shards}")
    keep = np.unique(np.round(np.linspace(0, len(entries) - 1, int(max_shards))).astype(int))
    return [entries[i] for i in keep]


class LabelSplit(NamedTuple):
    """The grasps of some shards of one split (host arrays; object frame, metres)."""

    root: str
    split: str
    world: str  # object source: "world" | "procedural"
    world_version: str
    settings_hash: str
    specs: tuple  # ObjectSpec per object, shard by shard
    grasp_object: np.ndarray  # (M,) int64 index into specs
    poses: np.ndarray  # (M, 4, 4) float32 gripper -> object
    outcome: np.ndarray  # (M,) int64 codes into outcome_names
    outcome_names: tuple
    success_code: int
    shards: tuple  # (index, content_sha256) of every shard read, in order

    @property
    def success(self) -> np.ndarray:
        return self.outcome == self.success_code

    def successes_per_object(self) -> np.ndarray:
        """(len(specs),) int64 count of successful grasps of each object."""
        return np.bincount(self.grasp_object[self.success], minlength=len(self.specs))


def read_label_split(root, split: str, entries: Sequence[dict] | None = None, max_objects: int | None = None,
                     verify: bool = True) -> LabelSplit:
    """The grasps of ``split``'s shards in ``root`` (``entries``: some of :func:`label_entries`,
    e.g. one process's share; default all), the first ``max_objects`` objects when given.

    ``verify``: each file's sha256 against its entry (FileFormatError on a mismatch).
    ValueError when a shard's settings hash differs from the manifest's (shards of other
    settings copied in), when shards disagree on world or outcome codes, or when the labels'
    world version is not the one this code builds."""
    from hgd_jax.data import label_shards as ls
    from hgd_jax.objects.world import ObjectSpec

    root = os.fspath(root)
    manifest = label_manifest(root)
    if entries is None:
        entries = label_entries(root, split)
    specs, obj, poses, outcome, shards, first = [], [], [], [], [], None
    for e in entries:
        path = os.path.join(root, e["file"])
        if verify and not ls.shard_ok(root, e):
            raise files.FileFormatError(path, ls.SHARD_WHAT, "missing, or its file hash differs from the manifest's")
        sh = ls.load_label_shard(path)
        if sh.settings_hash != manifest["settings_hash"]:
            raise ValueError(f"{path} was made with other settings (hash {sh.settings_hash[:12]}) than "
                             f"{root}/{ls.MANIFEST} ({manifest['settings_hash'][:12]}): shards of different settings "
                             "do not mix; label them into their own folder")
        if sh.split != split:
            raise ValueError(f"{path} holds split {sh.split!r}, its manifest entry says {split!r}")
        this = (sh.world, sh.world_version, tuple(sh.outcome_names), sh.success_code)
        if first is None:
            first = this
        elif this != first:
            raise ValueError(f"{root}: shards of {split} disagree on world or outcome codes: {this} vs {first}")
        base = len(specs)
        specs += [ObjectSpec(oid, sh.object_families[i], split, int(sh.object_seeds[i]))
                  for i, oid in enumerate(sh.object_ids)]
        obj.append(base + sh.grasp_object.astype(np.int64))
        poses.append(sh.poses().astype(np.float32))
        outcome.append(sh.outcome.astype(np.int64))
        shards.append((int(sh.index), e.get("content_sha256", "")))
        if max_objects and len(specs) >= max_objects:
            break
    if first is None:
        raise ValueError(f"{root}: no shards of split {split!r} to read")
    world, version, names, code = first
    built = ls.resolve_world(world).version
    if str(built) != str(version):
        raise ValueError(f"{root}: labels of world {world!r} version {version!r}, but this code builds version "
                         f"{built!r}: its objects (and clouds) are not the labelled ones")
    obj, poses, outcome = np.concatenate(obj), np.concatenate(poses), np.concatenate(outcome)
    if max_objects and len(specs) > max_objects:
        keep = obj < max_objects
        specs, obj, poses, outcome = specs[:max_objects], obj[keep], poses[keep], outcome[keep]
    return LabelSplit(root, split, world, str(version), manifest["settings_hash"], tuple(specs), obj, poses, outcome,
                      tuple(names), int(code), tuple(shards))


# --------------------------------------------------------------------------- records for the score network


class LabelRecord(NamedTuple):
    """One object's training record: its world spec, its cloud and its successful grasps."""

    spec: object  # hgd_jax.objects.world.ObjectSpec: object_id, family, split, seed
    cloud: np.ndarray  # (N, 3) float32, object frame, metres
    grasps: np.ndarray  # (K, 4, 4) float32 successful grasps, gripper -> object

    @property
    def name(self) -> str:
        return self.spec.object_id

    def successes(self) -> np.ndarray:
        return self.grasps

    @property
    def num_success(self) -> int:
        return len(self.grasps)


def success_records(data: LabelSplit, clouds: Sequence, min_successes: int = 1) -> tuple[list, list]:
    """(records, skipped): a :class:`LabelRecord` per object of ``data`` with at least
    ``min_successes`` successful grasps (in order), and the object ids left out."""
    if int(min_successes) < 1:
        raise ValueError(f"min_successes must be >= 1, got {min_successes}")
    if len(clouds) != len(data.specs):
        raise ValueError(f"{len(clouds)} clouds for {len(data.specs)} objects")
    ok = data.success
    order = np.argsort(data.grasp_object, kind="stable")
    bounds = np.searchsorted(data.grasp_object[order], np.arange(len(data.specs) + 1))
    records, skipped = [], []
    for i, spec in enumerate(data.specs):
        sel = order[bounds[i]:bounds[i + 1]]
        good = data.poses[sel[ok[sel]]]
        if len(good) < int(min_successes):
            skipped.append(spec.object_id)
            continue
        records.append(LabelRecord(spec, np.asarray(clouds[i], np.float32), good))
    return records, skipped


def entries_hash(entries: Sequence[dict]) -> str:
    """sha256 of the ``split:index:content_sha256`` lines of manifest entries: equal for equal data
    (the same in every process of a run, whichever shards it reads)."""
    import hashlib

    lines = "\n".join(f"{e['split']}:{int(e['index'])}:{e.get('content_sha256', '')}"
                      for e in sorted(entries, key=lambda e: (e["split"], int(e["index"]))))
    return hashlib.sha256(lines.encode()).hexdigest()




class LabelTrainingData(NamedTuple):
    """What :func:`load_success_records` read: the records and what was left out."""

    records: list  # LabelRecord per kept object, in shard order
    skipped: list  # object ids with fewer than min_successes successful grasps
    objects: int  # objects read
    grasps: int  # labelled grasps read (every outcome)
    successes: int  # successful grasps read
    capacity: int  # most grasps an object of these labels can have (the candidates per object)
    world: str
    world_version: str
    settings_hash: str
    clouds_built: int  # clouds rebuilt (not found in the cache)


def load_success_records(root, split: str, entries: Sequence[dict] | None = None, *, num_points: int,
                         cache_path: str | None = None, min_successes: int = 1, workers: int = 1,
                         progress: bool = True) -> LabelTrainingData:
    """The training records of ``split``'s shards ``entries`` (default all) in ``root``: clouds of
    ``num_points`` from the cache file ``cache_path`` (read, and rewritten atomically when a
    cloud had to be built; None or '' for none; a damaged file is rebuilt), objects with fewer
    than ``min_successes`` successes left out and counted."""
    manifest = label_manifest(root)
    data = read_label_split(root, split, entries)
    cache = read_cloud_cache(cache_path, num_points, damaged_ok=True)
    n0 = len(cache)
    clouds = clouds_for(data.specs, data.world, num_points, cache, workers, progress)
    built = len(cache) - n0
    if built:
        write_cloud_cache(cache_path, cache)
    records, skipped = success_records(data, clouds, min_successes)
    capacity = int(manifest.get("settings", {}).get("candidates_per_object") or 0)
    capacity = max(capacity, max((r.num_success for r in records), default=0))
    return LabelTrainingData(records, skipped, len(data.specs), len(data.outcome), int(data.success.sum()), capacity,
                             data.world, data.world_version, data.settings_hash, built)


__all__ = ["LabelRecord", "LabelSplit", "LabelTrainingData", "cloud_key", "cloud_seed", "clouds_for", "entries_hash",
           "label_entries", "label_manifest", "load_success_records", "object_cloud", "read_cloud_cache",
           "read_label_split", "success_records", "write_cloud_cache"]
