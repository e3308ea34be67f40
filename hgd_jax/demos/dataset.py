"""Versioned demonstration sets in OakInk's file layout.

A demo set is fixed by (split, objects per category, categories, tasks, seed, generator
version, :class:`~hgd_jax.demos.generator.DemoConfig`, hand model) and written as::

    root/manifest.json
    root/{category}/{object_name}/{task}_{seed:04d}/hand_param.pkl   # OakInk: pose, shape, tsl
    root/{category}/{object_name}/{task}_{seed:04d}/source.txt       # OakInk intent code
    root/{category}/{object_name}/{task}_{seed:04d}/meta.json        # generator metadata

``hand_param.pkl`` is OakInk-Shape's format (:func:`hgd_jax.hand.oakink.save_hand_param`),
so :func:`read_demo_set` reads hands with the same reader that serves real OakInk grasps
(:func:`hgd_jax.hand.oakink.load_hand_param`).  The manifest carries the set's identity
(version, seed, settings), every entry with the SHA-256 of its ``hand_param.pkl``, and a
digest over all entries.  Writing is resumable (entries whose files exist with the same
settings are kept) and atomic per file.  Object frame, metres.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hgd_jax.atomic import atomic_write_bytes
from hgd_jax.demos.generator import GENERATOR_VERSION, DemoConfig, generate_demo
from hgd_jax.demos.tasks import INTENT_CODES, TASKS, task_part
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.oakink import load_hand_param, save_hand_param
from hgd_jax.objects.procedural import categories as all_categories, make_object, object_split

FORMAT_NAME = "hgd-jax-demos"
DEMO_SET_VERSION = 1


class DemoSpec(NamedTuple):
    category: str
    object_seed: int
    task: str
    seed: int

    @property
    def object_name(self) -> str:
        from hgd_jax.objects.procedural import object_name
        return object_name(self.category, self.object_seed)

    @property
    def relpath(self) -> str:
        return f"{self.category}/{self.object_name}/{self.task}_{self.seed:04d}"


class DemoRecord(NamedTuple):
    """One demonstration read back: spec, part label, params (:class:`ManoParams`, numpy
    float32), meta (the generator's metadata dict), path of its hand_param.pkl."""

    spec: DemoSpec
    part: str
    params: mano_lib.ManoParams
    meta: dict
    path: str


def demo_specs(split: str = "test", per_category: int = 1, seed: int = 0, categories=None, tasks=None
               ) -> list[DemoSpec]:
    """The demonstrations of a set: every object of the split (first `per_category` per
    category) x every task, all with demo seed `seed`."""
    cats = all_categories() if categories is None else tuple(categories)
    tasks = TASKS if tasks is None else tuple(tasks)
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; tasks: {TASKS}")
    return [DemoSpec(c, s, t, int(seed)) for c, s in object_split(split, per_category, cats) for t in tasks]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _settings(split, per_category, seed, cats, tasks, config: DemoConfig, hand: str) -> dict:
    return {"format": FORMAT_NAME, "version": DEMO_SET_VERSION, "generator_version": GENERATOR_VERSION,
            "split": split, "per_category": int(per_category), "seed": int(seed), "categories": list(cats),
            "tasks": list(tasks), "hand": hand, "config": dataclasses.asdict(config)}


def write_demo_set(root, split: str = "test", per_category: int = 1, seed: int = 0, categories=None, tasks=None,
                   model: mano_lib.HandModel | None = None, hand_name: str = "builtin",
                   config: DemoConfig | None = None, progress: bool = True) -> dict:
    """Generate (or complete) the demo set under `root`; returns the manifest dict.

    hand_name names the hand model in the manifest (``builtin`` or the MANO file's name).
    """
    cfg = DemoConfig() if config is None else config
    cats = all_categories() if categories is None else tuple(categories)
    tasks = TASKS if tasks is None else tuple(tasks)
    specs = demo_specs(split, per_category, seed, cats, tasks)
    settings = _settings(split, per_category, seed, cats, tasks, cfg, hand_name)
    key = json.dumps({k: v for k, v in settings.items() if k not in ("categories", "tasks", "per_category")},
                     sort_keys=True)
    root = Path(root)
    entries = []
    objects = {}
    it = specs
    if progress:
        from tqdm import tqdm
        it = tqdm(specs, desc="demos", unit="demo")
    for spec in it:
        d = root / spec.relpath
        meta_path, pkl = d / "meta.json", d / "hand_param.pkl"
        meta = None
        if meta_path.exists() and pkl.exists():
            old = json.loads(meta_path.read_text())
            if old.get("settings_key") == key:
                meta = old
        if meta is None:
            if spec.object_name not in objects:
                objects = {spec.object_name: make_object(spec.category, spec.object_seed)}
            demo = generate_demo(objects[spec.object_name], spec.task, spec.seed, model=model, config=cfg)
            fd, tmp = tempfile.mkstemp(dir=root if root.exists() else None, suffix=".pkl")
            os.close(fd)
            save_hand_param(tmp, demo.hand_param())
            d.mkdir(parents=True, exist_ok=True)
            os.replace(tmp, pkl)
            atomic_write_bytes(d / "source.txt", (INTENT_CODES[spec.task] + "\n").encode())
            meta = dict(demo.metadata(), object_seed=int(spec.object_seed), settings_key=key)
            atomic_write_bytes(meta_path, json.dumps(meta, indent=1, sort_keys=True).encode())
        entries.append({"path": f"{spec.relpath}/hand_param.pkl", "sha256": _sha256(pkl),
                        **{k: v for k, v in meta.items() if k != "settings_key"}})
    digest = hashlib.sha256("".join(e["path"] + e["sha256"] for e in entries).encode()).hexdigest()
    manifest = dict(settings, num_demos=len(entries), digest=digest, entries=entries)
    atomic_write_bytes(root / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True).encode())
    return manifest


def read_manifest(root) -> dict:
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"no demo set at {root} (manifest.json missing)")
    m = json.loads(path.read_text())
    if m.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a {FORMAT_NAME} manifest")
    if int(m.get("version", -1)) != DEMO_SET_VERSION:
        raise ValueError(f"{path}: demo set version {m.get('version')}, this code reads {DEMO_SET_VERSION}")
    return m


def read_demo_set(root, verify: bool = True) -> list[DemoRecord]:
    """All demonstrations of the set at `root` (manifest order).  With `verify`, every
    hand_param.pkl must match its recorded SHA-256 (ValueError otherwise)."""
    root = Path(root)
    m = read_manifest(root)
    out = []
    for e in m["entries"]:
        pkl = root / e["path"]
        if verify and _sha256(pkl) != e["sha256"]:
            raise ValueError(f"{pkl} does not match the manifest (changed after writing)")
        params = load_hand_param(pkl)
        params = mano_lib.ManoParams(*(np.asarray(x, np.float32) for x in params))
        spec = DemoSpec(e["category"], int(e["object_seed"]), e["task"], int(e["seed"]))
        out.append(DemoRecord(spec, e["part"], params, e, str(pkl)))
    return out


def load_or_write(root, split: str = "test", per_category: int = 1, seed: int = 0, categories=None, tasks=None,
                  **kwargs) -> list[DemoRecord]:
    """The demonstrations of these settings from the set at `root`, generating what is missing.

    Never narrows or overwrites a set: when `root` already holds a set of the same split,
    seed, generator and config, the records asked for are read from it (a subset of
    categories, tasks or objects per category is just filtered) or, if some are missing,
    the set is first extended to the union (existing files are reused).  A set written with
    other settings raises ValueError (use another directory).  Without ``config=``, an
    existing set's own generator config (its manifest) is taken, so a set written with
    other generator settings is read as it is.  Order: :func:`demo_specs`.
    """
    cats = all_categories() if categories is None else tuple(categories)
    tasks = TASKS if tasks is None else tuple(tasks)
    try:
        m = read_manifest(root)
    except FileNotFoundError:
        m = None
    if kwargs.get("config") is None and m is not None and isinstance(m.get("config"), dict):
        kwargs["config"] = DemoConfig(**m["config"])
    cfg = kwargs.get("config") or DemoConfig()
    want = demo_specs(split, per_category, seed, cats, tasks)
    if m is not None:
        fixed_want = (split, int(seed), GENERATOR_VERSION, json.loads(json.dumps(dataclasses.asdict(cfg))))
        fixed_have = (m.get("split"), m.get("seed"), m.get("generator_version"), m.get("config"))
        if fixed_want != fixed_have:
            raise ValueError(f"the demo set at {root} was written with other settings (split, seed, generator "
                             f"version, config: {fixed_have[:3]} ...; asked for {fixed_want[:3]} ...): pass another "
                             "directory rather than overwrite it")
        have = {e["path"].rsplit("/", 1)[0] for e in m["entries"]}
        if any(s.relpath not in have for s in want):
            cats = tuple(dict.fromkeys(list(m["categories"]) + list(cats)))
            tasks = tuple(dict.fromkeys(list(m["tasks"]) + list(tasks)))
            write_demo_set(root, split, max(int(per_category), int(m["per_category"])), seed, cats, tasks, **kwargs)
    else:
        write_demo_set(root, split, per_category, seed, cats, tasks, **kwargs)
    by_path = {r.spec.relpath: r for r in read_demo_set(root)}
    return [by_path[s.relpath] for s in want]


__all__ = ["DEMO_SET_VERSION", "DemoRecord", "DemoSpec", "demo_specs", "load_or_write", "read_demo_set",
           "read_manifest", "task_part", "write_demo_set"]
