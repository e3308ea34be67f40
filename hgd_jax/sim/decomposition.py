"""Convex decomposition of a triangle mesh into a few small hulls (CoACD), for the simulator.

:func:`decompose` runs CoACD (collision-aware approximate convex decomposition, Wei et al.
2022; the ``coacd`` package) on a mesh in the object frame (metres) and returns the hulls'
vertex arrays, capped for MJX: at most ``max_hulls`` hulls (CoACD cuts until every part is
within the concavity threshold; :func:`merge_hulls` then joins, while more than ``max_hulls``
remain, the pair whose joint hull adds the least empty volume), each with at most ``max_vertices`` vertices (farthest-point
sampling of the hull's vertices, :func:`hgd_jax.sim.objects.simplify_hull`; the reduced hull
lies inside the full one, so holes stay open).  Hulls with fewer than 4 vertices or
(near-)zero volume are dropped.

Meshes that are not watertight (open shells, holes, duplicated or flipped faces) go through
CoACD's preprocessing (``preprocess="auto"``: a voxel remesh of the input into a manifold
before cutting, ``preprocess_resolution`` voxels along the longest side), so an open tube
becomes a thin-walled solid about one voxel thick (an open cylinder, radius 2 cm: 16 hulls,
about 2 minutes on the 2-core CPU); a watertight mesh (trimesh's ``is_watertight``) is cut as
it is, since the remesh inflates the surface by about half a voxel (0.6 mm on a 12 cm part).
A watertight mesh with inward normals (negative volume) is flipped first.  A mesh of several
bodies (connected components, e.g. a handle and its mounting posts that overlap) is cut
body by body and the parts of all bodies are then capped together: CoACD on the whole of
such a mesh can cut for hours (metaworld's door handle: over 40 minutes, against 0.1 s
body by body).

Determinism: CoACD is seeded with ``config.seed`` and the result depends only on the
mesh and the config.  With ``cache_dir`` the hulls are stored as ``<sha256>.npz`` (written
atomically) keyed by the sha256 of the vertices (float64), faces (int64), the config and
:data:`DECOMPOSITION_VERSION`; a second call with the same mesh and config reads the file.

Two settings: :func:`default_config` (<= 16 hulls of <= 32 vertices, what MJX checks) and
:func:`reference_config` (threshold 0.02, up to 64 hulls, up to 256 vertices each: the fine
decomposition that only plain MuJoCo runs, the reference of :mod:`hgd_jax.sim.fidelity`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os

import numpy as np

DECOMPOSITION_VERSION = "4"
PREPROCESS_MODES = ("auto", "on", "off")


@dataclasses.dataclass(frozen=True)
class DecompositionConfig:
    """Settings of :func:`decompose`.

    max_hulls: largest number of hulls (1: the mesh's own convex hull, no CoACD run).
    max_vertices: largest number of vertices per hull (>= 4); None keeps CoACD's hulls whole.
    threshold: CoACD's concavity threshold, a fraction of the mesh's bounding-box diagonal
      (lower: more, tighter parts; CoACD cuts until every part is within it, then
      :func:`merge_hulls` caps the count at ``max_hulls``).
    seed: CoACD's random seed (the tree search and surface sampling).
    preprocess: 'auto' remeshes (CoACD's preprocessing) only meshes that are not watertight,
      'on' always, 'off' never; preprocess_resolution: its voxel resolution along the longest side.
    resolution: surface samples per part for the concavity measure.
    mcts_iterations, mcts_nodes, mcts_max_depth: CoACD's tree search over cutting planes
      (60 / 10 / 3: fewer iterations and nodes than CoACD's own 150 / 20, about half the
      time for hulls of the same fit on the tori and mugs tried).
    min_volume_fraction: hulls with less than this fraction of the mesh's convex-hull volume
      are dropped as degenerate (slivers); an absolute floor of 1e-12 m^3 always applies.
    """

    max_hulls: int = 16
    max_vertices: int | None = 32
    threshold: float = 0.05
    seed: int = 0
    preprocess: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_iterations: int = 60
    mcts_nodes: int = 10
    mcts_max_depth: int = 3
    min_volume_fraction: float = 1e-5

    def __post_init__(self):
        if not (isinstance(self.max_hulls, (int, np.integer)) and self.max_hulls >= 1):
            raise ValueError(f"max_hulls must be an int >= 1, got {self.max_hulls!r}")
        if self.max_vertices is not None and not (isinstance(self.max_vertices, (int, np.integer))
                                                  and self.max_vertices >= 4):
            raise ValueError(f"max_vertices must be None or an int >= 4, got {self.max_vertices!r}")
        if not (np.isfinite(self.threshold) and 0.0 < self.threshold < 1.0):
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        if self.preprocess not in PREPROCESS_MODES:
            raise ValueError(f"preprocess must be one of {PREPROCESS_MODES}, got {self.preprocess!r}")
        for name in ("preprocess_resolution", "resolution", "mcts_iterations", "mcts_nodes", "mcts_max_depth"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (np.isfinite(self.min_volume_fraction) and 0.0 <= self.min_volume_fraction < 1.0):
            raise ValueError(f"min_volume_fraction must be in [0, 1), got {self.min_volume_fraction}")


def default_config(**overrides) -> DecompositionConfig:
    """The MJX-sized decomposition: <= 16 hulls of <= 32 vertices, threshold 0.05."""
    return DecompositionConfig(**overrides)


def reference_config(**overrides) -> DecompositionConfig:
    """The fine reference decomposition for plain MuJoCo: threshold 0.02, <= 64 hulls of
    <= 256 vertices (plain MuJoCo only; too large for MJX's padded layouts)."""
    return DecompositionConfig(**{**dict(max_hulls=64, max_vertices=256, threshold=0.02), **overrides})


def validate_mesh(mesh):
    """The mesh's (vertices (V, 3) float64, faces (F, 3) int64) or ValueError: a
    trimesh.Trimesh with >= 4 finite vertices, faces indexing them, and a convex hull of
    non-zero volume."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise ValueError(f"mesh needs >= 4 vertices (V, 3), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("mesh has non-finite vertices")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"mesh needs triangle faces (F, 3), got shape {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("mesh faces index missing vertices")
    if _hull_volume(v) <= 1e-15:
        raise ValueError("mesh has zero volume (its vertices are flat or collinear)")
    return np.ascontiguousarray(v), np.ascontiguousarray(f)


def _hull_volume(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return 0.0


def cache_key(vertices: np.ndarray, faces: np.ndarray, config: DecompositionConfig) -> str:
    """sha256 (hex) of the mesh content, the config and :data:`DECOMPOSITION_VERSION`."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update(json.dumps(dataclasses.asdict(config), sort_keys=True).encode())
    h.update(DECOMPOSITION_VERSION.encode())
    return h.hexdigest()


def _read_cache(path: str) -> list[np.ndarray] | None:
    try:
        with np.load(path) as z:
            v, counts = np.asarray(z["vertices"], np.float64), np.asarray(z["counts"], np.int64)
    except (OSError, KeyError, ValueError):
        return None
    if counts.sum() != len(v):
        return None
    return list(np.split(v, np.cumsum(counts)[:-1]))


def _write_cache(path: str, hulls: list[np.ndarray]) -> None:
    from hgd_jax.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, vertices=np.concatenate(hulls), counts=np.array([len(h) for h in hulls], np.int64))
    atomic_write_bytes(path, buf.getvalue())


def _coacd_parts(v: np.ndarray, f: np.ndarray, cfg: DecompositionConfig, watertight: bool) -> list[np.ndarray]:
    import coacd

    coacd.set_log_level("error")
    mode = cfg.preprocess if cfg.preprocess != "auto" else ("off" if watertight else "on")
    parts = coacd.run_coacd(coacd.Mesh(v, f.astype(np.int32)), threshold=float(cfg.threshold),
                            max_convex_hull=-1, preprocess_mode=mode,
                            preprocess_resolution=int(cfg.preprocess_resolution), resolution=int(cfg.resolution),
                            mcts_nodes=int(cfg.mcts_nodes), mcts_iterations=int(cfg.mcts_iterations),
                            mcts_max_depth=int(cfg.mcts_max_depth), merge=True, decimate=False,
                            seed=int(cfg.seed))
    return [np.asarray(p[0], np.float64) for p in parts]


def merge_hulls(parts, max_hulls: int) -> list[np.ndarray]:
    """Join convex parts (vertex arrays (V_i, 3)) until at most ``max_hulls`` remain.

    Each step joins the pair whose joint convex hull adds the least volume beyond the two
    parts' own hull volumes (the empty space a join fills: for a cup, joining two wall
    pieces across the opening costs more than joining neighbours along the rim).  Returns
    hull vertex arrays in the order the surviving parts were made (deterministic).
    """
    from scipy.spatial import ConvexHull

    hulls = [np.asarray(p, np.float64) for p in parts]
    vols = [_hull_volume(h) for h in hulls]
    alive = list(range(len(hulls)))
    if len(alive) <= max_hulls:
        return hulls

    def cost(i, j):
        return _hull_volume(np.concatenate([hulls[i], hulls[j]])) - vols[i] - vols[j]

    costs = {(i, j): cost(i, j) for a, i in enumerate(alive) for j in alive[a + 1:]}
    while len(alive) > max_hulls:
        i, j = min(costs, key=lambda k: (costs[k], k))
        joint = np.concatenate([hulls[i], hulls[j]])
        hulls.append(joint[ConvexHull(joint).vertices])
        vols.append(_hull_volume(hulls[-1]))
        new = len(hulls) - 1
        alive = [k for k in alive if k not in (i, j)]
        costs = {k: c for k, c in costs.items() if i not in k and j not in k}
        costs.update({(k, new): cost(k, new) for k in alive})
        alive.append(new)
    return [hulls[k] for k in alive]


def _oriented(mesh):
    """The mesh, flipped if it is watertight with inward normals (negative volume)."""
    if mesh.is_watertight and mesh.volume < 0:
        mesh = mesh.copy()
        mesh.invert()
    return mesh


def decompose(mesh, config: DecompositionConfig | None = None, cache_dir=None) -> list[np.ndarray]:
    """Convex hulls approximating ``mesh`` (trimesh.Trimesh, object frame, metres).

    Returns a list of <= ``config.max_hulls`` vertex arrays (V_i, 3) float64, each the
    vertices of one convex hull (V_i <= ``config.max_vertices``), in the mesh's frame.
    ``cache_dir``: a folder for ``<sha256>.npz`` results (see the module docstring).
    Raises ValueError for meshes without >= 4 finite vertices, with bad faces or zero
    volume, and when no non-degenerate hull remains.
    """
    from scipy.spatial import QhullError

    from hgd_jax.sim.objects import simplify_hull

    cfg = config or default_config()
    v, f = validate_mesh(mesh)
    path = None
    if cache_dir is not None:
        path = os.path.join(os.fspath(cache_dir), cache_key(v, f, cfg) + ".npz")
        if os.path.isfile(path):
            cached = _read_cache(path)
            if cached is not None:
                return cached
    if cfg.max_hulls == 1:
        parts = [v]
    else:
        bodies = mesh.split(only_watertight=False)
        parts = []
        for body in (bodies if len(bodies) > 1 else [mesh]):
            b = _oriented(body)
            parts += [p for p in _coacd_parts(np.asarray(b.vertices, np.float64), np.asarray(b.faces, np.int64), cfg,
                                              bool(b.is_watertight))
                      if len(p) >= 4 and np.all(np.isfinite(p)) and _hull_volume(p) > 0.0]
        parts = merge_hulls(parts, cfg.max_hulls)
    min_volume = max(1e-12, cfg.min_volume_fraction * _hull_volume(v))
    hulls = []
    for p in parts:
        if len(p) < 4 or not np.all(np.isfinite(p)):
            continue
        try:
            hv = simplify_hull(p, cfg.max_vertices if cfg.max_vertices is not None else len(p))
        except (QhullError, ValueError):  # flat part: degenerate, dropped
            continue
        if len(hv) >= 4 and _hull_volume(hv) >= min_volume:
            hulls.append(np.ascontiguousarray(hv, np.float64))
    if not hulls:
        raise ValueError("decompose: no non-degenerate convex hull found")
    if path is not None:
        _write_cache(path, hulls)
    return hulls
