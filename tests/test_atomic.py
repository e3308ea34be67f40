import os
import stat

import pytest

from hgd_jax import atomic


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_atomic_write_has_plain_file_permissions_and_leaves_no_temp(tmp_path, umask):
    old = os.umask(umask)
    try:
        path = atomic.atomic_write_text(tmp_path / "r.json", "{}")
        plain = tmp_path / "plain.json"
        plain.write_text("{}")
    finally:
        os.umask(old)
    assert open(path).read() == "{}"
    assert stat.S_IMODE(os.stat(path).st_mode) == stat.S_IMODE(os.stat(plain).st_mode) == 0o666 & ~umask
    assert sorted(os.listdir(tmp_path)) == ["plain.json", "r.json"]


def test_failed_write_keeps_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "r.txt"
    atomic.atomic_write_text(path, "old")

    def boom(f):
        f.write(b"half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        atomic.atomic_write(path, boom)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["r.txt"]
