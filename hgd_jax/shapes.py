"""Shared description of rigid objects as a set of collision primitives with part labels.

This is the contract between the object library (procedural objects, user meshes) and
the simulator: an object is a tuple of :class:`Primitive` in the object frame (metres).
Only primitive kinds whose pairs with the Franka hand's boxes MuJoCo MJX supports are
allowed: box, sphere, capsule and convex (a convex hull given by its vertices).
"""
from __future__ import annotations

import dataclasses

import numpy as np

PRIMITIVE_KINDS = ("box", "sphere", "capsule", "convex")


@dataclasses.dataclass(frozen=True)
class Primitive:
    """One collision shape of an object, in the object frame.

    kind:  'box' | 'sphere' | 'capsule' | 'convex'.
    size:  MuJoCo size semantics, metres - box: half extents (3,); sphere: (radius,);
           capsule: (radius, half length of the segment along local z); convex: ().
    pos:   (3,) centre in the object frame, metres.
    quat:  (4,) orientation wxyz in the object frame.
    vertices: (V, 3) hull vertices in the primitive's local frame, metres ('convex' only).
    part:  part label used by task regions ('handle', 'body', 'blade', ...).
    """

    kind: str
    size: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    vertices: np.ndarray | None = dataclasses.field(default=None, compare=False)
    part: str = "body"

    def __post_init__(self):
        if self.kind not in PRIMITIVE_KINDS:
            raise ValueError(f"Primitive.kind must be one of {PRIMITIVE_KINDS}, got {self.kind!r}")
        need = {"box": 3, "sphere": 1, "capsule": 2, "convex": 0}[self.kind]
        if len(self.size) != need:
            raise ValueError(f"{self.kind} needs {need} size values, got {self.size!r}")
        if any((not np.isfinite(s)) or s <= 0 for s in self.size):
            raise ValueError(f"Primitive sizes must be finite and > 0, got {self.size!r}")
        if self.kind == "convex":
            v = None if self.vertices is None else np.asarray(self.vertices, float)
            if v is None or v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4 or not np.all(np.isfinite(v)):
                raise ValueError("convex primitives need finite vertices of shape (V >= 4, 3)")


@dataclasses.dataclass(frozen=True)
class CompoundObject:
    """A rigid object: primitives in the object frame plus metadata.

    name: unique instance name; category: e.g. 'mug'; density in kg/m^3 (ACRONYM: 150);
    friction: sliding friction coefficient (ACRONYM: 1.0).
    """

    name: str
    category: str
    primitives: tuple[Primitive, ...]
    density: float = 150.0
    friction: float = 1.0

    def __post_init__(self):
        if len(self.primitives) == 0:
            raise ValueError("a CompoundObject needs at least one primitive")

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(sorted({p.part for p in self.primitives}))
