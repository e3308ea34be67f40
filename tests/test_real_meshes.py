"""The real-mesh validation set: files match the manifest, meshes are solids of graspable size."""
import shutil

import numpy as np
import pytest

from hgd_jax.objects import real_meshes


def test_manifest_names_files_and_licences():
    rows = real_meshes.manifest()
    assert len(rows) >= 60
    assert list(real_meshes.names()) == sorted(r["name"] for r in rows)
    assert len(set(real_meshes.names())) == len(rows)
    for r in rows:
        assert real_meshes.path(r["name"]).is_file()
        assert r["licence"] and r["package"] in ("metaworld", "gymnasium-robotics", "dm-control")
    assert {p.stem for p in (real_meshes.ROOT / "licenses").iterdir()} == {r["package"] for r in rows}


def test_meshes_are_centred_watertight_solids_of_3_to_20_cm():
    for name in real_meshes.names():
        m = real_meshes.load(name)
        assert m.is_watertight and m.volume > 0, name
        assert 0.03 - 1e-4 <= m.extents.max() <= 0.20 + 1e-4, (name, m.extents)
        np.testing.assert_allclose((m.bounds[0] + m.bounds[1]) / 2, 0.0, atol=1e-7)  # float32 files
    np.testing.assert_allclose(real_meshes.longest_sides(),
                               [real_meshes.load(n).extents.max() for n in real_meshes.names()], atol=1e-3)


def test_changed_file_is_refused(tmp_path, monkeypatch):
    root = tmp_path / "real_meshes"
    shutil.copytree(real_meshes.ROOT, root)
    name = real_meshes.names()[0]
    f = root / "meshes" / f"{name}.stl"
    data = bytearray(f.read_bytes())
    data[100] ^= 0xFF
    f.write_bytes(bytes(data))
    monkeypatch.setattr(real_meshes, "ROOT", root)
    with pytest.raises(ValueError, match="sha256"):
        real_meshes.load(name)
    real_meshes.load(real_meshes.names()[1])  # the others still load


def test_unknown_name():
    with pytest.raises(ValueError, match="unknown real mesh"):
        real_meshes.load("no_such_mesh")
