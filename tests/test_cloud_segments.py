"""Cloud segments at concave creases (hgd_jax.objects.cloud_segments) and the target_ceiling roll
rule that uses them."""
import numpy as np
import pytest
import trimesh

from hgd_jax.objects import cloud_segments as cs

N = 1024  # the benchmark's cloud size: about 6 mm spacing on these shapes


def surface(mesh, n, seed):
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0])


def post_on_slab(seed):
    """A 10 x 10 x 2 cm slab with a 1.5 cm radius, 6 cm tall post on its top face: a closed
    concave crease round the post's foot.  (points (N, 3) m, part (N,) 0 slab / 1 post)."""
    slab = trimesh.creation.box(extents=(0.10, 0.10, 0.02))  # z in [-0.01, 0.01]
    post = trimesh.creation.cylinder(radius=0.015, height=0.06, sections=32)
    post.apply_translation((0.0, 0.0, 0.04))  # z in [0.01, 0.07]
    a, b = surface(slab, 2 * N, seed), surface(post, 2 * N, seed + 1)
    a = a[~((np.hypot(a[:, 0], a[:, 1]) < 0.015) & (a[:, 2] > 0.0099))]  # slab top under the post
    b = b[b[:, 2] > 0.0101]  # the post's foot inside the slab
    pts, part = np.concatenate([a, b]), np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    keep = np.random.default_rng(seed).choice(len(pts), N, replace=False)
    return pts[keep], part[keep]


def hammer(seed):
    """A 4 x 10 x 2 cm head box across the end of a 1.5 cm radius, 12 cm handle cylinder."""
    head = trimesh.creation.box(extents=(0.04, 0.10, 0.02))
    handle = trimesh.creation.cylinder(radius=0.015, height=0.12, sections=24)
    handle.apply_translation((0.0, 0.0, -0.07))  # z in [-0.13, -0.01]
    a, b = surface(head, 2 * N, seed), surface(handle, 2 * N, seed + 1)
    a = a[~((np.hypot(a[:, 0], a[:, 1]) < 0.015) & (a[:, 2] < -0.0099))]
    b = b[b[:, 2] < -0.0101]
    pts, part = np.concatenate([a, b]), np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    keep = np.random.default_rng(seed).choice(len(pts), N, replace=False)
    return pts[keep], part[keep]


def agreement(seg, part):
    """Share of points whose segment is their part's, for the best matching of 2 segments."""
    return max(np.mean(seg == part), np.mean(seg == 1 - part))


def purity(seg, part):
    """Share of points in the majority part of their segment."""
    return sum(np.bincount(part[seg == s]).max() for s in np.unique(seg)) / len(seg)


def main_segment(seg, part, p):
    return np.bincount(seg[part == p]).argmax()


@pytest.mark.parametrize("shape", [post_on_slab, hammer])
@pytest.mark.parametrize("seed", [0, 1, 3])
def test_two_parts_split_at_the_concave_crease(shape, seed):
    pts, part = shape(seed)
    seg = cs.segment_cloud(pts)
    assert seg.shape == (N,) and 1 <= seg.max() <= 2  # a sliver of a face may come apart
    assert main_segment(seg, part, 0) != main_segment(seg, part, 1)
    assert purity(seg, part) > 0.95  # no segment straddles the crease


@pytest.mark.parametrize("mesh", [trimesh.creation.box(extents=(0.08, 0.05, 0.03)),
                                  trimesh.creation.icosphere(subdivisions=3, radius=0.04),
                                  trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)],
                         ids=["box", "sphere", "cylinder"])
def test_a_convex_solid_stays_one_segment(mesh):
    seg = cs.segment_cloud(surface(mesh, N, 3))
    assert np.all(seg == 0)


def test_segments_do_not_depend_on_the_frame():
    pts, _ = post_on_slab(2)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(5).random(3))[:3, :3]
    moved = pts @ rot.T + np.array([0.3, -0.2, 0.1])
    a, b = cs.segment_cloud(pts), cs.segment_cloud(moved)
    assert a.max() == b.max() == 1
    assert agreement(b, a) > 0.99


def test_normals_point_out_of_a_sphere_and_concavity_signs_a_crease():
    pts = surface(trimesh.creation.icosphere(subdivisions=4, radius=0.05), N, 4)
    nrm = cs.estimate_normals(pts)
    assert np.allclose(np.linalg.norm(nrm, axis=-1), 1.0)
    assert np.min(np.sum(nrm * pts / np.linalg.norm(pts, axis=-1, keepdims=True), -1)) > 0.95
    nbr = cs.knn_graph(pts, 8)
    assert np.all(cs.edge_concavity(pts, nrm, nbr) > -0.05)  # a sphere is convex everywhere
    # two faces of a concave right-angle fold: i on the floor (normal +z), j on the wall (normal +x)
    p = np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.01]])
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    conc = cs.edge_concavity(p, n, np.array([[1], [0]]))
    assert np.allclose(conc, -np.sqrt(2.0))


def test_segment_lookups():
    seg = np.array([0, 0, 1, 1, 1, 2])
    pts = np.arange(18, dtype=float).reshape(6, 3) * 0.01
    assert cs.segment_at(seg, pts, pts[3] + 0.001) == 1
    assert cs.majority_segment(seg, np.array([1, 1, 1, 0, 0, 1], bool)) == 0
    with pytest.raises(ValueError, match="no points"):
        cs.majority_segment(seg, np.zeros(6, bool))


def test_bad_input_is_refused():
    pts, _ = post_on_slab(0)
    with pytest.raises(ValueError, match="shape"):
        cs.segment_cloud(pts[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        cs.segment_cloud(np.where(np.arange(N)[:, None] == 7, np.nan, pts))
    with pytest.raises(ValueError, match="neighbours"):
        cs.SegmentConfig(neighbours=2)
    with pytest.raises(ValueError, match="neighbours"):
        cs.segment_cloud(pts[:20], cs.SegmentConfig(neighbours=24))


def test_in_segment_roll_prefers_rolls_with_both_pads_in_the_segment():
    from experiments.target_ceiling import in_segment_roll
    rng = np.random.default_rng(0)
    segs = rng.integers(0, 3, 50)
    for _ in range(20):
        first = rng.integers(0, 50, (12, 2))
        hit = rng.random((12, 2)) > 0.1
        to_p, pen = rng.random(12) * 0.05, rng.random(12) * 0.01
        k = in_segment_roll(first, hit, segs, 1, to_p, pen)
        inside = hit.all(-1) & (segs[first] == 1).all(-1)
        pool = np.flatnonzero(inside) if inside.any() else np.arange(12)
        assert k == pool[np.argmin((to_p + pen)[pool])]
