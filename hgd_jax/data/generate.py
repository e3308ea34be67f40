"""Grasp-dataset generation: antipodal candidates labelled by a pluggable labeller.

A labeller is any callable ``labeller(objects, obj_index (B,), poses (B, 4, 4)) ->
outcome (B,) int`` with attributes ``name`` (str), ``outcome_names`` (tuple of str) and
``success_code`` (int); poses are gripper-to-object transforms (object frame, metres).
:class:`SimLabeller` runs the batched MuJoCo MJX check of :mod:`hgd_jax.sim` (for the
GPU), :class:`MujocoLabeller` the same protocol in plain MuJoCo (for the CPU: no
compilation); :class:`GeometricLabeller` is a physics-free heuristic for tests only.
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Sequence

import numpy as np

from hgd_jax.data.dataset import ObjectRecord
from hgd_jax.objects.antipodal import AntipodalConfig, GraspCandidates, sample_antipodal
from hgd_jax.objects.pointcloud import sample_surface
from hgd_jax.objects.procedural import make_object, split_of
from hgd_jax.shapes import CompoundObject


class SimLabeller:
    """Labels grasps with the batched MJX check (``hgd_jax.sim.make_checker``)."""

    name = "mjx"

    def __init__(self, config=None):
        import hgd_jax.sim as sim

        self.sim = sim
        self.config = config if config is not None else sim.default_config()
        self.outcome_names = tuple(sim.OUTCOME_NAMES)
        self.success_code = int(sim.SUCCESS)

    def settings(self) -> dict:
        return {"labeller": self.name, "sim": self.sim.config_record(self.config)}

    def __call__(self, objects: Sequence[CompoundObject], obj_index, poses) -> np.ndarray:
        checker = self.sim.make_checker(list(objects), self.config)
        return np.asarray(checker.check(np.asarray(obj_index, np.int64), np.asarray(poses)).outcome, np.int64)


class MujocoLabeller(SimLabeller):
    """The same protocol in plain MuJoCo (``hgd_jax.sim.reference_check``, CPU, float64,
    one grasp at a time): no compilation, so it is the fast choice on a CPU."""

    name = "mujoco"
    per_object = True  # labels one object at a time: world shards keep each object's outcomes as it finishes

    def __call__(self, objects: Sequence[CompoundObject], obj_index, poses) -> np.ndarray:
        idx, poses = np.asarray(obj_index, np.int64), np.asarray(poses)
        out = np.zeros(len(poses), np.int64)
        for i, o in enumerate(objects):
            sel = np.nonzero(idx == i)[0]
            if len(sel):
                out[sel] = np.asarray(self.sim.reference_check(o, poses[sel], self.config).outcome)
        return out


@dataclasses.dataclass(frozen=True)
class GeometricLabeller:
    """Physics-free stand-in: success iff the contact normals are within `max_angle` (rad)
    of the closing axis and the jaw width is at least `min_width` metres.  Not a grasp
    check: use it for tests and pipeline smoke runs, never for training data."""

    max_angle: float = float(np.deg2rad(15.0))
    min_width: float = 0.004
    name: str = "geometric"
    outcome_names: tuple[str, ...] = ("success", "failure")
    success_code: int = 0

    def settings(self) -> dict:
        return {"labeller": self.name, "max_angle": self.max_angle, "min_width": self.min_width}

    def __call__(self, objects, obj_index, poses, candidates: Sequence[GraspCandidates] | None = None):
        if candidates is None:
            raise ValueError("GeometricLabeller needs the candidates' contacts")
        out = []
        for c in candidates:
            axis = c.contacts[:, 1] - c.contacts[:, 0]
            axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
            cos = np.minimum(-np.einsum("ij,ij->i", c.normals[:, 0], axis), np.einsum("ij,ij->i", c.normals[:, 1], axis))
            out.append(np.where((cos >= np.cos(self.max_angle)) & (c.widths >= self.min_width), 0, 1))
        return np.concatenate(out) if out else np.zeros(0, np.int64)


def object_rng(seed: int, name: str) -> np.random.Generator:
    """Generator of one object's data, independent of the order objects are processed in."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


def prepare_object(obj: CompoundObject, grasps_per_object: int, cloud_points: int, seed: int = 0,
                   antipodal: AntipodalConfig | None = None):
    """(obj, GraspCandidates, PointCloud) of one object, from its own deterministic stream."""
    rng = object_rng(seed, obj.name)
    cands = sample_antipodal(obj, grasps_per_object, seed=rng, config=antipodal)
    return obj, cands, sample_surface(obj, cloud_points, seed=rng)


def prepare_procedural(instance: tuple[str, int], grasps_per_object: int, cloud_points: int, seed: int = 0,
                       antipodal: AntipodalConfig | None = None):
    """:func:`prepare_object` of a procedural (category, instance seed); picklable for process pools."""
    return prepare_object(make_object(*instance), grasps_per_object, cloud_points, seed, antipodal)


def run_labeller(labeller, objects, obj_index, poses, candidates: Sequence[GraspCandidates]) -> np.ndarray:
    """Outcome codes (B,) of one labeller call; the candidates go to a labeller that needs their
    contacts (:class:`GeometricLabeller`)."""
    if isinstance(labeller, GeometricLabeller):
        return np.asarray(labeller(objects, obj_index, poses, candidates=candidates))
    return np.asarray(labeller(objects, obj_index, poses))


def label_prepared(prepared, labeller, splits=None, seeds=None) -> list[ObjectRecord]:
    """Label prepared objects (see :func:`prepare_object`) in one labeller call -> ObjectRecords."""
    objects = [p[0] for p in prepared]
    cands = [p[1] for p in prepared]
    poses = np.concatenate([c.poses for c in cands]) if cands else np.zeros((0, 4, 4))
    index = np.concatenate([np.full(len(c), i) for i, c in enumerate(cands)]).astype(np.int64)
    outcome = np.zeros(0, np.int64) if len(poses) == 0 else run_labeller(labeller, objects, index, poses, cands)
    recs = []
    for i, (o, c, pc) in enumerate(prepared):
        oc = outcome[index == i]
        recs.append(ObjectRecord(
            name=o.name, category=o.category, cloud=pc.points, grasps=c.poses.astype(np.float32),
            success=oc == labeller.success_code, cloud_normals=pc.normals, cloud_parts=pc.parts,
            part_names=o.parts, outcome=oc.astype(np.int8), outcome_names=tuple(labeller.outcome_names),
            widths=c.widths.astype(np.float32), contacts=c.contacts.astype(np.float32), contact_parts=c.parts,
            source="procedural", split=(splits[i] if splits else "train"), seed=(seeds[i] if seeds else -1),
            density=o.density, friction=o.friction))
    return recs


def label_objects(objects: Sequence[CompoundObject], labeller, grasps_per_object: int, cloud_points: int,
                  seed: int = 0, antipodal: AntipodalConfig | None = None) -> list[ObjectRecord]:
    """Candidates, clouds and labels for a group of objects (labelled in one labeller call)."""
    return label_prepared([prepare_object(o, grasps_per_object, cloud_points, seed, antipodal) for o in objects],
                          labeller)


def label_procedural(instances: Sequence[tuple[str, int]], labeller, grasps_per_object: int, cloud_points: int,
                     seed: int = 0, antipodal: AntipodalConfig | None = None, prepared=None) -> list[ObjectRecord]:
    """Records of procedural (category, instance seed) pairs; `prepared` may hold their
    :func:`prepare_procedural` results (e.g. computed in worker processes)."""
    if prepared is None:
        prepared = [prepare_procedural(cs, grasps_per_object, cloud_points, seed, antipodal) for cs in instances]
    return label_prepared(prepared, labeller, splits=[split_of(s) for _, s in instances],
                          seeds=[int(s) for _, s in instances])
