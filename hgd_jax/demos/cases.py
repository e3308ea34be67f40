"""Benchmark cases: one demonstration on one object, with every input a grasping method needs.

A case holds the procedural object, the demonstration read from a demo set, a full surface
cloud, four single-view clouds (cameras seeded per object) and the demonstration's target
(P_region, D_direct) computed on the full cloud, which the task-compliance metric uses.
Clouds and targets are in the object frame, metres.  Every draw is seeded by the benchmark
seed, the object's instance seed and the case's position, so a demo set and a seed give the
same cases on any machine.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.demos import dataset as demo_data
from hgd_jax.diffusion import guidance
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.targets import demo_to_target
from hgd_jax.objects.pointcloud import PointCloud, random_camera, sample_partial, sample_surface
from hgd_jax.objects.procedural import make_object
from hgd_jax.shapes import CompoundObject

NUM_VIEWS = 4


@dataclasses.dataclass(frozen=True)
class Case:
    """One demonstration on one object.

    obj: the object; record: the demonstration (spec, part, MANO parameters, generator meta);
    hand: the same MANO parameters as float32 jnp arrays, for jitted methods; cloud: (N, 3)
    full surface cloud; views: :data:`NUM_VIEWS` single-view PointClouds (N points each);
    target: the demonstration's GraspTarget on the full cloud."""

    obj: CompoundObject
    record: demo_data.DemoRecord
    hand: mano_lib.ManoParams
    cloud: np.ndarray
    views: tuple[PointCloud, ...]
    target: guidance.GraspTarget


def make_cases(records, num_points: int, seed: int, hand_model) -> list[Case]:
    """Cases of demonstration records: clouds of `num_points` points and targets with
    `hand_model` (a hand model of :mod:`hgd_jax.hand`)."""
    cases = []
    objs = {}
    # jitted once (the hand model closed over): eager, the hand forward dominates this loop
    to_target = jax.jit(lambda hand, cloud: demo_to_target(hand, cloud, model=hand_model))
    for r in records:
        if r.spec.object_name not in objs:
            objs[r.spec.object_name] = make_object(r.spec.category, r.spec.object_seed)
        obj = objs[r.spec.object_name]
        rng = np.random.default_rng([seed, r.spec.object_seed, len(cases)])
        cloud = sample_surface(obj, num_points, seed=rng).points
        cams = [random_camera(np.random.default_rng([seed, r.spec.object_seed, k])) for k in range(NUM_VIEWS)]
        views = tuple(sample_partial(obj, num_points, camera=c, seed=rng) for c in cams)
        tgt = to_target(mano_lib.ManoParams(*(jnp.asarray(x) for x in r.params)), jnp.asarray(cloud))
        hand = mano_lib.ManoParams(*(jnp.asarray(x, jnp.float32) for x in r.params))
        cases.append(Case(obj, r, hand, cloud, views, guidance.GraspTarget(tgt.point, tgt.rot)))
    return cases


def load_cases(demo_dir: str, split: str, per_category: int, demo_seed: int, categories, tasks, hand_model,
               num_points: int, seed: int, max_demos: int | None = None,
               progress: bool = True) -> tuple[list[Case], float]:
    """(cases, seconds spent on the demo set) for the demo set at `demo_dir` (written if
    missing: :func:`hgd_jax.demos.dataset.load_or_write`); the first `max_demos` only when given."""
    t0 = time.perf_counter()
    records = demo_data.load_or_write(demo_dir, split, per_category, demo_seed, categories, tasks, model=hand_model,
                                      progress=progress)
    if max_demos:
        records = records[:max_demos]
    t_demos = time.perf_counter() - t0
    return make_cases(records, num_points, seed, hand_model), t_demos


def demo_set_meta(demo_dir: str) -> dict:
    """The record of a demo set that result files carry: its directory and manifest identity."""
    manifest = demo_data.read_manifest(demo_dir)
    return {"dir": demo_dir, **{k: v for k, v in manifest.items()
                                if k in ("version", "digest", "seed", "num_demos", "split")}}
