"""Single-view partial clouds cut from a full surface cloud: the training augmentation that
shows the score network what one depth camera sees of an object.

A depth view (:mod:`hgd_jax.perception.depth`) keeps, per pixel, the nearest surface along the
pixel's ray; the points of that view are the surface the camera faces, less what other parts
of the object hide.  :func:`visible_mask` applies the same rule to a surface cloud (object
frame, metres) seen by a pinhole camera at ``eye`` looking at ``target``:

1. **Back faces** (with normals): a point whose outward normal points away from the camera,
   ``n . (eye - p) <= 0``, is never seen (a ray into a closed surface meets a front face
   first).
2. **Depth buffer**: the points are projected onto the image plane (``x / z``, ``y / z`` in the
   camera frame) and binned into square cells sized to the cloud's spacing (cell side
   ``cell_scale * sqrt(A / M)``, A the area of the projection's bounding box, M the point
   count; a static ``G x G`` grid with
   ``G = 2 ceil(sqrt(M)) + 2`` bounds it, coarser cells for very elongated projections).
   Each cell keeps the smallest depth of its points; a point is visible when its depth is
   within ``depth_tolerance`` cell widths (at its own depth, metres) of the smallest depth
   in its 3 x 3 cell neighbourhood (the neighbourhood closes the gaps between the sparse
   front points, as splatting each point over its neighbours would).

:func:`view_indices` draws a camera (direction uniform on the sphere, distance uniform in
``[distance_min, distance_max]`` metres from the cloud's centroid, looking at the centroid)
and picks ``num_points`` of the visible points (a fixed shape), each visible point with weight
``1 / (visible points in its cell)``: every covered cell is as likely as any other, as the
pixels of a depth image are, so surfaces seen at a grazing angle get fewer points, as in a real
view.  Without replacement when enough points are visible, cycling through them otherwise (as
:func:`hgd_jax.perception.depth.resample_points` does).  :func:`partial_views` is the training
augmentation: each object of a batch, with probability ``prob``, gets the visible points of a
random camera, the others their first ``num_points`` points (``prob = 0``: the clouds
unchanged).  The output points are always rows of the input; no noise is added.

Everything is pure JAX with static shapes (jit / vmap); keys are split before use.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class ViewKnobs(NamedTuple):
    """The camera and the visibility rule (float32 scalars; traced, so changing them never recompiles).

    distance_min, distance_max [m]: range of the camera's distance from the cloud's centroid
      (the demonstration camera of ``experiments.camera_demo`` stands 0.57-0.65 m away).
    cell_scale: depth-buffer cell side relative to the cloud's spacing ``sqrt(A / M)`` in the
      image plane (1: a 3 x 3 neighbourhood holds about five front points of a round object).
    depth_tolerance: how far behind the nearest depth of its neighbourhood a point may lie and
      still count as visible, in cell widths at the point's depth (5: a surface turned up to
      about 70 deg from the camera keeps its points).

The defaults are the ones that best match rendered depth views of the test objects
(``python -m experiments.camera_demo --view-fidelity``, docs/camera.md).
    """

    distance_min: jax.Array
    distance_max: jax.Array
    cell_scale: jax.Array
    depth_tolerance: jax.Array


def default_knobs(distance_min: float = 0.5, distance_max: float = 0.8, cell_scale: float = 1.0,
                  depth_tolerance: float = 5.0) -> ViewKnobs:
    """:class:`ViewKnobs` from numbers (metres, cell widths); ValueError on a bad range."""
    if not 0.0 < distance_min <= distance_max:
        raise ValueError(f"need 0 < distance_min <= distance_max metres, got {distance_min}, {distance_max}")
    if not (cell_scale > 0 and depth_tolerance >= 0):
        raise ValueError(f"need cell_scale > 0 and depth_tolerance >= 0, got {cell_scale}, {depth_tolerance}")
    return ViewKnobs(*(jnp.float32(v) for v in (distance_min, distance_max, cell_scale, depth_tolerance)))


def grid_size(num_points: int) -> int:
    """Side G of the static depth-buffer grid for a cloud of ``num_points`` points."""
    return 2 * math.isqrt(max(num_points - 1, 0)) + 4


def _camera_axes(eye: jax.Array, target: jax.Array) -> jax.Array:
    """(3, 3) columns x, y, z of a camera at ``eye`` looking at ``target`` (z towards the target)."""
    z = target - eye
    z = z / jnp.maximum(jnp.linalg.norm(z), 1e-12)
    up = jnp.where(jnp.abs(z[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    return jnp.stack([x, jnp.cross(z, x), z], -1)


class DepthCells(NamedTuple):
    """The depth-buffer binning of a cloud: visible (M,) bool and cell (M,) int32 (flat index)."""

    visible: jax.Array
    cell: jax.Array


def depth_cells(points: jax.Array, eye: jax.Array, target: jax.Array, normals: jax.Array | None = None,
                knobs: ViewKnobs | None = None) -> DepthCells:
    """The module's visibility rule for points (M, 3) (object frame, metres) seen from ``eye``
    (3,) looking at ``target`` (3,); ``normals`` (M, 3) outward unit normals or None (depth
    buffer only).  Returns which points are visible and each point's depth-buffer cell."""
    knobs = default_knobs() if knobs is None else knobs
    points = jnp.asarray(points, jnp.float32)
    m = points.shape[0]
    g = grid_size(m)
    axes = _camera_axes(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32))
    q = (points - eye) @ axes  # camera frame
    z = jnp.maximum(q[:, 2], 1e-6)
    u, v = q[:, 0] / z, q[:, 1] / z
    u0, v0 = jnp.min(u), jnp.min(v)
    w, h = jnp.max(u) - u0, jnp.max(v) - v0
    cell = jnp.maximum(knobs.cell_scale * jnp.sqrt(w * h / m), jnp.maximum(w, h) / (g - 3))
    cell = jnp.maximum(cell, 1e-9)
    iu = jnp.clip(jnp.floor((u - u0) / cell).astype(jnp.int32) + 1, 1, g - 2)
    iv = jnp.clip(jnp.floor((v - v0) / cell).astype(jnp.int32) + 1, 1, g - 2)
    flat = iu * g + iv
    zbuf = jnp.full((g * g,), jnp.inf, jnp.float32).at[flat].min(z)
    offsets = jnp.array([di * g + dj for di in (-1, 0, 1) for dj in (-1, 0, 1)], jnp.int32)
    z_near = jnp.min(zbuf[flat[:, None] + offsets[None]], axis=1)
    visible = z <= z_near + knobs.depth_tolerance * cell * z
    if normals is not None:
        visible = visible & (jnp.einsum("mc,mc->m", jnp.asarray(normals, jnp.float32), eye - points) > 0)
    return DepthCells(visible, flat)


def visible_mask(points: jax.Array, eye: jax.Array, target: jax.Array, normals: jax.Array | None = None,
                 knobs: ViewKnobs | None = None) -> jax.Array:
    """(M,) bool: the points (M, 3) (object frame, metres) a camera at ``eye`` looking at
    ``target`` sees (:func:`depth_cells`)."""
    return depth_cells(points, eye, target, normals, knobs).visible


def random_eye(key: jax.Array, points: jax.Array, knobs: ViewKnobs | None = None) -> jax.Array:
    """(3,) a camera position (object frame, metres): direction uniform on the sphere, distance
    uniform in ``[distance_min, distance_max]`` from the centroid of ``points`` (M, 3)."""
    knobs = default_knobs() if knobs is None else knobs
    k_dir, k_dist = jax.random.split(key)
    d = jax.random.normal(k_dir, (3,))
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-12)
    r = jax.random.uniform(k_dist, (), minval=knobs.distance_min, maxval=knobs.distance_max)
    return jnp.mean(points, axis=0) + r * d


class View(NamedTuple):
    """A drawn view: index (N,) int32 rows of the input cloud, eye (3,) the camera [m], object
    frame (it looks at the cloud's centroid), visible (M,) bool the rows it sees."""

    index: jax.Array
    eye: jax.Array
    visible: jax.Array


def view_indices(points: jax.Array, key: jax.Array, num_points: int, normals: jax.Array | None = None,
                 knobs: ViewKnobs | None = None) -> View:
    """``num_points`` (static) rows of ``points`` (M, 3) that a random camera sees, drawn with
    weight 1 / (visible points in their depth-buffer cell) (module doc)."""
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got {points.shape}")
    if normals is not None and jnp.shape(normals) != points.shape:
        raise ValueError(f"normals {jnp.shape(normals)} must match points {points.shape}")
    if not 1 <= num_points <= points.shape[0]:
        raise ValueError(f"num_points must lie in [1, {points.shape[0]}], got {num_points}")
    k_eye, k_pick = jax.random.split(key)
    eye = random_eye(k_eye, points, knobs)
    vis, cell = depth_cells(points, eye, jnp.mean(points, axis=0), normals, knobs)
    vis = jnp.where(jnp.any(vis), vis, True)  # a cloud the camera cannot see at all stays whole
    per_cell = jnp.zeros((grid_size(points.shape[0]) ** 2,), jnp.float32).at[cell].add(vis.astype(jnp.float32))
    log_w = -jnp.log(jnp.maximum(per_cell[cell], 1.0))
    score = jnp.where(vis, log_w + jax.random.gumbel(k_pick, vis.shape), -jnp.inf)
    _, order = jax.lax.top_k(score, num_points)  # visible rows first, by weighted random priority
    index = order[jnp.arange(num_points) % jnp.maximum(jnp.sum(vis), 1)]
    return View(index.astype(jnp.int32), eye, vis)


def partial_view(points: jax.Array, key: jax.Array, num_points: int, normals: jax.Array | None = None,
                 knobs: ViewKnobs | None = None) -> jax.Array:
    """(num_points, 3): the points of ``points`` (M, 3) a random camera sees (:func:`view_indices`)."""
    return jnp.asarray(points, jnp.float32)[view_indices(points, key, num_points, normals, knobs).index]


def partial_views(clouds: jax.Array, keys: jax.Array, prob, num_points: int, normals: jax.Array | None = None,
                  knobs: ViewKnobs | None = None) -> jax.Array:
    """The training augmentation: clouds (O, M, 3) (object frame, metres), one key per object
    (O,), ``normals`` (O, M, 3) or None.  Each object, with probability ``prob``, is replaced by
    the ``num_points`` points a random camera sees; the others keep their first ``num_points``
    points (with ``prob = 0`` and ``num_points = M`` the clouds come back unchanged).  Returns
    (O, num_points, 3)."""
    clouds = jnp.asarray(clouds, jnp.float32)
    if clouds.ndim != 3 or clouds.shape[2] != 3:
        raise ValueError(f"clouds must be (O, M, 3), got {clouds.shape}")
    if keys.shape[0] != clouds.shape[0]:
        raise ValueError(f"one key per object: {keys.shape[0]} keys for {clouds.shape[0]} clouds")

    def one(cloud, nrm, key):
        k_use, k_view = jax.random.split(key)
        use = jax.random.uniform(k_use, ()) < prob
        view = partial_view(cloud, k_view, num_points, nrm, knobs)
        return jnp.where(use, view, cloud[:num_points])

    if normals is None:
        return jax.vmap(lambda c, k: one(c, None, k))(clouds, keys)
    return jax.vmap(one)(clouds, jnp.asarray(normals, jnp.float32), keys)
