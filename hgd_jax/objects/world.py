"""The training world: over 10,000 objects from 41 shape families, split for generalisation.

Families: the 32 procedural categories (:mod:`hgd_jax.objects.procedural`), widened by a
deterministic per-instance transform (:func:`widen`: size scale, per-axis stretch where
exact, density and friction), the random families of :mod:`hgd_jax.objects.families`, and
"real" (the real meshes of :mod:`hgd_jax.objects.real_meshes`).

Splits (``WORLD_SPLITS``):

- "train": instances of the training families;
- "val" / "test": held-out instances of the training families (disjoint seed ranges);
- "val_families" / "test_families": every instance of a few whole families (categories
  and random families) that train never contains;
- "real_val": the real meshes, one object each.

An object is named by its id ``"<family>/<seed, 7 digits>"`` (``"real/<mesh name>"`` for real
meshes).  Seeds: train ``0..``, val ``1_000_000..``, test ``2_000_000..``, val_families
``3_000_000..``, test_families ``4_000_000..``; a family's generator is seeded by
``(crc32(family), seed)`` as in procedural.py, so growing a split keeps its instances.
Mesh families (blob, real) go through convex decomposition (``hgd_jax.sim.from_trimesh``,
CoACD, seconds per object; cached on disk under ``WorldConfig.cache_dir``).

Units: metres, kg/m^3; object frame with the origin at the bounding-box centre.
``WORLD_VERSION`` names the generating code: any change to what ``make`` returns bumps it.
"""
from __future__ import annotations

import dataclasses
import inspect
import zlib
from typing import NamedTuple

import numpy as np

from hgd_jax.objects import families as fam
from hgd_jax.objects.geometry import object_bounds, scale_primitive
from hgd_jax.objects.procedural import categories, make_object
from hgd_jax.shapes import CompoundObject

WORLD_VERSION = "1"
WORLD_SPLITS = ("train", "val", "test", "val_families", "test_families", "real_val")
SPLIT_SEED_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000, "val_families": 3_000_000,
                     "test_families": 4_000_000, "real_val": 0}
SPLIT_SEED_RANGE = 1_000_000
REAL_FAMILY = "real"


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """What the world contains (counts are per family; sizes in metres).

    category_counts: (train, val, test) instances of every training category.
    family_counts: (family, train, val, test) for the random families that are trained on.
    val_families / test_families: whole families (category or random family names) held out.
    held_out_counts: (instances per held-out category, per held-out random family).
    scale_range: per-instance size factor of the categories (log-uniform), clipped so the
      longest side stays in size_range (metres).
    anisotropy: per-axis stretch exp(U(-a, a)) (normalised to geometric mean 1) of category
      instances built from boxes and convex hulls only (exact there; spheres and capsules
      admit a uniform scale only).
    density_range (kg/m^3, log-uniform), friction_range (uniform): the categories' materials.
    mesh_max_hulls: most convex hulls per decomposed mesh (blob, real).
    blob_concavity: CoACD concavity threshold of the blobs (smooth shapes: coarser than the
      default of ``hgd_jax.sim.from_trimesh``, which the real meshes keep).
    cache_dir: folder of cached decompositions (None: no cache).
    """

    category_counts: tuple[int, int, int] = (180, 16, 16)
    family_counts: tuple[tuple[str, int, int, int], ...] = (
        ("union", 1500, 50, 50), ("polytope", 700, 30, 30), ("revolution", 800, 30, 30),
        ("vessel", 800, 30, 30), ("extrusion", 700, 30, 30), ("blob", 650, 20, 20))
    val_families: tuple[str, ...] = ("ring", "binoculars", "pincer")
    test_families: tuple[str, ...] = ("holed_plate", "superquadric", "lightbulb", "wrench")
    held_out_counts: tuple[int, int] = (40, 150)
    scale_range: tuple[float, float] = (0.6, 1.6)
    anisotropy: float = 0.25
    size_range: tuple[float, float] = fam.SIZE_RANGE
    density_range: tuple[float, float] = fam.SOLID_DENSITY
    friction_range: tuple[float, float] = fam.FRICTION
    mesh_max_hulls: int = fam.MAX_GEOMS
    blob_concavity: float = 0.1
    cache_dir: str | None = "data_cache/decomp"

    def __post_init__(self):
        known = set(categories()) | set(fam.FAMILIES)
        names = [f[0] for f in self.family_counts]
        for n in names + list(self.val_families) + list(self.test_families):
            if n not in known:
                raise ValueError(f"unknown family {n!r}; known: {', '.join(sorted(known))}")
        held = set(self.val_families) | set(self.test_families)
        if set(self.val_families) & set(self.test_families):
            raise ValueError("val_families and test_families overlap")
        if set(names) & held or set(names) & set(categories()) or len(set(names)) != len(names):
            raise ValueError("family_counts must list distinct random families that are not held out")
        counts = list(self.category_counts) + list(self.held_out_counts) + [c for f in self.family_counts
                                                                             for c in f[1:]]
        if any(int(c) < 0 or int(c) > SPLIT_SEED_RANGE for c in counts):
            raise ValueError(f"counts must lie in [0, {SPLIT_SEED_RANGE}]")
        if not 0 < self.scale_range[0] <= self.scale_range[1] or self.anisotropy < 0:
            raise ValueError("scale_range must be 0 < lo <= hi and anisotropy >= 0")
        if not 0 < self.size_range[0] < self.size_range[1]:
            raise ValueError("size_range must be 0 < lo < hi (metres)")
        if self.mesh_max_hulls < 1 or not self.blob_concavity > 0:
            raise ValueError("mesh_max_hulls must be >= 1 and blob_concavity > 0")


def default_config(**overrides) -> WorldConfig:
    """The world's default config (10,190 train objects), with field overrides."""
    return WorldConfig(**overrides)


class ObjectSpec(NamedTuple):
    """One object of the world: id ``"<family>/<seed>"``, family, split, instance seed."""

    object_id: str
    family: str
    split: str
    seed: int


def families() -> tuple[str, ...]:
    """Every family :func:`make` builds: the categories (sorted), the random families, "real"."""
    return categories() + fam.family_names() + (REAL_FAMILY,)


def _split_counts(split: str, cfg: WorldConfig) -> list[tuple[str, int]]:
    """(family, count) of `split`, in :func:`families` order."""
    held = set(cfg.val_families) | set(cfg.test_families)
    k = {"train": 0, "val": 1, "test": 2}.get(split)
    out = []
    if k is not None:
        out += [(c, cfg.category_counts[k]) for c in categories() if c not in held]
        out += [(f[0], f[1 + k]) for f in sorted(cfg.family_counts, key=lambda f: fam.family_names().index(f[0]))]
    elif split in ("val_families", "test_families"):
        chosen = set(cfg.val_families if split == "val_families" else cfg.test_families)
        out += [(c, cfg.held_out_counts[0]) for c in categories() if c in chosen]
        out += [(f, cfg.held_out_counts[1]) for f in fam.family_names() if f in chosen]
    return out


def _real_names() -> tuple[str, ...]:
    from hgd_jax.objects import real_meshes

    return real_meshes.names()


def object_specs(split: str, config: WorldConfig | None = None) -> list[ObjectSpec]:
    """The objects of `split` (deterministic, ordered by family then seed)."""
    cfg = config or default_config()
    if split not in WORLD_SPLITS:
        raise ValueError(f"split must be one of {WORLD_SPLITS}, got {split!r}")
    if split == "real_val":
        return [ObjectSpec(f"{REAL_FAMILY}/{n}", REAL_FAMILY, split, i) for i, n in enumerate(_real_names())]
    off = SPLIT_SEED_OFFSET[split]
    return [ObjectSpec(f"{f}/{off + i:07d}", f, split, off + i) for f, n in _split_counts(split, cfg) for i in range(n)]


def summary(config: WorldConfig | None = None) -> dict:
    """Counts: ``{split: {family: n}}`` plus ``"total"`` per split and ``"blob_fraction"`` of train."""
    cfg = config or default_config()
    out = {}
    for s in WORLD_SPLITS:
        counts = {REAL_FAMILY: len(_real_names())} if s == "real_val" else dict(_split_counts(s, cfg))
        out[s] = dict(counts, total=sum(counts.values()))
    out["blob_fraction"] = out["train"].get("blob", 0) / max(out["train"]["total"], 1)
    return out


# --------------------------------------------------------------------------- building


def _rng(stream: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(stream.encode()), int(seed)])


def widen(obj: CompoundObject, rng: np.random.Generator, config: WorldConfig | None = None) -> CompoundObject:
    """A procedural instance made wider-ranging, exactly: a per-axis stretch (objects of boxes and
    convex hulls only), a size factor from ``scale_range`` keeping the longest side within
    ``size_range``, and a density and friction.  The object stays centred on its bounding box."""
    cfg = config or default_config()
    exact_stretch = all(p.kind in ("box", "convex") for p in obj.primitives)
    log_f = rng.uniform(-cfg.anisotropy, cfg.anisotropy, size=3)
    f = np.exp(log_f - log_f.mean()) if exact_stretch else np.ones(3)
    b = object_bounds(obj)
    longest = float(np.max((b[1] - b[0]) * f))
    lo = max(cfg.scale_range[0], cfg.size_range[0] / longest)
    hi = min(cfg.scale_range[1], cfg.size_range[1] / longest)
    if hi < lo:  # the range misses size_range: stay within its nearest 20 %
        lo, hi = (cfg.size_range[1] * 0.8 / longest, hi) if hi < cfg.scale_range[0] else (lo, lo * 1.25)
    s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    density = float(np.exp(rng.uniform(*np.log(cfg.density_range))))
    friction = float(rng.uniform(*cfg.friction_range))
    prims = tuple(scale_primitive(p, s * f) for p in obj.primitives)
    return dataclasses.replace(obj, primitives=prims, density=density, friction=friction)


def _mesh_object(mesh, name: str, family: str, density: float, friction: float, cfg: WorldConfig,
                 **kwargs) -> CompoundObject:
    from hgd_jax.sim import from_trimesh

    if cfg.cache_dir is not None and "cache_dir" in inspect.signature(from_trimesh).parameters:
        kwargs["cache_dir"] = cfg.cache_dir
    return from_trimesh(mesh, name=name, category=family, max_hulls=cfg.mesh_max_hulls, density=density,
                        friction=friction, **kwargs)


def make(spec: ObjectSpec, config: WorldConfig | None = None) -> CompoundObject:
    """Build the object of `spec` (deterministic): a CompoundObject named ``spec.object_id`` whose
    category is the family.  Primitive families take milliseconds; blob and real go through
    convex decomposition (seconds, then cached under ``config.cache_dir``)."""
    cfg = config or default_config()
    if not isinstance(spec, ObjectSpec):
        spec = ObjectSpec(*spec)
    family, seed = spec.family, int(spec.seed)
    if family == REAL_FAMILY:
        from hgd_jax.objects import real_meshes

        name = spec.object_id.split("/", 1)[-1]
        if name not in real_meshes.names():
            raise ValueError(f"no real mesh {name!r} (object {spec.object_id!r})")
        rng = _rng("world/real/" + name, 0)
        density = float(np.exp(rng.uniform(*np.log(cfg.density_range))))
        return _mesh_object(real_meshes.load(name), spec.object_id, family, density,
                            float(rng.uniform(*cfg.friction_range)), cfg)
    if spec.object_id != f"{family}/{seed:07d}":
        raise ValueError(f"object id {spec.object_id!r} does not match family {family!r} and seed {seed}")
    if family in categories():
        obj = widen(make_object(family, seed), _rng("world/" + family, seed), cfg)
        return dataclasses.replace(obj, name=spec.object_id)
    if family not in fam.FAMILIES:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(families())}")
    if fam.FAMILIES[family].mesh_based:
        rng = fam.family_rng(family, seed)
        mesh = fam.blob_mesh(rng)
        density, friction = fam.blob_material(rng)
        return _mesh_object(mesh, spec.object_id, family, density, friction, cfg, concavity=cfg.blob_concavity)
    return fam.make_family_object(family, seed, name=spec.object_id)
