"""Grasp dataset: one compressed ``.npz`` shard per object plus a JSON manifest, and a batch loader.

Layout of a dataset directory::

    manifest.json          # format, version, generation config (+ hash), objects, content hash
    shards/<name>.npz      # one object: cloud, grasps, labels (numpy only, no pickles)

Shard keys (object frame = the object's bounding-box-centred frame, metres):

=================  ==============  ==========================================================
key                shape / dtype   meaning
=================  ==============  ==========================================================
format, version    str, int        'hgd-jax-grasp-shard', 1
name, category     str             instance name (e.g. 'mug_0000003'), category
source, split      str             'procedural' / 'acronym' / 'mesh'; 'train' / 'val' / 'test'
seed               int64           procedural instance seed (-1 if none)
scale              float64         mesh scale applied to the source file (1.0 procedural)
density, friction  float64         kg/m^3, sliding friction used by the labeller
part_names         (P,) str        part label names
cloud              (M, 3) f32      surface points, metres
cloud_normals      (M, 3) f32      unit outward normals
cloud_parts        (M,) int16      index into part_names
grasps             (K, 4, 4) f32   gripper-to-object poses (Franka / ACRONYM gripper frame)
success            (K,) bool       the labeller's verdict
outcome            (K,) int8       labeller outcome code (index into outcome_names)
outcome_names      (C,) str        e.g. the simulator's ('success', 'collision', ...)
widths             (K,) f32        jaw width at the antipodal contacts (NaN if unknown)
contacts           (K, 2, 3) f32   the two antipodal contact points (NaN if unknown)
contact_parts      (K, 2) int16    part index of each contact (-1 if unknown)
=================  ==============  ==========================================================

The manifest lists every finished object with the sha256 of its shard's arrays (names,
dtypes, shapes, bytes - not the zip container, whose timestamps vary) and the shard file's
size in bytes (``bytes``, what resuming checks cheaply); ``content_hash``
is the sha256 of the sorted ``name:sha256`` lines, so two datasets with equal content
hash hold identical data.  Shards and the manifest are written atomically (temp file +
``os.replace``), so an interrupted run leaves a valid dataset that a re-run resumes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Iterator, Sequence

import numpy as np

from hgd_jax import files
from hgd_jax.atomic import atomic_write

SHARD_FORMAT = "hgd-jax-grasp-shard"
MANIFEST_FORMAT = "hgd-jax-grasps"
VERSION = 1
MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class ObjectRecord:
    """One object's cloud and labelled grasps (see the module docstring for units and frames)."""

    name: str
    category: str
    cloud: np.ndarray
    grasps: np.ndarray
    success: np.ndarray
    cloud_normals: np.ndarray | None = None
    cloud_parts: np.ndarray | None = None
    part_names: tuple[str, ...] = ("body",)
    outcome: np.ndarray | None = None
    outcome_names: tuple[str, ...] = ("success", "failure")
    widths: np.ndarray | None = None
    contacts: np.ndarray | None = None
    contact_parts: np.ndarray | None = None
    source: str = "procedural"
    split: str = "train"
    seed: int = -1
    scale: float = 1.0
    density: float = 150.0
    friction: float = 1.0

    def __post_init__(self):
        c, g, s = np.asarray(self.cloud), np.asarray(self.grasps), np.asarray(self.success)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
            raise ValueError(f"{self.name}: cloud must be a non-empty (M, 3) array, got {c.shape}")
        if g.ndim != 3 or g.shape[1:] != (4, 4):
            raise ValueError(f"{self.name}: grasps must be (K, 4, 4), got {g.shape}")
        if s.shape != (len(g),):
            raise ValueError(f"{self.name}: success must be ({len(g)},), got {s.shape}")

    @property
    def num_success(self) -> int:
        return int(np.count_nonzero(self.success))

    def successes(self) -> np.ndarray:
        """Successful grasps (S, 4, 4) float32."""
        return np.asarray(self.grasps, np.float32)[np.asarray(self.success, bool)]


# --------------------------------------------------------------------------- shards


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def arrays_sha256(arrays: dict) -> str:
    """sha256 of named arrays (sorted by name; dtype, shape and bytes), independent of zip metadata."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


SHARD_WHAT = "hgd-jax grasp shard"


def shard_sha256(path) -> str:
    """Content hash (:func:`arrays_sha256`) of a shard file's arrays (FileNotFoundError /
    :class:`hgd_jax.files.FileFormatError` for a missing or damaged file)."""
    return arrays_sha256(files.read_npz(path, SHARD_WHAT))


def save_shard(path, rec: ObjectRecord) -> str:
    """Write `rec` to `path` (.npz, compressed, atomic); returns its content hash (:func:`shard_sha256`)."""
    k = len(rec.grasps)
    nan = lambda shape: np.full(shape, np.nan, np.float32)  # noqa: E731
    arrays = dict(
        format=np.array(SHARD_FORMAT), version=np.array(VERSION, np.int64),
        name=np.array(rec.name), category=np.array(rec.category), source=np.array(rec.source),
        split=np.array(rec.split), seed=np.array(rec.seed, np.int64), scale=np.array(rec.scale, np.float64),
        density=np.array(rec.density, np.float64), friction=np.array(rec.friction, np.float64),
        part_names=np.array(rec.part_names, dtype=str),
        cloud=np.asarray(rec.cloud, np.float32),
        cloud_normals=np.asarray(rec.cloud_normals if rec.cloud_normals is not None else nan(np.shape(rec.cloud)),
                                 np.float32),
        cloud_parts=np.asarray(rec.cloud_parts if rec.cloud_parts is not None else np.zeros(len(rec.cloud)),
                               np.int16),
        grasps=np.asarray(rec.grasps, np.float32).reshape(k, 4, 4),
        success=np.asarray(rec.success, bool),
        outcome=np.asarray(rec.outcome if rec.outcome is not None else np.where(rec.success, 0, 1), np.int8),
        outcome_names=np.array(rec.outcome_names, dtype=str),
        widths=np.asarray(rec.widths if rec.widths is not None else nan(k), np.float32),
        contacts=np.asarray(rec.contacts if rec.contacts is not None else nan((k, 2, 3)), np.float32).reshape(k, 2, 3),
        contact_parts=np.asarray(rec.contact_parts if rec.contact_parts is not None else np.full((k, 2), -1),
                                 np.int16).reshape(k, 2),
    )
    atomic_write(os.fspath(path), lambda f: np.savez_compressed(f, **arrays))
    return arrays_sha256(arrays)


def load_shard(path) -> ObjectRecord:
    """Read a shard written by :func:`save_shard` (FileNotFoundError when missing;
    :class:`hgd_jax.files.FileFormatError` naming the file when damaged, another file, of a
    newer version, or with a missing or ill-shaped field)."""
    path = os.fspath(path)
    a = files.read_format_npz(path, SHARD_WHAT, SHARD_FORMAT, _SHARD_FIELDS, VERSION)

    def build() -> ObjectRecord:
        s = lambda k: str(a[k].item())  # noqa: E731  (a 0-d string array; .item() refuses other sizes)
        rec = ObjectRecord(
            name=s("name"), category=s("category"), cloud=a["cloud"], grasps=a["grasps"], success=a["success"],
            cloud_normals=a["cloud_normals"], cloud_parts=a["cloud_parts"],
            part_names=tuple(a["part_names"].tolist()), outcome=a["outcome"],
            outcome_names=tuple(a["outcome_names"].tolist()), widths=a["widths"], contacts=a["contacts"],
            contact_parts=a["contact_parts"], source=s("source"), split=s("split"), seed=int(a["seed"].item()),
            scale=float(a["scale"].item()), density=float(a["density"].item()),
            friction=float(a["friction"].item()))
        m, k = len(rec.cloud), len(rec.grasps)
        want = dict(cloud_normals=(m, 3), cloud_parts=(m,), outcome=(k,), widths=(k,), contacts=(k, 2, 3),
                    contact_parts=(k, 2))
        files.check_shapes(a, want, path, SHARD_WHAT)
        return rec

    return files.interpret(path, SHARD_WHAT, build)


_SHARD_FIELDS = ("version", "name", "category", "source", "split", "seed", "scale", "density", "friction",
                 "part_names", "cloud", "cloud_normals", "cloud_parts", "grasps", "success", "outcome",
                 "outcome_names", "widths", "contacts", "contact_parts")


# --------------------------------------------------------------------------- manifest


def config_hash(config: dict) -> str:
    """sha256 of the canonical JSON of a generation config."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def content_hash(entries: Sequence[dict]) -> str:
    """sha256 of the sorted 'name:sha256' lines of manifest entries."""
    lines = sorted(f"{e['name']}:{e['sha256']}" for e in entries)
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def read_manifest(root) -> dict:
    path = os.path.join(os.fspath(root), MANIFEST)
    m = files.read_json(path, "dataset manifest")
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        raise files.FileFormatError(path, "dataset manifest", f"no 'format' = {MANIFEST_FORMAT!r}")
    return m


def write_manifest(root, config: dict, entries: Sequence[dict]) -> dict:
    """Write manifest.json atomically; returns the manifest dict."""
    entries = sorted(entries, key=lambda e: e["name"])
    m = dict(format=MANIFEST_FORMAT, version=VERSION, config=config, config_hash=config_hash(config),
             num_objects=len(entries), num_grasps=int(sum(e["num_grasps"] for e in entries)),
             num_success=int(sum(e["num_success"] for e in entries)), content_hash=content_hash(entries),
             objects=entries)
    data = json.dumps(m, indent=1, sort_keys=True, default=str).encode()
    atomic_write(os.path.join(os.fspath(root), MANIFEST), lambda f: f.write(data))
    return m


class DatasetWriter:
    """Adds objects to a dataset directory, resumably.

    An existing manifest with a different generation config raises ValueError unless
    ``overwrite`` (then its entries are dropped and rewritten).  ``done(name)`` is True for
    objects already in the manifest whose shard exists, has the recorded size and is a
    complete archive (and, with ``verify``, whose sha256 still matches); a truncated or
    damaged shard is not done, so a re-run writes it again.
    """

    def __init__(self, root, config: dict, overwrite: bool = False, verify: bool = False):
        self.root = os.fspath(root)
        self.config = json.loads(json.dumps(config, sort_keys=True, default=str))
        self.verify = verify
        self.entries: dict[str, dict] = {}
        os.makedirs(os.path.join(self.root, "shards"), exist_ok=True)
        if os.path.isfile(os.path.join(self.root, MANIFEST)) and not overwrite:
            m = read_manifest(self.root)
            if m["config_hash"] != config_hash(self.config):
                raise ValueError(f"{self.root} holds a dataset made with another config; "
                                 "use another --out or --overwrite")
            self.entries = {e["name"]: e for e in m["objects"]}
        self.manifest = write_manifest(self.root, self.config, list(self.entries.values()))

    def done(self, name: str) -> bool:
        """Whether ``name`` is finished: in the manifest, its shard there, of the size the
        manifest records (entries that record one) and a complete zip archive (its directory
        reads: a cut file fails); with ``verify`` also hashing to the manifest's sha256.  A
        shard that fails any of these is not done, so the run makes it again."""
        e = self.entries.get(name)
        if e is None:
            return False
        path = os.path.join(self.root, e["shard"])
        if not os.path.isfile(path):
            return False
        if "bytes" in e and os.path.getsize(path) != e["bytes"]:
            return False
        try:
            if self.verify:
                return shard_sha256(path) == e["sha256"]
            files.check_zip_directory(path, SHARD_WHAT)
        except files.FileFormatError:
            return False
        return True

    def add(self, rec: ObjectRecord) -> dict:
        rel = f"shards/{rec.name}.npz"
        path = os.path.join(self.root, rel)
        sha = save_shard(path, rec)
        self.entries[rec.name] = dict(name=rec.name, category=rec.category, source=rec.source, split=rec.split,
                                      seed=rec.seed, scale=rec.scale, shard=rel, sha256=sha,
                                      bytes=os.path.getsize(path), num_grasps=len(rec.grasps),
                                      num_success=rec.num_success)
        self.manifest = write_manifest(self.root, self.config, list(self.entries.values()))
        return self.entries[rec.name]


# --------------------------------------------------------------------------- datasets and batches


class GraspDataset(Sequence):
    """A list of :class:`ObjectRecord` (from shards, ACRONYM files or memory) plus its manifest."""

    def __init__(self, records: Sequence[ObjectRecord], manifest: dict | None = None, root: str | None = None):
        self.records = list(records)
        self.manifest = manifest
        self.root = root

    def __len__(self):
        return len(self.records)

    def __getitem__(self, i):
        return self.records[i]

    @property
    def num_grasps(self) -> int:
        return sum(len(r.grasps) for r in self.records)

    @property
    def num_success(self) -> int:
        return sum(r.num_success for r in self.records)


def load_dataset(root, split: str | None = None, categories: Sequence[str] | None = None,
                 verify: bool = False) -> GraspDataset:
    """Load every shard listed in ``root/manifest.json`` (optionally one split / some categories);
    `verify` checks each shard's sha256 against the manifest.  A damaged shard or manifest, or
    with `verify` a shard whose hash differs, raises :class:`hgd_jax.files.FileFormatError`
    naming the file."""
    root = os.fspath(root)
    m = read_manifest(root)
    recs = []
    for e in m["objects"]:
        if split is not None and e["split"] != split:
            continue
        if categories is not None and e["category"] not in categories:
            continue
        path = os.path.join(root, e["shard"])
        if verify and shard_sha256(path) != e["sha256"]:
            raise files.FileFormatError(path, SHARD_WHAT, "its content hash differs from the manifest hash")
        recs.append(load_shard(path))
    return GraspDataset(recs, m, root)


def _rng_from(seed) -> np.random.Generator:
    """numpy Generator from an int seed, a numpy Generator or a JAX PRNG key."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)):
        return np.random.default_rng(int(seed))
    import jax

    data = jax.random.key_data(seed) if jax.dtypes.issubdtype(getattr(seed, "dtype", None),
                                                              jax.dtypes.prng_key) else seed
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def make_batch(records: Sequence[ObjectRecord], grasps_per_object: int, points: int, rng) -> dict:
    """One training batch from `records` (see :func:`iterate_batches`)."""
    o = len(records)
    cloud = np.zeros((o, points, 3), np.float32)
    grasps = np.zeros((o, grasps_per_object, 4, 4), np.float32)
    mask = np.zeros((o, grasps_per_object), bool)
    for i, r in enumerate(records):
        c = np.asarray(r.cloud, np.float32)
        sel = rng.choice(len(c), points, replace=len(c) < points)
        cloud[i] = c[sel]
        good = r.successes()
        if len(good) == 0:
            grasps[i] = np.eye(4, dtype=np.float32)
            continue
        if len(good) >= grasps_per_object:
            grasps[i] = good[rng.choice(len(good), grasps_per_object, replace=False)]
            mask[i] = True
        else:
            fill = rng.choice(len(good), grasps_per_object - len(good))
            grasps[i] = np.concatenate([good[rng.permutation(len(good))], good[fill]])
            mask[i, :len(good)] = True
    return {"cloud": cloud, "grasps": grasps, "mask": mask}


def iterate_batches(dataset, batch_objects: int, grasps_per_object: int, points: int = 1024, seed=0,
                    epochs: int | None = 1, drop_last: bool = True) -> Iterator[dict]:
    """Training batches of objects with their successful grasps.

    dataset: a :class:`GraspDataset`, a list of :class:`ObjectRecord`, or a dataset
    directory.  Objects without any successful grasp are skipped.  Each epoch visits the
    objects in a new random order; `epochs=None` repeats forever; with `drop_last` a
    short final batch is dropped (fixed shapes for jit).  seed: int, numpy Generator or
    JAX key.  Yields numpy dicts:
    ``cloud`` (O, N, 3) float32 - N surface points (object frame, metres; drawn without
    replacement when the stored cloud has >= N points);
    ``grasps`` (O, K, 4, 4) float32 - successful grasps only (gripper -> object);
    ``mask`` (O, K) bool - True for distinct real grasps; when an object has fewer than K
    successes the rest are repeats with mask False.
    """
    if batch_objects < 1 or grasps_per_object < 1 or points < 1:
        raise ValueError("batch_objects, grasps_per_object and points must be >= 1")
    if isinstance(dataset, (str, os.PathLike)):
        dataset = load_dataset(dataset)
    records = [r for r in dataset if r.num_success > 0]
    if not records:
        raise ValueError("the dataset has no object with a successful grasp")
    if drop_last and batch_objects > len(records):
        raise ValueError(f"batch_objects={batch_objects} > {len(records)} objects with successful grasps")
    rng = _rng_from(seed)
    epoch = 0
    while epochs is None or epoch < epochs:
        order = rng.permutation(len(records))
        for s in range(0, len(order), batch_objects):
            idx = order[s:s + batch_objects]
            if len(idx) < batch_objects and drop_last:
                break
            yield make_batch([records[i] for i in idx], grasps_per_object, points, rng)
        epoch += 1
