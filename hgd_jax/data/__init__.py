"""Grasp datasets: npz shards + manifest, the training batch loader, the ACRONYM reader.

Frames and units: object frame (bounding-box centred), metres; grasps are 4x4
gripper-to-object poses in the Franka / ACRONYM gripper frame.
"""
from hgd_jax.data.dataset import (DatasetWriter, GraspDataset, ObjectRecord, iterate_batches, load_dataset,
                                  load_shard, read_manifest, save_shard)

__all__ = ["DatasetWriter", "GraspDataset", "ObjectRecord", "iterate_batches", "load_dataset", "load_shard",
           "read_manifest", "save_shard"]
