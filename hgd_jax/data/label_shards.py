"""Labelled grasp shards of the world: fixed groups of objects, all their antipodal candidates
and outcome codes, compact, resumable and split over processes.

A shard is a fixed, ordered group of world objects: shard ``i`` of split ``s`` holds objects
``[i*K, (i+1)*K)`` of ``object_specs(s)`` (K = ``LabelConfig.shard_objects``), every antipodal
candidate of each (up to ``candidates_per_object``, drawn from a stream seeded by the label
seed and the object id) and the labeller's outcome code of each, failures included (codes
index ``outcome_names``: the simulator's success / collision / no_contact / slipped /
unstable).  The world is deterministic from seeds, so a shard is reproducible from code: a
machine with no data regenerates the candidates of any shard.

Shard file ``shards/<split>-<index:05d>.npz`` (numpy only; object frame = the object's
bounding-box-centred frame, metres; poses are gripper -> object, Franka gripper frame):

=================  ==============  ============================================================
key                shape / dtype   meaning
=================  ==============  ============================================================
format, version    str, int64      'hgd-jax-label-shard', 1
settings_hash      str             sha256 of the generation settings (:func:`label_settings`)
world, world_ver.  str             object source ('world' / 'procedural') and its version
split, index       str, int64      the shard's split and number
object_ids         (K,) str        the shard's objects, in order
object_families    (K,) str        their families (categories)
object_seeds       (K,) int64      their world seeds
grasp_object       (N,) uint16     index into object_ids of each grasp (grouped by object)
position           (N, 3) float16  gripper origin in the object frame, metres
quat               (N, 4) float16  gripper orientation, wxyz, w >= 0 (renormalised on load)
outcome            (N,) uint8      labeller outcome code
outcome_names      (C,) str        names of the codes; ``success_code`` int64 the success code
=================  ==============  ============================================================

17 bytes per grasp before compression (2 + 6 + 8 + 1); float16 keeps the gripper origin
within 0.12 mm for |x| < 0.5 m and the orientation within 0.06 degrees.  The labeller sees
the decoded (rounded) poses, so every stored pose is exactly the pose that was labelled.

Manifests (JSON, written atomically): process ``p`` of a run records the shards it finished
in ``manifest-p<p>.json``; :func:`merge` unions the parts (and the folders of other runs,
whose shard files it copies) into ``manifest.json``.  Each entry carries the shard file's
sha256 (what resuming checks) and its content sha256 (of the arrays, independent of the zip
container: equal for equal data).  Re-running skips shards listed in any manifest of the
folder whose file still hashes to its entry; a missing, stale or corrupt file is labelled
again.  ``skip`` manifests (e.g. the merged manifest of earlier GPU calls, carried without
its shards) are trusted as they are.  Shard ``i`` belongs to process ``i % process_count``.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import glob
import json
import multiprocessing
import os
import shutil
import time
import zlib
from typing import Callable, NamedTuple, Sequence

import numpy as np

from hgd_jax import files
from hgd_jax.atomic import atomic_write
from hgd_jax.data.dataset import arrays_sha256, config_hash, file_sha256
from hgd_jax.data.generate import SimLabeller, run_labeller
from hgd_jax.objects.antipodal import AntipodalConfig, GraspCandidates, sample_antipodal
from hgd_jax.objects.world import ObjectSpec
from hgd_jax.shapes import CompoundObject, Primitive

SHARD_FORMAT = "hgd-jax-label-shard"
MANIFEST_FORMAT = "hgd-jax-label-manifest"
VERSION = 1
MANIFEST = "manifest.json"
BYTES_PER_GRASP = 2 + 3 * 2 + 4 * 2 + 1  # grasp_object uint16, position 3 x f16, quat 4 x f16, outcome uint8
MAX_OBJECTS_PER_SHARD = 65535  # grasp_object is uint16
# Procedural stand-in for the world (before hgd_jax.objects.world exists): instances per category
PROCEDURAL_PER_CATEGORY = {"train": 320, "val": 32, "test": 32}
PROCEDURAL_VERSION = "procedural-1"


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Settings of a labelled-shard run.

    shard_objects: objects per shard (K).  candidates_per_object: antipodal candidates drawn
    per object (fewer when an object has few graspable places).  seed: the candidates'
    seed (each object's stream is seeded by ``[seed, crc32(object_id)]``).  antipodal: the
    sampler's settings; its approach angle about the closing axis is uniform in [0, 2 pi),
    the depth uniform in ``depth_range`` and the half turn random, so the candidates of an
    object cover the approach directions around every antipodal pair.  world: "auto" (the
    world of ``hgd_jax.objects.world`` when importable, else "procedural"), "world" or
    "procedural" (``hgd_jax.objects.procedural`` objects behind the same interface).
    """

    shard_objects: int = 16
    candidates_per_object: int = 1024
    seed: int = 0
    antipodal: AntipodalConfig = AntipodalConfig()
    world: str = "auto"

    def __post_init__(self):
        if not 1 <= int(self.shard_objects) <= MAX_OBJECTS_PER_SHARD:
            raise ValueError(f"shard_objects must be in [1, {MAX_OBJECTS_PER_SHARD}], got {self.shard_objects}")
        if int(self.candidates_per_object) < 1:
            raise ValueError(f"candidates_per_object must be >= 1, got {self.candidates_per_object}")
        if self.world not in ("auto", "world", "procedural"):
            raise ValueError(f"world must be 'auto', 'world' or 'procedural', got {self.world!r}")


def default_config(**overrides) -> LabelConfig:
    """LabelConfig with keyword overrides."""
    return LabelConfig(**overrides)


# --------------------------------------------------------------------------- the world


# The procedural stand-in world's objects carry the world's own spec type
ProceduralSpec = ObjectSpec


class WorldSource(NamedTuple):
    """Where shard objects come from: ``object_specs(split) -> [spec]`` (ordered, deterministic)
    and ``make(spec) -> CompoundObject``; specs have object_id, family, split, seed."""

    name: str  # "world" | "procedural"
    version: str
    object_specs: Callable[[str], list]
    make: Callable[[object], CompoundObject]


def _procedural_specs(split: str) -> list:
    from hgd_jax.objects.procedural import object_name, object_split

    if split not in PROCEDURAL_PER_CATEGORY:
        raise ValueError(f"the procedural world has splits {tuple(PROCEDURAL_PER_CATEGORY)}, got {split!r}")
    return [ProceduralSpec(object_name(c, s), c, split, s)
            for c, s in object_split(split, PROCEDURAL_PER_CATEGORY[split])]


def _procedural_make(spec) -> CompoundObject:
    from hgd_jax.objects.procedural import make_object

    return make_object(spec.family, spec.seed)


def world_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("hgd_jax.objects.world") is not None


def resolve_world(kind: str = "auto") -> WorldSource:
    """The object source named by ``kind`` ("auto", "world", "procedural")."""
    if kind == "auto":
        kind = "world" if world_available() else "procedural"
    if kind == "procedural":
        return WorldSource("procedural", PROCEDURAL_VERSION, _procedural_specs, _procedural_make)
    if kind == "world":
        from hgd_jax.objects import world

        return WorldSource("world", str(world.WORLD_VERSION), world.object_specs, world.make)
    raise ValueError(f"world must be 'auto', 'world' or 'procedural', got {kind!r}")


def num_shards(num_objects: int, shard_objects: int) -> int:
    return -(-int(num_objects) // int(shard_objects))


def shard_specs(specs: Sequence, index: int, shard_objects: int) -> list:
    """Objects ``[index*K, (index+1)*K)`` of ``specs`` (K = shard_objects)."""
    if not 0 <= index < num_shards(len(specs), shard_objects):
        raise ValueError(f"shard {index} outside [0, {num_shards(len(specs), shard_objects)})")
    return list(specs[index * shard_objects:(index + 1) * shard_objects])


def shard_file(split: str, index: int) -> str:
    """Path of shard ``index`` of ``split`` relative to the label folder."""
    return f"shards/{split}-{int(index):05d}.npz"


def owner(index: int, process_count: int) -> int:
    """The process that labels shard ``index``."""
    return int(index) % int(process_count)


SHARD_ORDERS = ("increasing", "spread")
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0  # visit step, a fraction of the process's shard list
_OFFSET = np.sqrt(2.0) - 1.0  # start of process p: frac(p * _OFFSET) of the way through its list


def visit_order(indices: Sequence[int], process_index: int = 0, order: str = "increasing") -> list[int]:
    """The order in which a process labels its shards ``indices`` (increasing in the split).

    ``increasing``: as given.  ``spread``: every prefix spans the split, so the first shards of a
    run cover all families of a split ordered by family (the world's is): visit k takes the
    shard at fraction frac(o + k * g) of the list (g = (sqrt 5 - 1) / 2, o = frac(process_index *
    (sqrt 2 - 1)), so processes start at different places), skipping those already taken.  Only
    the order changes: the shards, their owners and their files are the same."""
    idx = [int(i) for i in indices]
    if order not in SHARD_ORDERS:
        raise ValueError(f"order must be one of {SHARD_ORDERS}, got {order!r}")
    if order == "increasing" or not idx:
        return idx
    n, seen, out = len(idx), set(), []
    start = float(np.modf(int(process_index) * _OFFSET)[0])
    for k in range(60 * n + 60):  # golden-ratio points fill every 1/n bin within ~3n visits
        j = min(int(np.modf(start + k * _GOLDEN)[0] * n), n - 1)
        if j not in seen:
            seen.add(j)
            out.append(idx[j])
            if len(out) == n:
                break
    return out + [idx[j] for j in range(n) if j not in seen]


# --------------------------------------------------------------------------- compact poses


def encode_poses(poses) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) rigid poses -> (position (N, 3) float16 metres, quat (N, 4) float16 wxyz, w >= 0)."""
    from scipy.spatial.transform import Rotation

    p = np.asarray(poses, np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {p.shape}")
    if len(p) == 0:
        return np.zeros((0, 3), np.float16), np.zeros((0, 4), np.float16)
    xyzw = Rotation.from_matrix(p[:, :3, :3]).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return p[:, :3, 3].astype(np.float16), q.astype(np.float16)


def decode_poses(position, quat) -> np.ndarray:
    """Inverse of :func:`encode_poses`: (N, 4, 4) float64 rigid poses (quaternions renormalised)."""
    from scipy.spatial.transform import Rotation

    t, q = np.asarray(position, np.float64), np.asarray(quat, np.float64)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        out[:, :3, :3] = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
        out[:, :3, 3] = t
    return out


# --------------------------------------------------------------------------- shards


class LabelShard(NamedTuple):
    """One shard's arrays (see the module docstring); ``poses()`` decodes the grasps."""

    split: str
    index: int
    object_ids: tuple
    object_families: tuple
    object_seeds: np.ndarray  # (K,) int64
    grasp_object: np.ndarray  # (N,) uint16
    position: np.ndarray  # (N, 3) float16, metres, object frame
    quat: np.ndarray  # (N, 4) float16, wxyz
    outcome: np.ndarray  # (N,) uint8
    outcome_names: tuple
    success_code: int
    settings_hash: str
    world: str
    world_version: str

    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 gripper -> object poses."""
        return decode_poses(self.position, self.quat)

    @property
    def success(self) -> np.ndarray:
        return self.outcome == self.success_code

    def __len__(self) -> int:
        return len(self.outcome)


def shard_arrays(shard: LabelShard) -> dict:
    return dict(
        format=np.array(SHARD_FORMAT), version=np.array(VERSION, np.int64),
        settings_hash=np.array(shard.settings_hash), world=np.array(shard.world),
        world_version=np.array(shard.world_version), split=np.array(shard.split),
        index=np.array(shard.index, np.int64), object_ids=np.array(shard.object_ids, dtype=str),
        object_families=np.array(shard.object_families, dtype=str),
        object_seeds=np.asarray(shard.object_seeds, np.int64), grasp_object=np.asarray(shard.grasp_object, np.uint16),
        position=np.asarray(shard.position, np.float16).reshape(-1, 3),
        quat=np.asarray(shard.quat, np.float16).reshape(-1, 4), outcome=np.asarray(shard.outcome, np.uint8),
        outcome_names=np.array(shard.outcome_names, dtype=str), success_code=np.array(shard.success_code, np.int64))


def save_label_shard(path, shard: LabelShard) -> tuple[str, str]:
    """Write ``shard`` (compressed npz, atomic) -> (file sha256, content sha256)."""
    arrays = shard_arrays(shard)
    atomic_write(os.fspath(path), lambda f: np.savez_compressed(f, **arrays))
    return file_sha256(path), arrays_sha256(arrays)


SHARD_WHAT = "hgd-jax label shard"
_SHARD_FIELDS = ("version", "settings_hash", "world", "world_version", "split", "index", "object_ids",
                 "object_families", "object_seeds", "grasp_object", "position", "quat", "outcome", "outcome_names",
                 "success_code")


def load_label_shard(path) -> LabelShard:
    """Read a shard written by :func:`save_label_shard` (FileNotFoundError when missing;
    :class:`hgd_jax.files.FileFormatError` naming the file when damaged, another file, of a
    newer version, or with a missing or ill-shaped field)."""
    path = os.fspath(path)
    a = files.read_format_npz(path, SHARD_WHAT, SHARD_FORMAT, _SHARD_FIELDS, VERSION)

    def build() -> LabelShard:
        n, k = len(a["outcome"]), len(a["object_ids"])
        want = dict(object_families=(k,), object_seeds=(k,), grasp_object=(n,), position=(n, 3), quat=(n, 4),
                    outcome=(n,))
        files.check_shapes(a, want, path, SHARD_WHAT)
        if n and int(a["grasp_object"].max()) >= k:
            raise files.FileFormatError(path, SHARD_WHAT, f"grasp_object indexes past its {k} objects")
        s = lambda key: str(a[key].item())  # noqa: E731
        return LabelShard(
            split=s("split"), index=int(a["index"].item()), object_ids=tuple(a["object_ids"].tolist()),
            object_families=tuple(a["object_families"].tolist()), object_seeds=a["object_seeds"],
            grasp_object=a["grasp_object"], position=a["position"], quat=a["quat"], outcome=a["outcome"],
            outcome_names=tuple(a["outcome_names"].tolist()), success_code=int(a["success_code"].item()),
            settings_hash=s("settings_hash"), world=s("world"), world_version=s("world_version"))

    return files.interpret(path, SHARD_WHAT, build)


# --------------------------------------------------------------------------- settings and manifests


def label_settings(config: LabelConfig, labeller, world: WorldSource) -> dict:
    """What determines a shard's content: the world (name, version), the candidates' settings and
    the labeller's (its chunk size, which changes no outcome, left out).  The split is not part
    of it: one folder holds the shards of every split."""
    lab = json.loads(json.dumps(labeller.settings(), sort_keys=True, default=str))
    if isinstance(lab.get("sim"), dict):
        lab["sim"].pop("chunk_size", None)
    return {"format": SHARD_FORMAT, "version": VERSION, "world": world.name, "world_version": world.version,
            "shard_objects": int(config.shard_objects), "candidates_per_object": int(config.candidates_per_object),
            "seed": int(config.seed), "antipodal": json.loads(json.dumps(dataclasses.asdict(config.antipodal))),
            **lab}


def part_name(process_index: int) -> str:
    return f"manifest-p{int(process_index)}.json"


def _key(entry: dict) -> tuple[str, int]:
    return entry["split"], int(entry["index"])


def write_label_manifest(path, settings: dict, entries: Sequence[dict], **extra) -> dict:
    """Write a manifest (atomic) listing ``entries`` (sorted by split, index); returns it."""
    entries = sorted(entries, key=_key)
    m = dict(format=MANIFEST_FORMAT, version=VERSION, settings=settings, settings_hash=config_hash(settings),
             world=settings["world"], world_version=settings["world_version"], num_shards=len(entries),
             num_grasps=int(sum(e["num_grasps"] for e in entries)),
             num_success=int(sum(e["num_success"] for e in entries)), bytes=int(sum(e["bytes"] for e in entries)),
             **extra, shards=entries)
    data = json.dumps(m, indent=1, sort_keys=True).encode()
    atomic_write(os.fspath(path), lambda f: f.write(data))
    return m


def read_label_manifest(path) -> dict:
    path = os.fspath(path)
    m = files.read_json(path, "label manifest")
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        raise files.FileFormatError(path, "label manifest", f"no 'format' = {MANIFEST_FORMAT!r}")
    return m


def folder_manifests(root) -> list[str]:
    """The manifests of a label folder: manifest.json, then the process parts."""
    root = os.fspath(root)
    merged = os.path.join(root, MANIFEST)
    return ([merged] if os.path.isfile(merged) else []) + sorted(glob.glob(os.path.join(root, "manifest-p*.json")))


def _entries_of(paths: Sequence[str], settings_hash: str) -> dict:
    """(split, index) -> entry over manifests; ValueError when one was made with other settings."""
    out = {}
    for p in paths:
        m = read_label_manifest(p)
        if m["settings_hash"] != settings_hash:
            raise ValueError(f"{p} was made with other settings (hash {m['settings_hash'][:12]}, "
                             f"this run {settings_hash[:12]}); use another folder")
        for e in m["shards"]:
            out[_key(e)] = e
    return out


def shard_ok(root, entry: dict) -> bool:
    """The entry's shard file exists in ``root`` and hashes to the entry's sha256."""
    path = os.path.join(os.fspath(root), entry["file"])
    return os.path.isfile(path) and file_sha256(path) == entry["sha256"]


def _copy_into(src: str, dest: str) -> None:
    """Copy a file so that ``dest`` is either absent or complete (temp file, then rename)."""
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    shutil.copyfile(src, dest + ".tmp")
    os.replace(dest + ".tmp", dest)


def merge(root, sources: Sequence = ()) -> dict:
    """Union the manifests of ``root`` and of the ``sources`` folders into ``root/manifest.json``.

    A source's shards are copied into ``root`` when their files hash to their entries (ones that
    do not are left out and listed under ``rejected``); the folder's own entries whose files are
    missing or stale are dropped.  Every manifest must share one settings hash (ValueError).
    A source's per-object files of shards under way (``partial/``) are copied too, so a run
    resuming in ``root`` (or carrying its ``partial/``) continues them."""
    root = os.fspath(root)
    paths = folder_manifests(root) + [p for s in sources for p in folder_manifests(s)]
    if not paths:
        raise FileNotFoundError(f"no label manifests in {root} or {list(map(str, sources))}")
    first = read_label_manifest(paths[0])
    settings, sh = first["settings"], first["settings_hash"]
    entries = {k: e for k, e in _entries_of(folder_manifests(root), sh).items() if shard_ok(root, e)}
    rejected = []
    for src in sources:
        for k, e in _entries_of(folder_manifests(src), sh).items():
            if k in entries:
                continue
            if not shard_ok(src, e):
                rejected.append({"source": os.fspath(src), **e})
                continue
            _copy_into(os.path.join(os.fspath(src), e["file"]), os.path.join(root, e["file"]))
            entries[k] = e
        part = os.path.join(os.fspath(src), PARTIAL_DIR)  # objects of shards under way: kept for a resume
        if os.path.isdir(part) and os.path.realpath(part) != os.path.realpath(os.path.join(root, PARTIAL_DIR)):
            for name in sorted(os.listdir(part)):
                dest = os.path.join(root, PARTIAL_DIR, name)
                if name.endswith(".npy") and not name.startswith(".") and not os.path.exists(dest):
                    _copy_into(os.path.join(part, name), dest)
    return write_label_manifest(os.path.join(root, MANIFEST), settings, list(entries.values()),
                                sources=[os.fspath(s) for s in sources], rejected=rejected)


def compact_shard(shard: LabelShard, max_successes: int, settings_hash: str, seed: int = 0) -> LabelShard:
    """``shard`` with only its successful grasps, at most ``max_successes`` per object (a uniform
    subset without replacement from the object's own stream ``[seed, crc32(object_id)]``, kept
    in the shard's order), stamped with ``settings_hash`` (the compact folder's)."""
    ok = np.flatnonzero(shard.success)
    keep = []
    for i, oid in enumerate(shard.object_ids):
        mine = ok[shard.grasp_object[ok] == i]
        if len(mine) > max_successes:
            rng = np.random.default_rng([int(seed), zlib.crc32(oid.encode())])
            mine = np.sort(rng.choice(mine, max_successes, replace=False))
        keep.append(mine)
    keep = np.sort(np.concatenate(keep)) if keep else np.zeros(0, np.int64)
    fields = dict(zip(LabelShard._fields, shard))  # (NamedTuple._replace checks len(), which is the grasp count here)
    fields.update(grasp_object=shard.grasp_object[keep], position=shard.position[keep], quat=shard.quat[keep],
                  outcome=shard.outcome[keep], settings_hash=settings_hash)
    return LabelShard(**fields)


def compact(src, dest, max_successes: int = 256, seed: int = 0) -> dict:
    """A training copy of the label folder ``src`` in ``dest``: every shard of its
    ``manifest.json`` with only successes, at most ``max_successes`` an object
    (:func:`compact_shard`), under a manifest whose settings are ``src``'s plus
    ``compact = {max_successes, seed, source_settings_hash}`` (so its own hash) and which names
    the source manifest's sha256.  The score network trains on successes only, so this is what
    it reads, in a fraction of the bytes (failures are for the discriminator: keep ``src``).
    Shards are written atomically; a rerun rewrites them all (seconds)."""
    if int(max_successes) < 1:
        raise ValueError(f"max_successes must be >= 1, got {max_successes}")
    src, dest = os.fspath(src), os.fspath(dest)
    if os.path.realpath(src) == os.path.realpath(dest):
        raise ValueError(f"compact: {dest} is the source folder; write the copy to another folder")
    m = read_label_manifest(os.path.join(src, MANIFEST))
    settings = {**m["settings"], "compact": {"max_successes": int(max_successes), "seed": int(seed),
                                             "source_settings_hash": m["settings_hash"]}}
    sh = config_hash(settings)
    entries = []
    for e in m["shards"]:
        if not shard_ok(src, e):
            raise files.FileFormatError(os.path.join(src, e["file"]), SHARD_WHAT,
                                        "missing, or its file hash differs from the manifest's")
        small = compact_shard(load_label_shard(os.path.join(src, e["file"])), int(max_successes), sh, seed)
        out = os.path.join(dest, e["file"])
        os.makedirs(os.path.dirname(out), exist_ok=True)
        file_hash, content = save_label_shard(out, small)
        entries.append({**e, "sha256": file_hash, "content_sha256": content, "num_grasps": len(small),
                        "num_success": int(small.success.sum()), "bytes": os.path.getsize(out)})
    return write_label_manifest(os.path.join(dest, MANIFEST), settings, entries,
                                compacted_from={"folder": src, "manifest_sha256": file_sha256(os.path.join(src, MANIFEST))})


def iter_label_shards(root, split: str | None = None, verify: bool = False):
    """Yield the :class:`LabelShard` of ``root/manifest.json`` (one split, or all) in order;
    ``verify`` checks every file's sha256 first (:class:`hgd_jax.files.FileFormatError` on a
    mismatch, as for a damaged shard)."""
    m = read_label_manifest(os.path.join(os.fspath(root), MANIFEST))
    for e in m["shards"]:
        if split is not None and e["split"] != split:
            continue
        if verify and not shard_ok(root, e):
            raise files.FileFormatError(os.path.join(os.fspath(root), e["file"]), SHARD_WHAT,
                                        "missing, or its file hash differs from the manifest's")
        yield load_label_shard(os.path.join(os.fspath(root), e["file"]))


# --------------------------------------------------------------------------- candidates


def object_candidates(obj: CompoundObject, object_id: str, config: LabelConfig) -> GraspCandidates:
    """The antipodal candidates of one object, from its own stream ``[seed, crc32(object_id)]``."""
    rng = np.random.default_rng([int(config.seed), zlib.crc32(object_id.encode())])
    return sample_antipodal(obj, config.candidates_per_object, seed=rng, config=config.antipodal)


def prepare_spec(world_kind: str, spec, config: LabelConfig) -> tuple[CompoundObject, GraspCandidates]:
    """(object, candidates) of one spec; picklable, for worker processes."""
    obj = resolve_world(world_kind).make(spec)
    return obj, object_candidates(obj, spec.object_id, config)


PARTIAL_DIR = "partial"  # per-object outcomes of shards under way (labellers with ``per_object``)


def _partial_file(partial_dir: str, settings_hash: str, object_id: str, poses: np.ndarray) -> str:
    """Where one object's outcomes are kept until its shard is written: named by the object and
    a hash of the settings and of the exact (rounded) poses, so stale files are never read."""
    import hashlib

    key = hashlib.sha256(settings_hash.encode() + object_id.encode() + np.ascontiguousarray(poses).tobytes())
    return os.path.join(partial_dir, f"{object_id}-{key.hexdigest()[:20]}.npy")


def _label_per_object(labeller, objects, object_ids, index, poses, cands, partial_dir, settings_hash) -> np.ndarray:
    """Outcomes object by object, each saved (atomically) under ``partial_dir`` as it finishes
    and read back instead of labelled again when it is there: a run cut inside a shard loses
    at most the object under way."""
    from hgd_jax.atomic import atomic_write

    os.makedirs(partial_dir, exist_ok=True)
    out = np.zeros(len(poses), np.int64)
    for k, (obj, oid, cand) in enumerate(zip(objects, object_ids, cands)):
        rows = np.flatnonzero(index == k)
        path = _partial_file(partial_dir, settings_hash, oid, poses[rows])
        got = None
        if os.path.isfile(path):
            try:
                got = np.load(path, allow_pickle=False).astype(np.int64)
            except (OSError, ValueError):
                got = None
            if got is not None and got.shape != (len(rows),):
                got = None
        if got is None:
            got = np.asarray(run_labeller(labeller, [obj], np.zeros(len(rows), np.int64), poses[rows], [cand]),
                             np.int64)
            atomic_write(path, lambda f, a=got.astype(np.uint8): np.save(f, a, allow_pickle=False))
        out[rows] = got
    return out


def remove_partial(root, object_ids: Sequence[str]) -> None:
    """Drop the per-object files of ``object_ids`` (their shard is written)."""
    folder = os.path.join(os.fspath(root), PARTIAL_DIR)
    if not os.path.isdir(folder):
        return
    prefixes = tuple(f"{oid}-" for oid in object_ids)
    for name in os.listdir(folder):
        if name.startswith(prefixes) and name.endswith(".npy"):
            os.remove(os.path.join(folder, name))


def label_shards(split: str, indices: Sequence[int], groups: Sequence[Sequence], prepared: Sequence[Sequence],
                 labeller, settings: dict, world: WorldSource, partial_dir: str | None = None) -> list:
    """Label the prepared (object, candidates) of several shards in one labeller call ->
    [LabelShard per index].

    ``groups[k]``: the specs of shard ``indices[k]``, ``prepared[k]`` their (object,
    candidates).  The candidates are rounded to the stored precision first and the labeller
    sees the rounded poses, so the shard's poses are the labelled ones.  One call over many
    shards lets a layout-sorting labeller (:class:`PaddedSimLabeller`) fill its groups.
    ``partial_dir``: with a labeller that labels one object at a time anyway (its
    ``per_object`` attribute, e.g. the plain-MuJoCo one), each object's outcomes are kept
    there as they finish and reused by a later call (:func:`_label_per_object`)."""
    objects = [o for prep in prepared for o, _ in prep]
    cands = [c for prep in prepared for _, c in prep]
    counts = np.array([len(c) for c in cands], np.int64)
    all_poses = np.concatenate([c.poses for c in cands]) if cands else np.zeros((0, 4, 4))
    position, quat = encode_poses(all_poses)
    poses = decode_poses(position, quat)
    index = np.repeat(np.arange(len(cands)), counts)
    if len(poses) == 0:
        outcome = np.zeros(0, np.int64)
    elif partial_dir is not None and getattr(labeller, "per_object", False):
        ids = [s.object_id for specs in groups for s in specs]
        outcome = _label_per_object(labeller, objects, ids, index, poses, cands, partial_dir, config_hash(settings))
    else:
        outcome = np.asarray(run_labeller(labeller, objects, index, poses, cands))
    if outcome.shape != (len(poses),):
        raise ValueError(f"labeller returned shape {outcome.shape} for {len(poses)} grasps")
    out, o0, g0 = [], 0, 0
    for i, specs, prep in zip(indices, groups, prepared):
        n_obj = len(prep)
        n = int(counts[o0:o0 + n_obj].sum())
        grasp_object = (index[g0:g0 + n] - o0).astype(np.uint16)
        out.append(LabelShard(
            split=split, index=int(i), object_ids=tuple(s.object_id for s in specs),
            object_families=tuple(s.family for s in specs),
            object_seeds=np.array([int(s.seed) for s in specs], np.int64), grasp_object=grasp_object,
            position=position[g0:g0 + n], quat=quat[g0:g0 + n], outcome=outcome[g0:g0 + n].astype(np.uint8),
            outcome_names=tuple(labeller.outcome_names), success_code=int(labeller.success_code),
            settings_hash=config_hash(settings), world=world.name, world_version=world.version))
        o0, g0 = o0 + n_obj, g0 + n
    return out


def label_one_shard(split: str, index: int, specs: Sequence, prepared: Sequence, labeller, settings: dict,
                    world: WorldSource) -> LabelShard:
    """:func:`label_shards` of one shard."""
    return label_shards(split, [index], [specs], [prepared], labeller, settings, world)[0]


# --------------------------------------------------------------------------- the labelling run


class LabelRun(NamedTuple):
    """What :func:`label_split` did."""

    manifest: dict  # this process's manifest part
    labelled: list  # shard indices labelled by this run, in order
    skipped: list  # shard indices of this process found finished (here or in a skip manifest)
    remaining: list  # shard indices of this process left for a later run (budget, max_shards)
    grasps: int  # grasps labelled by this run
    seconds: float  # wall time of the labelling (first shard included)
    label_seconds: float  # seconds inside the labeller calls
    stopped_by_budget: bool


def _next_fits(durations: list, elapsed: float, budget_s: float | None) -> bool:
    """Whether one more shard fits: its estimate is the mean of this run's shard durations,
    the first (which compiles) left out once there are others."""
    if budget_s is None or not durations:
        return True
    est = float(np.mean(durations[1:] if len(durations) > 1 else durations))
    return elapsed + est <= budget_s


def label_split(root, split: str, labeller, config: LabelConfig | None = None, *, world: WorldSource | None = None,
                process_index: int = 0, process_count: int = 1, budget_s: float | None = None,
                skip: Sequence = (), max_shards: int | None = None, workers: int = 1, progress: bool = True,
                round_shards: int = 1, order: str = "increasing",
                clock: Callable[[], float] = time.monotonic) -> LabelRun:
    """Label this process's unfinished shards of ``split`` into ``root``.

    Process ``process_index`` of ``process_count`` takes the shards ``i`` with ``i %
    process_count == process_index`` in the order ``order`` (:func:`visit_order`: ``increasing``,
    or ``spread`` over the split), skips those finished in ``root``
    (any manifest there, file hash matching) or listed in a ``skip`` manifest file, and writes
    each new shard, then its entry into ``root/manifest-p<process_index>.json``.  ``budget_s``
    (seconds from the call): no new shard starts when the mean shard time so far says it would
    end after the budget (the shard under way is finished); ``max_shards`` caps the shards
    labelled.  ``round_shards``: shards labelled together in one labeller call (a round; the
    budget, the manifest and the progress advance per round, each shard still written and
    listed on its own), e.g. 8 for :class:`PaddedSimLabeller`'s layout groups.  ``workers`` > 1
    prepares the next round's candidates in that many processes while the labeller runs.
    ``clock``: seconds, monotonic.
    """
    config = config or default_config()
    world = world or resolve_world(config.world)
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count}), got {process_index}")
    if int(round_shards) < 1:
        raise ValueError(f"round_shards must be >= 1, got {round_shards}")
    t0 = clock()
    root = os.fspath(root)
    os.makedirs(os.path.join(root, "shards"), exist_ok=True)
    settings = label_settings(config, labeller, world)
    sh = config_hash(settings)
    local = {k: e for k, e in _entries_of(folder_manifests(root), sh).items() if shard_ok(root, e)}
    external = _entries_of([os.fspath(p) for p in skip], sh)
    part = os.path.join(root, part_name(process_index))
    mine = {k: e for k, e in _entries_of([part] if os.path.isfile(part) else [], sh).items() if k in local}
    specs = list(world.object_specs(split))
    n = num_shards(len(specs), config.shard_objects)
    ours = visit_order([i for i in range(n) if owner(i, process_count) == process_index], process_index, order)
    done = {i for i in ours if (split, i) in local or (split, i) in external}
    todo = [i for i in ours if i not in done]
    extra = dict(split_shards={split: n}, process_index=process_index, process_count=process_count)
    write = lambda: write_label_manifest(part, settings, list(mine.values()), **extra)  # noqa: E731
    manifest = write()
    if max_shards is not None:
        todo, later = todo[:max(0, int(max_shards))], todo[max(0, int(max_shards)):]
    else:
        later = []
    pool = (concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            if workers > 1 and todo else None)
    remote = functools.partial(prepare_spec, world.name, config=config)  # workers resolve the world by name
    rounds = [todo[k:k + int(round_shards)] for k in range(0, len(todo), int(round_shards))]
    submit = lambda rnd: [[pool.submit(remote, s) for s in shard_specs(specs, i, config.shard_objects)]  # noqa: E731
                          for i in rnd]

    def prep(spec):
        obj = world.make(spec)
        return obj, object_candidates(obj, spec.object_id, config)
    labelled, durations, grasps, label_s, stopped = [], [], 0, 0.0, False
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(shard_specs(specs, i, config.shard_objects)) for i in todo) * config.candidates_per_object
        bar = tqdm(total=total, desc=f"label {split} p{process_index}", unit="grasp", unit_scale=True, smoothing=0.1)
    try:
        ahead = submit(rounds[0]) if pool and rounds else None
        for k, rnd in enumerate(rounds):
            if not _next_fits(durations, clock() - t0, budget_s):
                stopped = True
                later = [i for r in rounds[k:] for i in r] + later
                break
            start = clock()
            groups = [shard_specs(specs, i, config.shard_objects) for i in rnd]
            if pool:
                prepared = [[f.result() for f in fs] for fs in ahead]
                ahead = submit(rounds[k + 1]) if k + 1 < len(rounds) else None
            else:
                prepared = [[prep(s) for s in group] for group in groups]
            l0 = clock()
            shards = label_shards(split, rnd, groups, prepared, labeller, settings, world,
                                  partial_dir=os.path.join(root, PARTIAL_DIR))
            l1 = clock() - l0
            label_s += l1
            for i, group, shard in zip(rnd, groups, shards):
                rel = shard_file(split, i)
                sha, content = save_label_shard(os.path.join(root, rel), shard)
                mine[(split, i)] = dict(split=split, index=i, file=rel, sha256=sha, content_sha256=content,
                                        num_objects=len(group), num_grasps=len(shard),
                                        num_success=int(shard.success.sum()),
                                        bytes=os.path.getsize(os.path.join(root, rel)),
                                        first_object=group[0].object_id, last_object=group[-1].object_id,
                                        seconds=round((clock() - start) / len(rnd), 3),
                                        label_seconds=round(l1 / len(rnd), 3), process_index=process_index)
                manifest = write()
                remove_partial(root, [s.object_id for s in group])
                labelled.append(i)
                grasps += len(shard)
                if bar is not None:
                    bar.update(len(shard))
            durations.append(clock() - start)
            if bar is not None:
                bar.set_postfix(shards=f"{len(labelled)}/{len(todo)}", labelled=grasps,
                                success=f"{manifest['num_success'] / max(1, manifest['num_grasps']):.2f}")
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
    return LabelRun(manifest, labelled, sorted(done), later, grasps, clock() - t0, label_s, stopped)


# --------------------------------------------------------------------------- the MJX labeller, one compile


def padding_objects(layout: Sequence[int] = (5, 1, 12, 16), hull_vertices: int = 42) -> tuple:
    """Two never-grasped objects that pad every MJX checker to one compiled shape.

    ``layout``: geoms per kind (box, sphere, capsule, convex).  One object's hulls are
    ``hull_vertices`` points on a sphere (the most faces and edges a hull of that many vertices
    has), the other's are prisms of ``min(hull_vertices / 2, 20)`` sides (the widest faces); they differ
    in every size, pose, density and friction, so every per-object model field varies across a
    padded checker whatever its real objects are."""
    if len(layout) != 4 or min(layout) < 0 or max(layout) == 0:
        raise ValueError(f"layout must be 4 non-negative counts (box, sphere, capsule, convex), got {layout}")
    if hull_vertices < 8:
        raise ValueError(f"hull_vertices must be >= 8, got {hull_vertices}")
    out = []
    for which in (0, 1):
        rng = np.random.default_rng([7, which])
        prims = []

        def pos():
            return tuple(rng.uniform(-0.05, 0.05, 3))

        def quat():
            q = rng.normal(size=4)
            return tuple(q / np.linalg.norm(q))

        for _ in range(layout[0]):
            prims.append(Primitive("box", tuple(rng.uniform(0.005, 0.02, 3)), pos(), tuple(quat())))
        for _ in range(layout[1]):
            prims.append(Primitive("sphere", (float(rng.uniform(0.005, 0.02)),), pos()))
        for _ in range(layout[2]):
            prims.append(Primitive("capsule", tuple(rng.uniform(0.005, 0.02, 2)), pos(), tuple(quat())))
        for _ in range(layout[3]):
            r = rng.uniform(0.01, 0.02)
            if which == 0:
                k = np.arange(hull_vertices) + 0.5
                phi, th = np.arccos(1 - 2 * k / hull_vertices), np.pi * (1 + 5 ** 0.5) * k
                v = r * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], -1)
                v *= rng.uniform(0.97, 1.03, (hull_vertices, 1))
            else:
                sides = min(hull_vertices // 2, 20)  # MJX warns about coplanar faces of more than 20
                t = 2 * np.pi * np.arange(sides) / sides
                ring = np.stack([r * np.cos(t), r * np.sin(t)], -1)
                v = np.concatenate([np.insert(ring, 2, z, axis=1) for z in (-r, r)])
            prims.append(Primitive("convex", (), pos(), tuple(quat()), vertices=v))
        out.append(CompoundObject(f"layout_padding_{which}", "padding", tuple(prims), density=100.0 + 50 * which,
                                  friction=0.6 + 0.2 * which))
    return tuple(out)


# Geoms per kind (box, sphere, capsule, convex) of the padded layouts, smallest first: over 556
# random non-blob `train` objects of the world 18 % fit the first, 40 % the second, 20 % the
# third and 21 % the fourth (docs/labels.md); an object beyond the last gets its own layout.
DEFAULT_LADDER = ((0, 0, 0, 2), (1, 1, 2, 4), (2, 1, 4, 8), (5, 2, 12, 16))


def parse_ladder(text: str) -> tuple:
    """``"0,0,0,2/1,1,2,4"`` -> ((0, 0, 0, 2), (1, 1, 2, 4)); ValueError on a bad ladder."""
    try:
        ladder = tuple(tuple(int(c) for c in step.split(",")) for step in text.split("/") if step.strip())
    except ValueError:
        raise ValueError(f"a layout ladder is '/'-separated box,sphere,capsule,convex counts, got {text!r}") from None
    return check_ladder(ladder)


def check_ladder(ladder) -> tuple:
    ladder = tuple(tuple(int(c) for c in step) for step in ladder)
    if not ladder:
        raise ValueError("a layout ladder needs at least one layout")
    for step in ladder:
        if len(step) != 4 or min(step) < 0 or max(step) == 0:
            raise ValueError(f"layout must be 4 non-negative counts (box, sphere, capsule, convex), got {step}")
    return ladder


def ladder_layout(counts: Sequence[int], ladder: Sequence[Sequence[int]]) -> tuple:
    """The first layout of ``ladder`` that holds an object of geom ``counts`` (per kind), else
    the kind-wise maximum of the last layout and ``counts`` (a layout of its own)."""
    counts = tuple(int(c) for c in counts)
    for step in ladder:
        if all(c <= s for c, s in zip(counts, step)):
            return tuple(step)
    return tuple(max(c, s) for c, s in zip(counts, ladder[-1]))


class PaddedSimLabeller(SimLabeller):
    """The MJX labeller (same outcomes as :class:`~hgd_jax.data.generate.SimLabeller`) shaped so
    that a whole labelling run compiles a few functions, one per layout of a ladder.

    Each object goes to the first layout of ``layouts`` that holds its geoms
    (:func:`ladder_layout`; an object beyond the last grows it and compiles once more); the
    objects of one layout are checked in groups of ``objects_per_call``, each group's checker
    holding them and then that layout's :func:`padding_objects` (never grasped) repeated up to
    ``objects_per_call`` + 2 objects, so geom layout, hull array shapes and the stacked object
    count are the same for every group of the layout.  Each group's batch is padded (its last
    grasp repeated) to a multiple of ``config.chunk_size`` and checked without the collision
    prescreen, so every chunk has one length.  The antipodal sampler already drops most
    colliding candidates, so the prescreen would save little here.  Every grasp pays the contact
    pairs of its layout's geoms at every step, so small objects in small layouts are checked
    many times faster than in one layout for all (docs/labels.md).  A call may hold the objects
    of several shards (:func:`label_split`'s ``round_shards``), so that every layout gets full
    groups.  ``layouts`` is one layout (4 counts) or a ladder of them."""

    name = "mjx"

    def __init__(self, config=None, objects_per_call: int = 16, layouts: Sequence = DEFAULT_LADDER,
                 hull_vertices: int = 42):
        super().__init__(config)
        if int(objects_per_call) < 1:
            raise ValueError(f"objects_per_call must be >= 1, got {objects_per_call}")
        self.objects_per_call = int(objects_per_call)
        if len(layouts) and np.ndim(layouts[0]) == 0:
            layouts = (layouts,)
        self.layouts = check_ladder(layouts)
        self.hull_vertices = int(hull_vertices)
        self._padding: dict = {}
        self.calls: list = []  # (layout, objects, grasps) of every checker call, in order

    def padding(self, layout: Sequence[int]) -> tuple:
        layout = tuple(layout)
        if layout not in self._padding:
            self._padding[layout] = padding_objects(layout, self.hull_vertices)
        return self._padding[layout]

    def layout_of(self, obj: CompoundObject) -> tuple:
        return ladder_layout(self.sim.Layout.of(obj).counts, self.layouts)

    def checker_objects(self, objects: Sequence[CompoundObject], layout: Sequence[int] | None = None) -> list:
        """``objects`` then the padding of ``layout`` (default: the layout of the largest of them)
        up to ``objects_per_call`` + 2 objects."""
        if layout is None:
            layout = ladder_layout(self.sim.Layout.union(objects).counts, self.layouts)
        pad = self.padding(layout)
        objs = list(objects) + list(pad)
        while len(objs) < self.objects_per_call + len(pad):
            objs.append(pad[len(objs) % len(pad)])
        return objs

    def __call__(self, objects: Sequence[CompoundObject], obj_index, poses) -> np.ndarray:
        idx, poses = np.asarray(obj_index, np.int64), np.asarray(poses, np.float64)
        n, chunk = len(poses), int(self.config.chunk_size)
        out = np.full(n, -1, np.int64)
        if n == 0:
            return out
        by_layout: dict = {}
        for i in np.unique(idx):
            by_layout.setdefault(self.layout_of(objects[i]), []).append(int(i))
        for layout in sorted(by_layout, key=lambda lay: (sum(lay), lay)):
            members = by_layout[layout]
            for g in range(0, len(members), self.objects_per_call):
                group = members[g:g + self.objects_per_call]
                rows = np.flatnonzero(np.isin(idx, group))
                local = np.searchsorted(np.asarray(group), idx[rows])  # group is sorted
                fill = -len(rows) % chunk
                li = np.concatenate([local, np.repeat(local[-1:], fill)])
                lp = np.concatenate([poses[rows], np.repeat(poses[rows[-1:]], fill, 0)])
                checker = self.sim.make_checker(self.checker_objects([objects[i] for i in group], layout),
                                                self.config)
                out[rows] = np.asarray(checker.check(li, lp, prescreen=False).outcome, np.int64)[:len(rows)]
                self.calls.append((layout, len(group), len(rows)))
        return out


__all__ = ["BYTES_PER_GRASP", "DEFAULT_LADDER", "LabelConfig", "LabelRun", "LabelShard", "PARTIAL_DIR", "PaddedSimLabeller",
           "WorldSource", "decode_poses", "default_config", "encode_poses", "folder_manifests", "label_settings",
           "label_shards", "label_split", "ladder_layout", "load_label_shard", "merge", "iter_label_shards", "owner",
           "padding_objects", "parse_ladder", "read_label_manifest", "remove_partial", "resolve_world", "save_label_shard",
           "shard_file", "shard_specs"]
