"""Point clouds: full surface samples and single-view partial clouds, with normals and part labels."""
import numpy as np
import pytest
import trimesh

from hgd_jax.objects import ObjectSDF, make_object, to_trimesh
from hgd_jax.objects.pointcloud import random_camera, sample_mesh_surface, sample_partial, sample_surface, visible
from hgd_jax.shapes import CompoundObject, Primitive


def point_triangle_distance(p, tri):
    """Brute-force distance (N,) from points (N, 3) to the nearest of triangles (F, 3, 3)."""
    best = np.full(len(p), np.inf)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-15)
    for i in range(len(p)):
        x = p[i]
        # projection onto the plane, inside test by barycentric signs; else nearest edge point
        d_plane = np.einsum("fj,fj->f", x - a, n)
        proj = x - d_plane[:, None] * n
        inside = np.ones(len(tri), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("fj,fj->f", np.cross(v - u, proj - u), n) >= -1e-12
        d = np.where(inside, np.abs(d_plane), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            e = v - u
            t = np.clip(np.einsum("fj,fj->f", x - u, e) / np.maximum(np.einsum("fj,fj->f", e, e), 1e-18), 0, 1)
            d = np.minimum(d, np.linalg.norm(x - (u + t[:, None] * e), axis=-1))
        best[i] = d.min()
    return best


def segment_hits(origins, targets, tri, t0=1e-4):
    """(N,) bool: segment origin->target crosses a triangle (Moller-Trumbore), ignoring t < t0 metres."""
    hits = np.zeros(len(origins), bool)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for i, (o, tg) in enumerate(zip(origins, targets)):
        L = np.linalg.norm(tg - o)
        d = (tg - o) / L
        pv = np.cross(d, e2)
        det = np.einsum("fj,fj->f", e1, pv)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = o - a
        u = np.einsum("fj,fj->f", s, pv) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("fj,fj->f", e2, q) * inv
        hits[i] = np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t0) & (t < L))
    return hits


CATS = ["mug", "bowl", "teapot", "scissors", "knife", "power_drill", "banana"]


@pytest.mark.parametrize("cat", CATS)
def test_surface_samples_lie_on_the_surface_with_right_labels_and_normals(cat):
    obj = make_object(cat, 3)
    pc = sample_surface(obj, 1024, seed=0)
    assert pc.points.shape == (1024, 3) and pc.points.dtype == np.float32
    assert pc.normals.shape == (1024, 3) and pc.parts.shape == (1024,)
    assert pc.part_names == obj.parts
    sdf = ObjectSDF(obj)
    x = pc.points.astype(float)
    np.testing.assert_allclose(sdf(x), 0.0, atol=1e-6)  # on the outer surface, inside no primitive
    per = sdf.per_primitive(x)
    for k, name in enumerate(obj.parts):
        cols = [i for i, p in enumerate(obj.primitives) if p.part == name]
        if (pc.parts == k).any():
            assert np.abs(per[pc.parts == k][:, cols]).min(-1).max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(pc.normals, axis=-1), 1.0, atol=1e-5)
    cos = np.einsum("ij,ij->i", pc.normals, sdf.normal(x))
    assert np.mean(cos > 0.99) > 0.97  # outward normals (edges excepted)
    # and on the trimesh of the object, within the tessellation error of round primitives
    mesh = to_trimesh(obj)
    d = point_triangle_distance(x[:60], np.asarray(mesh.triangles))
    assert d.max() < 1.5e-3


def test_surface_sampling_is_area_uniform_and_deterministic():
    # two separate boxes whose exposed areas are 1 : 4
    a = Primitive("box", (0.01, 0.01, 0.01), (-0.05, 0, 0), part="a")
    b = Primitive("box", (0.02, 0.02, 0.02), (0.05, 0, 0), part="b")
    obj = CompoundObject("two", "test", (a, b))
    pc = sample_surface(obj, 4000, seed=1)
    frac_a = np.mean(np.array(pc.labels) == "a")
    assert abs(frac_a - 0.2) < 0.03
    again = sample_surface(obj, 4000, seed=1)
    np.testing.assert_array_equal(pc.points, again.points)
    assert not np.array_equal(pc.points, sample_surface(obj, 4000, seed=2).points)


def test_hidden_faces_between_touching_primitives_are_not_sampled():
    # a small box sitting on a big one: the contact patch is inside the union
    big = Primitive("box", (0.03, 0.03, 0.01), (0, 0, 0), part="body")
    lid = Primitive("box", (0.01, 0.01, 0.005), (0, 0, 0.015), part="lid")
    pc = sample_surface(CompoundObject("stack", "test", (big, lid)), 3000, seed=0)
    on_contact_plane = np.abs(pc.points[:, 2] - 0.01) < 1e-6
    inside_patch = on_contact_plane & (np.abs(pc.points[:, 0]) < 0.0099) & (np.abs(pc.points[:, 1]) < 0.0099)
    assert not inside_patch.any()
    assert on_contact_plane.sum() > 50  # the big box's top around the lid is sampled


@pytest.mark.parametrize("cat,tol", [("hammer", 0.0), ("stapler", 0.0), ("phone", 0.0), ("mug", 0.01),
                                     ("teapot", 0.01)])
def test_partial_cloud_contains_only_points_visible_from_the_camera(cat, tol):
    obj = make_object(cat, 1)
    cam = np.array([0.25, -0.35, 0.3])
    pc = sample_partial(obj, 256, camera=cam, seed=0)
    assert pc.points.shape == (256, 3)
    np.testing.assert_allclose(pc.camera, cam, rtol=1e-6)
    x = pc.points.astype(float)
    np.testing.assert_allclose(ObjectSDF(obj)(x), 0.0, atol=1e-6)
    assert np.all(np.einsum("ij,ij->i", pc.normals, cam - x) > 0)  # facing the camera
    tri = np.asarray(to_trimesh(obj).triangles)
    uniq = np.unique(x, axis=0)[:120]
    hits = segment_hits(uniq + 1e-5 * (cam - uniq), np.tile(cam, (len(uniq), 1)), tri, t0=1e-3)
    assert hits.mean() <= tol


@pytest.mark.parametrize("cat", ["mug", "power_drill"])
def test_visibility_agrees_with_an_independent_ray_test(cat):
    obj = make_object(cat, 4)
    cam = np.array([-0.3, 0.2, 0.25])
    full = sample_surface(obj, 300, seed=5)
    x = full.points.astype(float)
    vis = visible(ObjectSDF(obj), x, full.normals, cam)
    assert 0.15 < vis.mean() < 0.85  # a real partial view
    front = np.einsum("ij,ij->i", full.normals, cam - x) > 0.05 * np.linalg.norm(cam - x, axis=-1)
    tri = np.asarray(to_trimesh(obj).triangles)
    hit = segment_hits(x[front] + 1e-5 * (cam - x[front]), np.tile(cam, (front.sum(), 1)), tri, t0=1e-3)
    assert np.mean(vis[front] == ~hit) > 0.97


def test_bad_inputs():
    obj = make_object("mug", 0)
    with pytest.raises(ValueError):
        sample_surface(obj, 0)
    with pytest.raises(ValueError, match="outside"):
        sample_partial(obj, 10, camera=np.zeros(3))
    with pytest.raises(ValueError, match="empty"):
        sample_mesh_surface(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)), 10)


def test_mesh_surface_samples():
    m = trimesh.creation.box(extents=[0.04, 0.06, 0.1])
    pc = sample_mesh_surface(m, 500, seed=0)
    on_face = np.isclose(np.abs(pc.points), [0.02, 0.03, 0.05], atol=1e-7).any(-1)
    assert on_face.all() and pc.part_names == ("body",) and (pc.parts == 0).all()


@pytest.mark.parametrize("cat, seed", [("mug", 1), ("power_drill", 2), ("scissors", 3), ("fryingpan", 0)])
def test_stopping_rays_at_the_bounds_changes_nothing(cat, seed):
    # the same visibility as tracing every ray all the way to the camera (an SDF without bounds)
    obj = make_object(cat, seed)
    sdf = ObjectSDF(obj)
    full = sample_surface(obj, 400, seed=seed)
    for k in range(3):
        cam = random_camera(np.random.default_rng([seed, k]))
        fast = visible(sdf, full.points, full.normals, cam)
        slow = visible(lambda x: sdf(x), full.points, full.normals, cam)
        np.testing.assert_array_equal(fast, slow)
