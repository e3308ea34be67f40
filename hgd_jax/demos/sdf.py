"""Differentiable signed distance of a :class:`~hgd_jax.shapes.CompoundObject` in JAX.

The numpy :class:`hgd_jax.objects.ObjectSDF` is exact but not differentiable by JAX; the
demonstration generator closes the fingers with ``jax.grad`` on a contact/penetration
objective and needs the same distance as a JAX function.  An object is packed into fixed
size arrays (:class:`PackedObject`, primitives and hull planes padded) so one jitted
function serves every object of the same padded sizes.

Frames and units: object frame, metres.  Signed distance is negative inside.  The union
of primitives is the minimum over primitives (as in ``ObjectSDF``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax.objects.geometry import ObjectSDF, quat_to_matrix
from hgd_jax.shapes import CompoundObject

KIND_CODES = {"box": 0, "sphere": 1, "capsule": 2, "convex": 3}
_FAR = 10.0  # m: padded primitives are spheres this far away


class PackedObject(NamedTuple):
    """kind (P,) int32 (KIND_CODES); pos (P, 3) m; rot (P, 3, 3) local -> object frame;
    size (P, 3) m (box half extents; sphere (r, 0, 0); capsule (r, half length, 0));
    planes (P, F, 4) hull planes n.x + d <= 0 inside (local frame, |n| = 1; padding rows
    (0, 0, 0, -1)); part (P,) int32 index into the object's part names (-1 for padding)."""

    kind: jax.Array
    pos: jax.Array
    rot: jax.Array
    size: jax.Array
    planes: jax.Array
    part: jax.Array


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)


def pack_object(obj: CompoundObject, max_primitives: int | None = None, max_planes: int | None = None
                ) -> PackedObject:
    """Pack an object into padded float32 arrays.  Sizes default to the object's own counts
    rounded up to multiples of 8 (primitives) and 32 (distinct planes), so most objects share a
    compiled shape."""
    ref = ObjectSDF(obj)
    n_prim = len(obj.primitives)
    # scipy's hull facets are triangles: coplanar ones repeat the same plane; keep each once
    uniq = [None if pl is None else np.unique(np.round(pl, 7), axis=0) for pl in ref.planes]
    n_planes = max([0 if p is None else len(p) for p in uniq] + [1])
    P = _round_up(n_prim, 8) if max_primitives is None else int(max_primitives)
    F = _round_up(n_planes, 32) if max_planes is None else int(max_planes)
    if P < n_prim or F < n_planes:
        raise ValueError(f"object needs {n_prim} primitives / {n_planes} planes, got room for {P} / {F}")
    kind = np.full(P, KIND_CODES["sphere"], np.int32)
    pos = np.tile(np.array([_FAR, _FAR, _FAR]), (P, 1))
    rot = np.tile(np.eye(3), (P, 1, 1))
    size = np.zeros((P, 3))
    size[:, 0] = 1e-3
    planes = np.tile(np.array([0.0, 0.0, 0.0, -1.0]), (P, F, 1))
    part = np.full(P, -1, np.int32)
    for i, p in enumerate(obj.primitives):
        kind[i] = KIND_CODES[p.kind]
        pos[i] = p.pos
        rot[i] = quat_to_matrix(p.quat)
        size[i, :len(p.size)] = p.size
        if uniq[i] is not None:
            planes[i, :len(uniq[i])] = uniq[i]
        part[i] = ref.part_of_primitive[i]
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return PackedObject(jnp.asarray(kind), f32(pos), f32(rot), f32(size), f32(planes), jnp.asarray(part))


def _safe_norm(x, axis=-1):
    return jnp.sqrt(jnp.sum(x * x, axis) + 1e-14)


def per_primitive(obj: PackedObject, x: jax.Array) -> jax.Array:
    """Signed distances (N, P) [m] of points x (N, 3) (object frame) to every primitive."""
    q = jnp.einsum("npi,pij->npj", x[:, None, :] - obj.pos[None], obj.rot)  # local coords (N, P, 3)
    s = obj.size[None]  # (1, P, 3)
    d = jnp.abs(q) - s
    box = _safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d, -1), 0.0)
    sphere = _safe_norm(q) - s[..., 0]
    z = jnp.clip(q[..., 2], -s[..., 1], s[..., 1])
    capsule = _safe_norm(q - jnp.stack([0 * z, 0 * z, z], -1)) - s[..., 0]
    convex = jnp.max(jnp.einsum("npj,pfj->npf", q, obj.planes[..., :3]) + obj.planes[None, ..., 3], -1)
    k = obj.kind[None]
    return jnp.where(k == 0, box, jnp.where(k == 1, sphere, jnp.where(k == 2, capsule, convex)))


def sdf(obj: PackedObject, x: jax.Array) -> jax.Array:
    """Signed distance (N,) [m] of points x (N, 3) to the object (negative inside)."""
    return jnp.min(per_primitive(obj, x), -1)


def nearest_part(obj: PackedObject, x: jax.Array) -> jax.Array:
    """Part index (N,) of the primitive nearest to (or deepest around) each point x (N, 3)."""
    return obj.part[jnp.argmin(per_primitive(obj, x), -1)]


@jax.jit
def sdf_jit(obj: PackedObject, x: jax.Array) -> jax.Array:
    return sdf(obj, x)
