"""Segmenting an object point cloud into smooth convex parts at its concave creases (no labels).

A part cue that needs no part labels and no learned model: where two parts of an object meet
(a cap on a bottle, a handle on a mug, a blade in a scissors' handle) the surface folds
inwards, and a kNN graph of the cloud cut at those folds falls apart into the parts.

* Normals (:func:`estimate_normals`): PCA of each point's ``neighbours`` nearest points (the
  direction of least spread), oriented consistently by propagation along the minimum spanning
  tree of the kNN graph weighted by ``1 - |n_i . n_j|`` (Hoppe et al. 1992), starting outwards
  at the point farthest from the centroid.
* Concavity (:func:`edge_concavity`), the LCCP convexity test made continuous: for an edge
  from point i to its neighbour j with unit direction ``u = (x_i - x_j) / |x_i - x_j|``,
  ``(n_i - n_j) . u`` is positive where the surface bends outwards (convex), zero on a plane
  and negative where it folds inwards; across a concave crease whose two sides' normals differ
  by an angle phi it is about ``-2 sin(phi / 2)`` (dimensionless; -1.41 at a right angle).
* Segments (:func:`segment_cloud`): a point with an edge more concave than ``-crease`` is a
  crease point; the connected components of the graph of the other points are the segments,
  and crease points and components of fewer than ``min_size`` points join the segment of
  their nearest point in a larger one.  A convex solid (a box, a sphere) stays one segment.

Host-side NumPy and scipy (cKDTree, scipy.sparse.csgraph), run once per cloud, not traced.
Clouds are (N, 3) metres in any frame (the object frame in this package); a rigid motion of the
cloud gives the same segments (up to floating-point ties among neighbours).  Crease points are
given back to the segments, so every point has one.  The grouping is only as fine as the cloud:
a step lower than the point spacing (a 0.4 mm screen on a phone; about 7 mm spacing at 1024
points) is invisible, parts that meet without a fold (a flush knife handle) stay one segment, and
a crease only a few points long (round a 1 cm handle's foot) can leak, joining the two parts.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from hgd_jax.validation import check_cloud


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    """neighbours: kNN graph degree (also the PCA neighbourhood of the normals, plus the point
    itself); crease: concavity threshold (dimensionless, ``(n_i - n_j) . u < -crease`` marks a
    crease point; 0.05 is a fold of about 3 deg between neighbours); min_size: segments of fewer
    points join their neighbour.  The defaults are the best of neighbours 6 / 8 / 10, crease
    0.05 / 0.1 / 0.15 and min_size 5 / 10 / 20 for the pad test on the validation demonstrations
    (docs/tog.md, "Where compliance is lost")."""

    neighbours: int = 8
    crease: float = 0.05
    min_size: int = 5

    def __post_init__(self):
        if self.neighbours < 3:
            raise ValueError(f"neighbours must be >= 3, got {self.neighbours}")
        if not self.crease >= 0.0:
            raise ValueError(f"crease must be >= 0, got {self.crease}")
        if self.min_size < 1:
            raise ValueError(f"min_size must be >= 1, got {self.min_size}")


def default_config() -> SegmentConfig:
    """8 neighbours, crease 0.05, segments of at least 5 points."""
    return SegmentConfig()


def _points(points, neighbours: int) -> np.ndarray:
    check_cloud(points, "points")
    p = np.asarray(points, np.float64)
    if len(p) <= neighbours:
        raise ValueError(f"need more than {neighbours} points for {neighbours} neighbours, got {len(p)}")
    return p


def knn_graph(points: np.ndarray, neighbours: int) -> np.ndarray:
    """(N, neighbours) int: each point's nearest other points, nearest first."""
    _, idx = cKDTree(points).query(points, neighbours + 1)
    return idx[:, 1:]


def _edges(nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n, k = nbr.shape
    return np.repeat(np.arange(n), k), nbr.ravel()


def estimate_normals(points, neighbours: int = 8) -> np.ndarray:
    """(N, 3) unit normals of a cloud (N, 3) [m]: PCA over each point and its `neighbours`
    nearest points, oriented consistently along the kNN graph's minimum spanning tree and
    outwards at the point farthest from the centroid (per connected piece of the graph)."""
    p = _points(points, neighbours)
    nbr = knn_graph(p, neighbours)
    return _oriented_normals(p, nbr)


def _oriented_normals(p: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    n = len(p)
    hood = p[np.concatenate([np.arange(n)[:, None], nbr], 1)]  # (N, k + 1, 3)
    q = hood - hood.mean(1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    nrm = vec[:, :, 0]  # least spread
    i, j = _edges(nbr)
    weight = 1.0 - np.abs(np.sum(nrm[i] * nrm[j], -1)) + 1e-9  # > 0: csgraph drops zero weights
    graph = coo_matrix((weight, (i, j)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph.maximum(graph.T))
    tree = tree.maximum(tree.T)
    _, piece = connected_components(tree, directed=False)
    centre = p.mean(0)
    sign = np.zeros(n)
    for k in np.unique(piece):
        members = np.flatnonzero(piece == k)
        root = members[np.argmax(np.linalg.norm(p[members] - centre, axis=-1))]
        order, pred = breadth_first_order(tree, root, directed=False)
        sign[root] = 1.0 if nrm[root] @ (p[root] - centre) >= 0 else -1.0
        for v in order[1:]:  # parents come first in breadth-first order
            u = pred[v]
            sign[v] = sign[u] * (1.0 if nrm[v] @ nrm[u] >= 0 else -1.0)
    return nrm * sign[:, None]


def edge_concavity(points, normals, nbr: np.ndarray) -> np.ndarray:
    """(N, k) dimensionless ``(n_i - n_j) . u_ij`` for each point i and its neighbours j = nbr
    (N, k), u_ij the unit direction from j to i: > 0 convex, < 0 concave (module doc)."""
    p, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    i, j = _edges(nbr)
    d = p[i] - p[j]
    u = d / (np.linalg.norm(d, axis=-1, keepdims=True) + 1e-12)
    return np.sum((nrm[i] - nrm[j]) * u, -1).reshape(nbr.shape)


def segment_cloud(points, config: SegmentConfig | None = None) -> np.ndarray:
    """(N,) int segment of each point of a cloud (N, 3) [m], numbered 0..S-1 (module doc)."""
    cfg = default_config() if config is None else config
    p = _points(points, cfg.neighbours)
    n = len(p)
    nbr = knn_graph(p, cfg.neighbours)
    conc = edge_concavity(p, _oriented_normals(p, nbr), nbr)
    smooth = conc.min(1) >= -cfg.crease  # (N,) no concave edge: inside a part
    i, j = _edges(nbr)
    keep = smooth[i] & smooth[j]
    graph = coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    size = np.bincount(comp[smooth], minlength=comp.max() + 1)
    core = smooth & (size[comp] >= cfg.min_size)
    if not core.any():
        return np.zeros(n, np.int64)
    comp = comp.copy()
    _, nearest = cKDTree(p[core]).query(p[~core])
    comp[~core] = comp[core][nearest]
    return np.unique(comp, return_inverse=True)[1].astype(np.int64)


def segment_at(segments: np.ndarray, points, point) -> int:
    """The segment of the cloud point nearest `point` (3,) [m] (e.g. P_region)."""
    p = np.asarray(points, np.float64)
    return int(segments[np.argmin(np.linalg.norm(p - np.asarray(point, np.float64), axis=-1))])


def majority_segment(segments: np.ndarray, mask) -> int:
    """The segment holding most of the points marked by `mask` (N,) bool (e.g. the hand's
    contacts); ties go to the lower segment number.  Raises ValueError on an empty mask."""
    m = np.asarray(mask, bool)
    if m.shape != segments.shape:
        raise ValueError(f"mask must have shape {segments.shape}, got {m.shape}")
    if not m.any():
        raise ValueError("mask marks no points")
    return int(np.argmax(np.bincount(segments[m])))
