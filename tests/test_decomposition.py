"""CoACD decomposition (hgd_jax.sim.decomposition): holes kept, caps, cache, determinism, errors."""
import mujoco
import numpy as np
import pytest
import trimesh

from benchmarks.mesh_fidelity import cup, mug
from hgd_jax import sim
from hgd_jax.sim import decomposition, fidelity
from hgd_jax.sim.objects import object_xml, simplify_hull

# a lighter tree search than the defaults (same code path), to keep CoACD at a few seconds a mesh
FAST = dict(mcts_iterations=20, mcts_nodes=5, resolution=500)
MAJOR, MINOR = 0.035, 0.01  # torus radii (m): the hole has radius 0.025


def _torus():
    return trimesh.creation.torus(MAJOR, MINOR, major_sections=16, minor_sections=8)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("decomposition-cache")


@pytest.fixture(scope="module")
def decomposed(cache):
    """name -> (mesh, hulls) with the default caps (16 hulls of 32 vertices)."""
    meshes = dict(torus=(_torus(), decomposition.default_config()),
                  cup=(cup(0.03, 0.06, 0.005, sections=16), decomposition.default_config(**FAST)),
                  mug=(mug(0.03, 0.06, 0.005, 0.018), decomposition.default_config(**FAST)))
    return {k: (m, decomposition.decompose(m, c, cache_dir=cache)) for k, (m, c) in meshes.items()}


@pytest.mark.parametrize("name, max_ratio", [("torus", 1.15), ("cup", 1.15), ("mug", 1.2)])
def test_holes_and_cavities_stay_open(decomposed, name, max_ratio):
    mesh, hulls = decomposed[name]
    assert 1 <= len(hulls) <= 16 and max(len(h) for h in hulls) <= 32
    # one convex hull of a torus would be 1 / (1 - (MINOR / MAJOR)^2 ...) ~ 2.3 x its volume, of a cup ~ 4 x
    assert 0.85 <= fidelity.volume_ratio(mesh, hulls) <= max_ratio
    assert fidelity.voxel_iou(mesh, hulls, resolution=32) >= 0.85
    empty = {"torus": [[0, 0, 0], [0.015, 0, 0]], "cup": [[0, 0, 0.01], [0.018, 0, 0.02]],
             "mug": [[-0.012, 0, 0.01], [-0.02, 0, 0.02], [0.045, 0, 0]]}[name]
    assert not fidelity.hulls_inside(hulls, np.array(empty, float)).any()


def _rod_contacts(hulls, x: float) -> int:
    """Contacts between the object's hulls and a vertical capsule (radius 3 mm) at (x, 0)."""
    obj = fidelity.hulls_object(hulls)
    assets, body = object_xml(obj, sim.default_config())
    xml = f"""<mujoco><asset>{assets}</asset><worldbody>{body}
      <body name="rod" pos="{x} 0 0"><geom type="capsule" size="0.003 0.05" contype="1" conaffinity="1"/></body>
      </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return int(d.ncon)


def test_rod_passes_through_the_torus_hole(decomposed):
    _, hulls = decomposed["torus"]
    assert _rod_contacts(hulls, 0.0) == 0  # through the hole's centre
    assert _rod_contacts(hulls, 0.015) == 0  # 1 cm from the inner rim (hole radius 25 mm)
    assert _rod_contacts(hulls, MAJOR) > 0  # through the ring's material


def test_caps_and_determinism(tmp_path):
    cfg = decomposition.default_config(max_hulls=3, max_vertices=8, **FAST)
    a = decomposition.decompose(_torus(), cfg)
    b = decomposition.decompose(_torus(), cfg)
    assert 1 <= len(a) <= 3 and all(4 <= len(h) <= 8 for h in a)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    one = decomposition.decompose(_torus(), decomposition.default_config(max_hulls=1, max_vertices=12))
    assert len(one) == 1 and len(one[0]) <= 12


def test_cache_round_trip(decomposed, cache, monkeypatch):
    import coacd

    mesh, hulls = decomposed["torus"]
    assert len(list(cache.glob("*.npz"))) == 3

    def boom(*a, **k):
        raise AssertionError("CoACD ran although the result is cached")

    monkeypatch.setattr(coacd, "run_coacd", boom)
    again = decomposition.decompose(mesh.copy(), decomposition.default_config(), cache_dir=cache)
    assert len(again) == len(hulls) and all(np.array_equal(x, y) for x, y in zip(again, hulls))
    with pytest.raises(AssertionError, match="cached"):  # another config is another key
        decomposition.decompose(mesh, decomposition.default_config(seed=1), cache_dir=cache)


def test_simplify_hull_stays_inside_and_is_capped():
    pts = trimesh.creation.icosphere(3, radius=0.03).vertices
    v = simplify_hull(pts, 20)
    assert len(v) <= 20 and np.allclose(np.linalg.norm(v, axis=1), 0.03, atol=1e-9)  # a subset of the vertices
    # greedy in the distance to the shape: 20 of 642 sphere vertices keep most of its volume (an icosahedron: 61 %)
    assert decomposition._hull_volume(v) > 0.65 * (4 / 3) * np.pi * 0.03 ** 3


def test_bad_input():
    good = _torus()
    with pytest.raises(ValueError, match="Trimesh"):
        decomposition.decompose(np.zeros((8, 3)))
    bad = good.copy()
    bad.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        decomposition.decompose(bad)
    with pytest.raises(ValueError, match=">= 4"):
        decomposition.decompose(trimesh.Trimesh(np.eye(3), [[0, 1, 2]], process=False))
    flat = trimesh.Trimesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]), [[0, 1, 2], [1, 3, 2]],
                           process=False)
    with pytest.raises(ValueError, match="zero volume"):
        decomposition.decompose(flat)
    for kw in (dict(max_hulls=0), dict(max_vertices=3), dict(threshold=0.0), dict(preprocess="sometimes")):
        with pytest.raises(ValueError):
            decomposition.default_config(**kw)
    ref = decomposition.reference_config()
    assert ref.max_hulls > decomposition.default_config().max_hulls and ref.threshold < 0.05


def test_a_mesh_of_overlapping_bodies_is_cut_body_by_body():
    """A handle and a post that overlap but share no vertex: each body keeps its own hull."""
    bar = trimesh.creation.box((0.12, 0.02, 0.02))
    post = trimesh.creation.cylinder(radius=0.012, height=0.06, sections=16)
    post.apply_translation((0.04, 0.0, -0.02))  # overlaps the bar
    mesh = trimesh.util.concatenate([bar, post])
    assert len(mesh.split(only_watertight=False)) == 2
    hulls = decomposition.decompose(mesh, decomposition.default_config())
    assert len(hulls) == 2
    vols = sorted(trimesh.convex.convex_hull(h).volume for h in hulls)
    np.testing.assert_allclose(vols, sorted([bar.volume, trimesh.convex.convex_hull(post.vertices).volume]), rtol=0.05)
