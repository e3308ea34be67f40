"""Single-view depth: a depth image and pinhole intrinsics -> a cloud in the camera frame,
and a synthetic depth renderer (ray casting in JAX) for partial views of a mesh.

Camera model and frame
----------------------
A pinhole camera, OpenCV convention (:mod:`hgd_jax.perception.frames`): the camera frame
has x to the right of the image, y down, z along the optical axis.  Pixel (row v,
column u), with integer coordinates at pixel centres, sees the ray through
``((u - cx) / fx, (v - cy) / fy, 1)``; a depth image holds each pixel's z in metres (the
distance along the optical axis, not along the ray), 0 where the pixel has no return::

    x = (u - cx) * z / fx,   y = (v - cy) * z / fy

Shapes are static: an image is (H, W); :func:`depth_to_cloud` returns all H * W pixels
with a validity mask, and :func:`resample_points` picks a fixed number of valid ones, so
both run under ``jax.jit`` / ``jax.vmap``.

Rendering
---------
:func:`cast_rays` intersects one ray per pixel with every triangle (Moller-Trumbore, brute
force, one image row at a time in ``lax.map``; rows the mesh's projection misses are
skipped) and keeps the nearest hit.  :func:`render_depth` is the host wrapper: a trimesh
mesh (object frame) at a pose in the camera frame, optional occluding meshes (the
demonstrating hand, a box), and :class:`DepthNoise` -- Gaussian depth noise, pixel dropout,
a straight-edged occluder hiding a fraction of the object, and outliers (mask pixels whose
depth is replaced by a random one, as at segmentation edges).  Cost: (rows hit) x W x
faces triangle tests; a 160 x 120 image of a 2,000-face mesh takes well under a second on
the 2-core CPU.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3


class PinholeIntrinsics(NamedTuple):
    """Focal lengths fx, fy and principal point cx, cy, in pixels (float32 scalars)."""

    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> PinholeIntrinsics:
    """:class:`PinholeIntrinsics` from numbers (pixels); ValueError on non-positive focal lengths."""
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be > 0 pixels, got fx={fx}, fy={fy}")
    if not all(np.isfinite([fx, fy, cx, cy])):
        raise ValueError("intrinsics must be finite")
    return PinholeIntrinsics(*(jnp.float32(v) for v in (fx, fy, cx, cy)))


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float) -> PinholeIntrinsics:
    """Square pixels, principal point at the image centre, horizontal field of view [deg]."""
    if not 0 < fov_x_deg < 180:
        raise ValueError(f"fov_x_deg must be in (0, 180), got {fov_x_deg}")
    f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2)
    return intrinsics(f, f, (width - 1) / 2, (height - 1) / 2)


class DepthImage(NamedTuple):
    """depth (H, W) float32 [m]: z in the camera frame of whatever each pixel sees (the object,
    an occluder), 0 = no return; mask (H, W) bool: the pixels segmented as the object (what
    an object mask from a detector would give), all with a return."""

    depth: jax.Array
    mask: jax.Array


class DepthNoise(NamedTuple):
    """Degradations of a rendered view (float32 scalars; traced, so changing them never recompiles).

    depth_std [m]: std of Gaussian noise added to every return.
    dropout: fraction of the object's pixels that lose their depth (random pixels).
    occlusion: fraction of the object's pixels hidden by a straight-edged occluder coming in
      from a random side of the image (they leave the mask).
    outliers: fraction of the object's remaining pixels whose depth is replaced by one
      drawn uniformly within ``outlier_range`` [m] of the object's depth range.
    """

    depth_std: jax.Array
    dropout: jax.Array
    occlusion: jax.Array
    outliers: jax.Array
    outlier_range: jax.Array


def depth_noise(depth_std: float = 0.0, dropout: float = 0.0, occlusion: float = 0.0, outliers: float = 0.0,
                outlier_range: float = 0.1) -> DepthNoise:
    """:class:`DepthNoise` (default: none); fractions in [0, 1), lengths in metres."""
    for name, v in (("dropout", dropout), ("occlusion", occlusion), ("outliers", outliers)):
        if not 0.0 <= v < 1.0:
            raise ValueError(f"{name} must be a fraction in [0, 1), got {v}")
    if depth_std < 0 or outlier_range < 0:
        raise ValueError("depth_std and outlier_range must be >= 0 metres")
    return DepthNoise(*(jnp.float32(v) for v in (depth_std, dropout, occlusion, outliers, outlier_range)))


# --- depth -> cloud ----------------------------------------------------------------------

def pixel_rays(intr: PinholeIntrinsics, height: int, width: int) -> jax.Array:
    """(H, W, 3) ray directions ((u - cx) / fx, (v - cy) / fy, 1), camera frame."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij")
    return jnp.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, jnp.ones_like(u)], -1)


def depth_to_cloud(depth: jax.Array, intr: PinholeIntrinsics, mask: jax.Array | None = None
                   ) -> tuple[jax.Array, jax.Array]:
    """Back-project every pixel: (points (H * W, 3) camera frame [m], valid (H * W,) bool).

    A pixel is valid where its depth is positive and finite and, with ``mask`` (H, W), where
    the mask is set.  Invalid rows hold zeros.  Jittable; vmap over images of one size.
    """
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if mask is not None and jnp.shape(mask) != depth.shape:
        raise ValueError(f"mask shape {jnp.shape(mask)} differs from depth shape {depth.shape}")
    valid = jnp.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid = valid & jnp.asarray(mask, bool)
    z = jnp.where(valid, depth, 0.0)
    pts = pixel_rays(intr, *depth.shape) * z[..., None]
    return pts.reshape(-1, 3), valid.reshape(-1)


def cloud_points(depth, intr: PinholeIntrinsics, mask=None) -> np.ndarray:
    """The valid points only, (M, 3) float32 NumPy, camera frame [m] (host helper)."""
    pts, valid = depth_to_cloud(depth, intr, mask)
    return np.asarray(pts)[np.asarray(valid)]


def resample_points(points: jax.Array, valid: jax.Array, num: int, key: jax.Array) -> jax.Array:
    """``num`` (static) of the valid points (N, 3), drawn uniformly without replacement when
    there are enough, with replacement otherwise: (num, 3).  Jittable; at least one point
    must be valid (with none, the rows are arbitrary points)."""
    valid = jnp.asarray(valid, bool)
    n_valid = jnp.sum(valid)
    # random priority per point; valid points first (without replacement)
    prio = jax.random.uniform(key, valid.shape) + jnp.where(valid, 0.0, 2.0)
    order = jnp.argsort(prio)
    idx = order[jnp.arange(num) % jnp.maximum(n_valid, 1)]
    return jnp.asarray(points)[idx]


# --- ray casting -------------------------------------------------------------------------

def _row_hits(dirs: jax.Array, tri: jax.Array, eps: float = 1e-9) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of rays from the origin along dirs (W, 3) with triangles (F, 3, 3):
    (t (W,), face (W,) int32, -1 = miss).  t is the ray parameter (depth when d_z = 1)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]  # (F, 3)
    p = jnp.cross(dirs[:, None, :], e2[None])  # (W, F, 3)
    det = jnp.einsum("fc,wfc->wf", e1, p)
    ok = jnp.abs(det) > eps
    inv = 1.0 / jnp.where(ok, det, 1.0)
    s = -v0  # ray origin 0 minus v0, (F, 3)
    u = jnp.einsum("fc,wfc->wf", s, p) * inv
    q = jnp.cross(s, e1)  # (F, 3)
    v = jnp.einsum("wc,fc->wf", dirs, q) * inv
    t = jnp.einsum("fc,fc->f", e2, q)[None] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    t = jnp.where(hit, t, jnp.inf)
    face = jnp.argmin(t, axis=1).astype(jnp.int32)
    t_min = jnp.min(t, axis=1)
    return t_min, jnp.where(jnp.isfinite(t_min), face, -1)


def cast_rays(triangles: jax.Array, intr: PinholeIntrinsics, height: int, width: int
              ) -> tuple[jax.Array, jax.Array]:
    """Nearest surface per pixel of triangles (F, 3, 3) in the camera frame [m]:
    (depth (H, W) [m], 0 = miss; face (H, W) int32, the triangle hit, -1 = miss).

    ``height`` and ``width`` are static; jit it with them closed over (``render_depth`` does).
    """
    tri = jnp.asarray(triangles, jnp.float32)
    rays = pixel_rays(intr, height, width)  # (H, W, 3)
    verts = tri.reshape(-1, 3)
    in_front = verts[:, 2] > 1e-6
    v_img = intr.fy * verts[:, 1] / jnp.where(in_front, verts[:, 2], 1.0) + intr.cy
    all_front = jnp.all(in_front)
    lo = jnp.where(all_front, jnp.min(v_img) - 1.0, -jnp.inf)
    hi = jnp.where(all_front, jnp.max(v_img) + 1.0, jnp.inf)

    def row(args):
        r, dirs = args
        miss = (jnp.full((width,), jnp.inf, jnp.float32), jnp.full((width,), -1, jnp.int32))
        return jax.lax.cond((r >= lo) & (r <= hi), lambda d: _row_hits(d, tri), lambda d: miss, dirs)

    t, face = jax.lax.map(row, (jnp.arange(height, dtype=jnp.float32), rays))
    return jnp.where(face >= 0, t, 0.0), face


def apply_noise(image: DepthImage, noise: DepthNoise, key: jax.Array) -> DepthImage:
    """The degradations of :class:`DepthNoise` applied to a clean view (jittable).

    In order: the occluder (object pixels on the low side of a random straight edge leave
    the mask and lose their depth), dropout (any return is lost with probability
    ``dropout``), Gaussian noise on every remaining return, outliers among the remaining
    object pixels.  The mask ends as the object pixels that still have a return.
    """
    k_dir, k_drop, k_noise, k_pick, k_val = jax.random.split(key, 5)
    depth, mask = jnp.asarray(image.depth, jnp.float32), jnp.asarray(image.mask, bool)
    ret = depth > 0
    obj = mask & ret
    h, w = depth.shape
    v, u = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    ang = jax.random.uniform(k_dir, (), minval=0.0, maxval=2 * jnp.pi)
    s = jnp.cos(ang) * u + jnp.sin(ang) * v  # position across the occluder's edge
    s_sorted = jnp.sort(jnp.where(obj, s, jnp.inf).reshape(-1))
    k = jnp.floor(noise.occlusion * jnp.sum(obj)).astype(jnp.int32)
    cut = jnp.where(k > 0, s_sorted[jnp.clip(k, 0, h * w - 1)], -jnp.inf)
    occluded = obj & (s < cut)
    dropped = jax.random.uniform(k_drop, depth.shape) < noise.dropout
    ret = ret & ~occluded & ~dropped
    depth = jnp.where(ret, depth + noise.depth_std * jax.random.normal(k_noise, depth.shape), 0.0)
    obj = obj & ret
    z_lo = jnp.where(jnp.any(obj), jnp.min(jnp.where(obj, depth, jnp.inf)), 0.0)
    z_hi = jnp.where(jnp.any(obj), jnp.max(jnp.where(obj, depth, -jnp.inf)), 0.0)
    outlier = obj & (jax.random.uniform(k_pick, depth.shape) < noise.outliers)
    z_out = jax.random.uniform(k_val, depth.shape, minval=z_lo - noise.outlier_range,
                               maxval=z_hi + noise.outlier_range)
    depth = jnp.where(outlier, jnp.maximum(z_out, 1e-3), depth)
    return DepthImage(depth, obj)


def _triangles(mesh) -> np.ndarray:
    """(F, 3, 3) triangles of a trimesh.Trimesh or a (vertices (V, 3), faces (F, 3)) pair."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        verts, faces = (np.asarray(a) for a in mesh)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"a mesh needs vertices (V, 3) and faces (F >= 1, 3), got {verts.shape}, {faces.shape}")
    return verts[faces].astype(np.float32)


def _face_bucket(n: int) -> int:
    """Face counts are padded to a power of two (>= 256), so meshes of similar size share a compile."""
    return 1 << max(8, int(np.ceil(np.log2(max(n, 1)))))


@functools.lru_cache(maxsize=32)
def _render_fn(height: int, width: int):
    def fn(tri_obj, is_object, camera_from_object, intr, noise, rng):
        tri = se3.transform_points(camera_from_object, tri_obj.reshape(-1, 3)).reshape(-1, 3, 3)
        depth, face = cast_rays(tri, intr, height, width)
        mask = (face >= 0) & is_object[jnp.maximum(face, 0)]
        return apply_noise(DepthImage(depth, mask), noise, rng)
    return jax.jit(fn)


def render_depth(mesh, camera_from_object, intr: PinholeIntrinsics, height: int, width: int,
                 noise: DepthNoise | None = None, key: jax.Array | None = None,
                 occluders: Sequence = (), min_faces: int = 0) -> DepthImage:
    """A synthetic single-view depth image of ``mesh`` (object frame, metres) at the pose
    ``camera_from_object`` (4, 4), with :class:`DepthNoise` (default none) drawn from ``key``.

    ``occluders``: meshes given in the camera frame (trimesh or (vertices, faces)) that block
    the view, e.g. the demonstrating hand; their pixels are not in the mask.  The mask is the
    object's visible pixels.  Compiles once per image size and face-count bucket (a power of two
    >= ``min_faces``: give views of one scene the same ``min_faces`` to share one compile).
    """
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height} x {width}")
    pose = np.asarray(camera_from_object, np.float32)
    if pose.shape != (4, 4) or not bool(se3.is_rigid(jnp.asarray(pose), atol=1e-3)):
        raise ValueError("camera_from_object must be a rigid (4, 4) transform")
    tri = [_triangles(mesh)]
    labels = [np.ones(len(tri[0]), bool)]
    inv = np.asarray(se3.invert(jnp.asarray(pose)))  # occluders are in the camera frame: express in the object frame
    for occ in occluders:
        t = _triangles(occ)
        tri.append((t.reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]).reshape(-1, 3, 3).astype(np.float32))
        labels.append(np.zeros(len(t), bool))
    tri_all, is_obj = np.concatenate(tri), np.concatenate(labels)
    pad = _face_bucket(max(len(tri_all), int(min_faces))) - len(tri_all)  # degenerate triangles, never hit: fewer compiles
    tri_all = np.concatenate([tri_all, np.zeros((pad, 3, 3), np.float32)])
    is_obj = np.concatenate([is_obj, np.zeros(pad, bool)])
    noise = depth_noise() if noise is None else noise
    key = jax.random.PRNGKey(0) if key is None else key
    fn = _render_fn(int(height), int(width))
    return fn(jnp.asarray(tri_all), jnp.asarray(is_obj), jnp.asarray(pose), intr, noise, key)
