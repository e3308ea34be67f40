"""User meshes through trimesh: formats, units, OakInk centring, errors."""
import numpy as np
import pytest
import trimesh

from hgd_jax.objects.mesh_io import load_mesh, load_object

EXT = np.array([40.0, 60.0, 100.0])  # millimetres
OFF = np.array([5.0, 7.0, 9.0])


@pytest.fixture
def box_mm():
    m = trimesh.creation.box(extents=EXT)
    m.apply_translation(OFF)
    return m


@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "glb"])
def test_formats_load_scaled_to_metres_and_centred(tmp_path, box_mm, ext):
    path = tmp_path / f"box.{ext}"
    box_mm.export(path)
    mesh, T = load_mesh(path, units="mm")
    np.testing.assert_allclose(mesh.bounds, [-EXT / 2000, EXT / 2000], atol=1e-9)
    # T maps the file's coordinates onto the returned mesh
    src = np.asarray(box_mm.vertices)
    mapped = src @ T[:3, :3].T + T[:3, 3]
    d = np.abs(mapped[:, None] - np.asarray(mesh.vertices)[None]).max(-1).min(1)
    assert d.max() < 1e-9


def test_scale_options(tmp_path, box_mm):
    path = tmp_path / "box.stl"
    box_mm.export(path)
    m, _ = load_mesh(path, scale=0.002)
    np.testing.assert_allclose(m.extents, EXT * 0.002, rtol=1e-9)
    m, _ = load_mesh(path, target_size=0.2)
    np.testing.assert_allclose(m.extents.max(), 0.2, rtol=1e-9)
    m, T = load_mesh(path, centre=False, units="mm")
    np.testing.assert_allclose(m.bounds.mean(0), OFF / 1000, atol=1e-9)
    with pytest.raises(ValueError, match="at most one"):
        load_mesh(path, scale=1.0, units="mm")
    with pytest.raises(ValueError, match="units"):
        load_mesh(path, units="furlong")


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.obj"):
        load_mesh(tmp_path / "absent.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError):
        load_mesh(bad)


def test_user_mesh_becomes_a_simulator_object(tmp_path, box_mm):
    box_mm.export(tmp_path / "thing.obj")
    obj = load_object(tmp_path / "thing.obj", units="mm", category="box")
    assert obj.name == "thing" and obj.category == "box"
    v = np.concatenate([p.vertices for p in obj.primitives])
    np.testing.assert_allclose(v.min(0), -EXT / 2000, atol=1e-9)
    np.testing.assert_allclose(v.max(0), EXT / 2000, atol=1e-9)
