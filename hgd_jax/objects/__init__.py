"""Object library: procedural categories with part labels, user meshes, point clouds, grasp candidates.

Frames and units: object frame, metres, origin at the bounding-box centre (OakInk).
"""
from hgd_jax.objects.geometry import ObjectSDF, object_bounds, to_trimesh
from hgd_jax.objects.procedural import (CATEGORIES, SPLITS, categories, category_parts, make_object,
                                        object_split)

__all__ = ["CATEGORIES", "SPLITS", "ObjectSDF", "categories", "category_parts", "make_object",
           "object_bounds", "object_split", "to_trimesh"]
