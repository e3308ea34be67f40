"""Object library: procedural categories with part labels, the training world (random shape
families, splits), user meshes, point clouds, grasp candidates.

Frames and units: object frame, metres, origin at the bounding-box centre (OakInk).
"""
from hgd_jax.objects.antipodal import GraspCandidates, sample_antipodal, sample_antipodal_cloud
from hgd_jax.objects.geometry import ObjectSDF, object_bounds, to_trimesh
from hgd_jax.objects.mesh_io import load_mesh, load_object
from hgd_jax.objects.pointcloud import PointCloud, sample_mesh_surface, sample_partial, sample_surface
from hgd_jax.objects.procedural import (CATEGORIES, SPLITS, categories, category_parts, make_object,
                                        object_split, split_of)
from hgd_jax.objects.world import WORLD_SPLITS, WORLD_VERSION, ObjectSpec, WorldConfig, object_specs

__all__ = ["CATEGORIES", "SPLITS", "WORLD_SPLITS", "WORLD_VERSION", "GraspCandidates", "ObjectSDF", "ObjectSpec",
           "PointCloud", "WorldConfig", "object_specs", "categories", "category_parts",
           "load_mesh", "load_object", "make_object", "object_bounds", "object_split", "sample_antipodal",
           "sample_antipodal_cloud", "sample_mesh_surface", "sample_partial", "sample_surface", "split_of", "to_trimesh"]
