"""Damaged files: every reader raises FileNotFoundError or hgd_jax.files.FileFormatError naming the file.

Fuzzed with hypothesis: random bytes, truncations and bit flips of real files the project
writes or reads (parameter file, training checkpoint, MANO pickle, OakInk hand_param, dataset
shard, label shard, ACRONYM grasp file, OBJ and STL meshes), plus the empty file.  Property:
a reader either returns what was written (the npz files: their members carry CRCs) or a
readable file of its kind (a text mesh cut after a face is still a mesh), or raises
FileFormatError whose message starts with the file's path; never another exception type.
"""
import os
import pickle
import signal
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest
import trimesh
from hypothesis import example, given, strategies as st

import h5py  # a dev dependency
from hgd_jax import files
from hgd_jax.data import acronym, dataset, label_shards
from hgd_jax.hand import mano, oakink
from hgd_jax.objects import mesh_io
from hgd_jax.nn import score_network as model
from hgd_jax.train import checkpoint
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training

TINY = model.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16,
                          vn=model.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """name -> (path, reader) of one intact file of each kind."""
    d = tmp_path_factory.mktemp("orig")
    params = model.init(jax.random.PRNGKey(0), TINY)
    checkpoint.save_params(str(d / "params.npz"), params, TINY)
    opt = optax.adam(1e-3)
    state = training.init_state(jax.random.PRNGKey(1), TINY, opt)
    tcfg = training.TrainConfig()
    trainer.save_train_state(str(d / "state.npz"), state, jax.random.PRNGKey(2), TINY, tcfg)
    rng = np.random.default_rng(0)
    nv = 778
    kin = np.stack([np.array([-1] + list(mano.PARENTS[1:])), np.arange(16)]).astype(np.int64)
    w = rng.random((nv, 16))
    m = dict(v_template=rng.normal(0, 0.03, (nv, 3)), f=rng.integers(0, nv, (1538, 3)),
             J_regressor=np.full((16, nv), 1.0 / nv), weights=w / w.sum(1, keepdims=True), kintree_table=kin,
             posedirs=np.zeros((nv, 3, 135)), shapedirs=np.zeros((nv, 3, 10)))
    with open(d / "MANO_RIGHT.pkl", "wb") as fh:
        pickle.dump(m, fh, protocol=2)
    oakink.save_hand_param(d / "hand_param.pkl", dict(pose=np.zeros(48), shape=np.zeros(10), trans=np.zeros(3)))
    k = 12
    dataset.save_shard(d / "shard.npz", dataset.ObjectRecord(
        "mug_0000001", "mug", rng.normal(0, 0.03, (64, 3)).astype(np.float32), np.tile(np.eye(4), (k, 1, 1)),
        np.arange(k) % 3 == 0))
    poses = np.tile(np.eye(4), (k, 1, 1))
    poses[:, :3, 3] = rng.normal(0, 0.05, (k, 3))
    pos, quat = label_shards.encode_poses(poses)
    label_shards.save_label_shard(d / "labels.npz", label_shards.LabelShard(
        "train", 0, ("a", "b"), ("mug", "cup"), np.array([1, 2]), (np.arange(k) % 2).astype(np.uint16), pos, quat,
        (np.arange(k) % 5).astype(np.uint8), ("success", "collision", "no_contact", "slipped", "unstable"), 0,
        "settings", "procedural", "procedural-1"))
    with h5py.File(d / "Mug_abc_0.01.h5", "w") as f:
        f["grasps/transforms"] = poses
        f["grasps/qualities/flex/object_in_gripper"] = (np.arange(k) % 2).astype(np.int64)
        f["object/file"] = "meshes/Mug/abc.obj"
        f["object/scale"] = 0.01
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.1))
    box.export(d / "box.obj")
    box.export(d / "box.stl")
    return {
        "params": (d / "params.npz", lambda p: checkpoint.load_params(str(p))),
        "state": (d / "state.npz", lambda p: trainer.load_train_state(str(p), opt)),
        "mano": (d / "MANO_RIGHT.pkl", lambda p: mano.load_mano(p)),
        "hand_param": (d / "hand_param.pkl", lambda p: oakink.load_hand_param(p)),
        "shard": (d / "shard.npz", dataset.load_shard),
        "label_shard": (d / "labels.npz", label_shards.load_label_shard),
        "acronym": (d / "Mug_abc_0.01.h5", acronym.read_acronym),
        "obj": (d / "box.obj", lambda p: mesh_io.load_mesh(p)[0]),
        "stl": (d / "box.stl", lambda p: mesh_io.load_mesh(p)[0]),
    }


KINDS = ("params", "state", "mano", "hand_param", "shard", "label_shard", "acronym", "obj", "stl")
NPZ = ("params", "state", "shard", "label_shard")  # zip members carry CRCs: what loads is what was written
PARTIAL_OK = ("obj", "stl", "acronym")  # a cut text mesh is a smaller mesh; HDF5 data has no checksums


def _same(a, b) -> None:
    """The values two reads of one reader returned are equal (arrays, tuples, records)."""
    if isinstance(a, tuple) and hasattr(a, "_fields") or isinstance(a, (tuple, list, dict)):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    elif hasattr(a, "__dataclass_fields__"):
        for name in a.__dataclass_fields__:
            x, y = getattr(a, name), getattr(b, name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y, name
    else:
        raise AssertionError(f"no comparison for {type(a).__name__}")


def _read_or_format_error(reader, path):
    try:
        return reader(path)
    except files.FileFormatError as e:
        assert str(e).startswith(str(path)), str(e)
        assert e.path == str(path)
        return None


def test_intact_files_read(originals):
    for kind in KINDS:
        path, reader = originals[kind]
        assert reader(path) is not None


@pytest.mark.parametrize("kind", KINDS)
def test_empty_and_missing(originals, kind, tmp_path):
    _, reader = originals[kind]
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    with pytest.raises(files.FileFormatError, match=str(empty)):
        reader(empty)
    with pytest.raises(FileNotFoundError):
        reader(tmp_path / "missing")


def _copy_path(tmp_path_factory, tag: str, like):
    """A fresh path with the suffix of ``like`` (mesh loaders pick their format by it)."""
    return tmp_path_factory.mktemp(tag) / ("f" + like.suffix)


@pytest.mark.parametrize("kind", KINDS)
@given(data=st.binary(min_size=1, max_size=4096))
def test_random_bytes(originals, tmp_path_factory, kind, data):
    path, reader = originals[kind]
    p = _copy_path(tmp_path_factory, "rand", path)
    p.write_bytes(data)
    if kind in PARTIAL_OK:
        _read_or_format_error(reader, p)
    else:
        with pytest.raises(files.FileFormatError):
            reader(p)


@pytest.mark.parametrize("kind", KINDS)
@given(frac=st.floats(0.0, 0.999))
def test_truncated(originals, tmp_path_factory, kind, frac):
    path, reader = originals[kind]
    data = path.read_bytes()
    p = _copy_path(tmp_path_factory, "trunc", path)
    p.write_bytes(data[:int(len(data) * frac)])
    if kind in PARTIAL_OK:
        _read_or_format_error(reader, p)
    else:
        with pytest.raises(files.FileFormatError):
            reader(p)


@pytest.mark.parametrize("kind", KINDS)
@given(pos=st.floats(0.0, 0.999), bit=st.integers(0, 7))
@example(pos=0.30859375, bit=4)  # hand_param: a damaged dtype, numpy's unpickling raises SystemError
def test_bit_flip_is_caught_or_harmless(originals, tmp_path_factory, kind, pos, bit):
    path, reader = originals[kind]
    data = bytearray(path.read_bytes())
    data[int(len(data) * pos)] ^= 1 << bit
    p = _copy_path(tmp_path_factory, "flip", path)
    p.write_bytes(bytes(data))
    got = _read_or_format_error(reader, p)
    if got is not None and kind in NPZ:  # npz members carry CRCs: what loads is what was written
        want = reader(path)
        _same(got[0] if kind in ("params", "state") else got, want[0] if kind in ("params", "state") else want)


def test_damaged_member_header_is_a_format_error(tmp_path):
    """A flipped byte in a member's .npy header dict is read before the member's CRC is
    checked; numpy's header parser then raises SyntaxError or tokenize.TokenError."""
    p = tmp_path / "a.npz"
    np.savez(p, a=np.zeros((16, 96), np.float32))
    data = p.read_bytes()
    i = data.index(b"}", data.index(b"{'descr'")) + 2  # the header's space padding after the dict
    p.write_bytes(data[:i] + b"(" + data[i + 1:])  # an unclosed bracket: tokenize.TokenError
    with pytest.raises(files.FileFormatError, match="a.npz"):
        files.read_npz(p)


def test_flipped_shape_digit_is_caught(tmp_path):
    """One flipped bit turns the shape (16, 96) into (16, 16) ('9' ^ 8 = '1'): numpy would read
    a smaller array and stop before the member's CRC check; the reader checks it first."""
    p = tmp_path / "a.npz"
    np.savez(p, a=np.arange(16 * 96, dtype=np.float32).reshape(16, 96))
    data = bytearray(p.read_bytes())
    data[data.index(b"(16, 96)") + 5] ^= 1 << 3
    p.write_bytes(bytes(data))
    with pytest.raises(files.FileFormatError, match="a.npz"):
        files.read_npz(p)


def _acronym_file(path, file_value):
    with h5py.File(path, "w") as f:
        f["grasps/transforms"] = np.tile(np.eye(4), (3, 1, 1))
        f["grasps/qualities/flex/object_in_gripper"] = np.array([1, 0, 1])
        f["object/file"] = file_value
        f["object/scale"] = 0.01
    return path


def test_acronym_field_of_another_type_is_a_format_error(tmp_path):
    seq = np.empty((), dtype=h5py.vlen_dtype(np.uint8))
    seq[()] = np.frombuffer(b"meshes/Mug/abc.obj", np.uint8)
    p = _acronym_file(tmp_path / "Mug_abc_0.01.h5", seq)  # bytes, but not a string
    with pytest.raises(files.FileFormatError, match="'object/file' holds variable-length sequences"):
        acronym.read_acronym(p)
    with h5py.File(p, "a") as f:
        del f["object/file"], f["grasps/transforms"]
        f["object/file"] = "meshes/Mug/abc.obj"
        f["grasps/transforms"] = np.array(["x"] * 48, dtype="S1").reshape(3, 4, 4)  # text, not numbers
    with pytest.raises(files.FileFormatError, match="'grasps/transforms' holds dtype"):
        acronym.read_acronym(p)


def test_acronym_damaged_string_type_does_not_crash(tmp_path):
    """One flipped bit in the datatype message of ``object/file`` (a variable-length UTF-8
    string: class 9, version 1, bit fields 01 01) makes it a sequence of bytes over data stored
    as a string, and reading it crashes HDF5; the reader refuses the type before reading."""
    p = _acronym_file(tmp_path / "Mug_abc_0.01.h5", "meshes/Mug/abc.obj")
    data = bytearray(p.read_bytes())
    i = data.index(b"\x19\x01\x01\x00\x10\x00\x00\x00")  # HDF5's vlen-string type message
    data[i + 1] ^= 1 << 1
    p.write_bytes(bytes(data))
    with pytest.raises(files.FileFormatError, match="'object/file' holds variable-length sequences"):
        acronym._read_acronym_here(str(p))  # in this process: a crash would end the test run


def test_acronym_reader_that_hangs_is_stopped(tmp_path):
    """A global heap collection whose size is 128 bytes too large ("GCOL", version, 3 reserved
    bytes, then the 8-byte size) sends HDF5 into an endless loop reading ``object/file``."""
    p = _acronym_file(tmp_path / "Mug_abc_0.01.h5", "meshes/Mug/abc.obj")
    good = acronym.read_acronym(p)
    data = bytearray(p.read_bytes())
    data[data.index(b"GCOL") + 8] ^= 1 << 7
    p.write_bytes(bytes(data))
    with pytest.raises(files.FileFormatError, match=r"no answer within 3 s"):
        acronym.read_acronym(p, timeout=3)
    p.write_bytes(_acronym_file(tmp_path / "again.h5", "meshes/Mug/abc.obj").read_bytes())
    assert acronym.read_acronym(p).mesh_file == good.mesh_file  # a new reader process took over


def _die(path):
    """A reader that crashes its process, as HDF5 does on some damaged files."""
    os.kill(os.getpid(), signal.SIGSEGV)


def _echo(path):
    if path.endswith(".bad"):
        raise files.FileFormatError(path, "echo file", "it ends in .bad")
    return path.upper()


def test_isolated_reader_survives_its_child(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("x")
    r = files.IsolatedReader(_die, "test file")
    with pytest.raises(files.FileFormatError, match=r"a\.txt: .*died reading it \(signal 11\)"):
        r(p)
    with pytest.raises(FileNotFoundError):
        r(tmp_path / "missing.txt")
    e = files.IsolatedReader(_echo, "echo file")
    assert e(p) == str(p).upper()
    (tmp_path / "b.bad").write_text("x")
    with pytest.raises(files.FileFormatError, match="it ends in .bad") as err:
        e(tmp_path / "b.bad")
    assert err.value.path == str(tmp_path / "b.bad") and err.value.what == "echo file"
    e.close()
    assert e(p) == str(p).upper()  # started again


def test_isolated_reader_does_not_run_the_callers_script(tmp_path):
    """The child imports the reader by name; a script without a ``__main__`` guard runs once."""
    h5 = _acronym_file(tmp_path / "Mug_abc_0.01.h5", "meshes/Mug/abc.obj")
    log = tmp_path / "runs.txt"
    script = tmp_path / "user_script.py"
    script.write_text("from hgd_jax.data import acronym\n"
                      f"open({str(log)!r}, 'a').write('ran\\n')\n"
                      f"print(acronym.read_acronym({str(h5)!r}).mesh_file)\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "meshes/Mug/abc.obj" and log.read_text() == "ran\n"


def test_numpy_advice_is_not_passed_on(tmp_path):
    p = tmp_path / "obj.npz"
    np.savez(p, a=np.array([object()], dtype=object))
    with pytest.raises(files.FileFormatError) as e:
        checkpoint.load_params(str(p))
    assert "allow_pickle" not in str(e.value)


def test_non_finite_parameters_refused(originals, tmp_path):
    path, _ = originals["params"]
    arrays = files.read_npz(path)
    k = next(k for k in arrays if k.startswith("params/"))
    arrays[k] = np.full_like(arrays[k], np.nan)
    bad = tmp_path / "nan.npz"
    checkpoint.save_npz(str(bad), arrays)
    with pytest.raises(files.FileFormatError, match="non-finite"):
        checkpoint.load_params(str(bad))


@pytest.mark.parametrize("kind", ("shard", "label_shard"))
@pytest.mark.parametrize("change, message", [
    (lambda a: a.update(format=np.array("other-format")), "no 'format'"),
    (lambda a: a.update(version=np.array(int(a["version"]) + 1)), "newer than"),
    (lambda a: a.pop("outcome_names"), "no field 'outcome_names'"),
    (lambda a: a.update(outcome=a["outcome"][:-1]), r"\w+ has shape \(\d+,\), expected"),
])
def test_shard_headers_and_shapes_are_checked(originals, tmp_path, kind, change, message):
    path, reader = originals[kind]
    arrays = files.read_npz(path)
    change(arrays)
    bad = tmp_path / "changed.npz"
    np.savez(bad, **arrays)
    with pytest.raises(files.FileFormatError, match=message) as e:
        reader(bad)
    assert e.value.path == str(bad)
