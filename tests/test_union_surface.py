"""to_trimesh: the outer surface of the union of an object's primitives, with part labels."""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from hgd_jax.objects import ObjectSDF, make_object, sample_mesh_surface, sample_surface, to_trimesh
from hgd_jax.objects.geometry import object_bounds, primitive_mesh

# categories whose primitives overlap (handles and spouts entering bodies, lids on bodies)
CATS = [("mug", 0), ("hammer", 1), ("teapot", 2)]


@pytest.fixture(scope="module", params=CATS, ids=[c for c, _ in CATS])
def case(request):
    obj = make_object(*request.param)
    return obj, to_trimesh(obj), ObjectSDF(obj)


def test_union_is_watertight_with_the_solids_volume(case):
    obj, mesh, sdf = case
    assert mesh.metadata["union"] and mesh.is_watertight and mesh.is_volume
    b = object_bounds(obj)
    rng = np.random.default_rng(0)
    x = rng.uniform(b[0], b[1], size=(300_000, 3))
    mc = np.mean(sdf(x) < 0) * np.prod(b[1] - b[0])  # Monte Carlo volume of the exact union
    assert abs(mesh.volume - mc) / mc < 0.03, (mesh.volume, mc)
    assert mesh.volume < sum(primitive_mesh(p).volume for p in obj.primitives)  # overlaps counted once


def test_no_union_surface_point_lies_inside_a_primitive(case):
    obj, mesh, sdf = case
    x, _ = trimesh.sample.sample_surface(mesh, 4000, seed=1)
    x = np.concatenate([np.asarray(x), mesh.triangles_center])
    per = sdf.per_primitive(x)
    for i, p in enumerate(obj.primitives):
        if p.kind in ("box", "convex"):  # meshed exactly
            tol = 1e-5
        else:  # tessellated: its own faces sit up to the chord depth inside the exact surface
            own, _ = trimesh.sample.sample_surface(primitive_mesh(p), 50_000, seed=2)
            tol = 1e-5 - sdf.primitive(np.asarray(own), i).min()
        assert per[:, i].min() > -tol, (p.kind, p.part, per[:, i].min(), tol)


def _chamfer(a, b):
    """Symmetric Chamfer distance (m) of two clouds: mean nearest-neighbour distance, both ways."""
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _distance_to_mesh(x, mesh):
    """(N,) exact distance (m) of points x (N, 3) to the mesh's triangles."""
    tri = np.asarray(mesh.triangles)
    out = []
    for xi in x:
        closest = trimesh.triangles.closest_point(tri, np.broadcast_to(xi, (len(tri), 3)))
        out.append(np.linalg.norm(closest - xi, axis=-1).min())
    return np.array(out)


def test_union_cloud_matches_the_exact_surface_cloud_and_its_labels(case):
    obj, mesh, sdf = case
    a = sample_mesh_surface(mesh, 3000, seed=0)
    b = sample_surface(obj, 3000, seed=0)
    assert a.part_names == b.part_names == obj.parts
    # clouds: no further apart than two clouds of the exact surface (the sampling spacing, ~1-2 mm)
    noise = _chamfer(b.points, sample_surface(obj, 3000, seed=1).points)
    assert _chamfer(a.points, b.points) < 1.1 * noise, (_chamfer(a.points, b.points), noise)
    # surfaces: mean point-to-surface distance both ways, well under 1 mm
    to_exact = np.abs(sdf(a.points.astype(float))).mean()
    to_mesh = _distance_to_mesh(b.points[:400].astype(float), mesh).mean()
    assert 0.5 * (to_exact + to_mesh) < 1e-4, (to_exact, to_mesh)
    _, j = cKDTree(b.points).query(a.points)
    assert np.mean(a.parts == b.parts[j]) > 0.95
    assert set(np.unique(mesh.metadata["face_parts"])) == set(range(len(obj.parts)))
    np.testing.assert_array_equal(mesh.face_attributes["part"], mesh.metadata["face_parts"])


def test_failed_union_falls_back_to_the_concatenated_surfaces_with_a_warning(monkeypatch):
    obj = make_object("mug", 0)

    def fail(*args, **kwargs):
        raise RuntimeError("engine unavailable")

    monkeypatch.setattr(trimesh.boolean, "union", fail)
    with pytest.warns(RuntimeWarning, match="concatenates"):
        mesh = to_trimesh(obj)
    assert not mesh.metadata["union"]
    assert len(mesh.faces) == sum(len(primitive_mesh(p).faces) for p in obj.primitives)
    handle = obj.parts.index("handle")
    n_handle = sum(len(primitive_mesh(p).faces) for p in obj.primitives if p.part == "handle")
    assert np.sum(mesh.metadata["face_parts"] == handle) == n_handle
