"""MANO layer, chumpy-free MANO reader (synthetic pickle) and the built-in hand."""
from __future__ import annotations

import pickle
import sys
import types

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import files
from hgd_jax.hand import builtin, loader, mano
from hgd_jax.hand.mano import PARENTS, forward, mano_params

jax.config.update("jax_enable_x64", False)
_fwd = jax.jit(forward)


@pytest.fixture(scope="module")
def hand():
    return builtin.builtin_hand()


# --- slow NumPy reference LBS (written independently of the JAX layer) --------------------

def _rodrigues(w):
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _reference_lbs(d, pose, beta, trans, center=True):
    v = d["v_template"] + np.einsum("vcb,b->vc", d["shapedirs"][:, :, :10], beta)
    J = d["J_regressor"] @ v
    R = [_rodrigues(pose[3 * k:3 * k + 3]) for k in range(16)]
    feat = np.concatenate([(R[k] - np.eye(3)).ravel() for k in range(1, 16)])
    v = v + np.einsum("vcp,p->vc", d["posedirs"], feat)
    G = []
    for k in range(16):
        A = np.eye(4)
        A[:3, :3] = R[k]
        A[:3, 3] = J[k] - (J[PARENTS[k]] if k else 0)
        G.append(A if k == 0 else G[PARENTS[k]] @ A)
    out = np.zeros_like(v)
    for i in range(len(v)):
        T = np.zeros((4, 4))
        for k in range(16):
            Gk = G[k].copy()
            Gk[:3, 3] -= Gk[:3, :3] @ J[k]
            T += d["weights"][i, k] * Gk
        out[i] = T[:3, :3] @ v[i] + T[:3, 3]
    joints = np.array([g[:3, 3] for g in G])
    shift = trans - joints[0] if center else trans
    return out + shift, joints + shift


# --- synthetic MANO pickle in the official format -------------------------------------------

def _fake_mano_dict(rng, nv=778):
    v = rng.normal(0, 0.03, (nv, 3))
    w = rng.random((nv, 16)) ** 4
    w /= w.sum(1, keepdims=True)
    jreg = np.zeros((16, nv))
    for k in range(16):
        idx = rng.choice(nv, 6, replace=False)
        jreg[k, idx] = rng.random(6)
        jreg[k] /= jreg[k].sum()
    kin = np.stack([np.array([4294967295] + list(PARENTS[1:]), np.uint32), np.arange(16, dtype=np.uint32)])
    return dict(v_template=v, f=rng.integers(0, nv, (1538, 3)).astype(np.uint32), J_regressor=jreg,
                weights=w, kintree_table=kin, posedirs=rng.normal(0, 1e-3, (nv, 3, 135)),
                shapedirs=rng.normal(0, 1e-3, (nv, 3, 10)), hands_components=rng.normal(0, 0.3, (45, 45)),
                hands_mean=rng.normal(0, 0.1, 45), J=jreg @ v, bs_style="lbs")


def _write_fake_mano(path, d, monkeypatch, protocol):
    """Pickle ``d`` the way the official file is: chumpy Ch / Select objects and an old
    scipy.sparse.csc.csc_matrix, under their original module names."""
    ch_mod, re_mod, csc_mod = (types.ModuleType(n) for n in ("chumpy.ch", "chumpy.reordering", "scipy.sparse.csc"))

    def make_cls(mod, name):
        cls = type(name, (), {})
        cls.__module__, cls.__qualname__ = mod.__name__, name
        setattr(mod, name, cls)
        return cls

    Ch, Select, Csc = make_cls(ch_mod, "Ch"), make_cls(re_mod, "Select"), make_cls(csc_mod, "csc_matrix")
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch_mod)
    monkeypatch.setitem(sys.modules, "chumpy.reordering", re_mod)
    monkeypatch.setitem(sys.modules, "scipy.sparse.csc", csc_mod)

    def ch(x):
        o = Ch.__new__(Ch)
        o.__dict__.update(x=np.asarray(x), _dirty_vars=set(), label=None)
        return o

    out = dict(d)
    for k in ("v_template", "shapedirs", "J"):
        out[k] = ch(d[k])
    # weights as a Select of a permuted Ch: a.ravel()[idxs] reshaped
    flat = d["weights"].ravel()
    perm = np.random.default_rng(1).permutation(flat.size)
    src = np.empty_like(flat)
    src[perm] = flat
    sel = Select.__new__(Select)
    sel.__dict__.update(a=ch(src), idxs=perm, preferred_shape=d["weights"].shape)
    out["weights"] = sel
    from scipy.sparse import csc_matrix
    m = csc_matrix(d["J_regressor"])
    sp = Csc.__new__(Csc)
    sp.__dict__.update(data=m.data, indices=m.indices, indptr=m.indptr, _shape=m.shape, maxprint=50)
    out["J_regressor"] = sp
    with open(path, "wb") as fh:
        pickle.dump(out, fh, protocol=protocol)


@pytest.mark.parametrize("protocol", [0, 2])
def test_mano_reader_round_trip_and_lbs_matches_numpy(tmp_path, monkeypatch, protocol):
    rng = np.random.default_rng(protocol)
    d = _fake_mano_dict(rng)
    path = tmp_path / "MANO_RIGHT.pkl"
    _write_fake_mano(path, d, monkeypatch, protocol)
    monkeypatch.undo()  # reading must not need the fake chumpy modules
    assert "chumpy" not in sys.modules
    raw = mano.read_mano_pickle(path)
    for k in ("v_template", "J_regressor", "weights", "shapedirs", "posedirs"):
        np.testing.assert_allclose(raw[k], d[k], rtol=0, atol=0)
    model = mano.load_mano(tmp_path)  # folder -> MANO_RIGHT.pkl
    chex.assert_shape(model.v_template, (778, 3))
    np.testing.assert_array_equal(np.asarray(model.tip_vertices), mano.MANO_TIP_VERTICES)
    np.testing.assert_array_equal(np.asarray(model.part), np.argmax(d["weights"], 1))
    pose = rng.normal(0, 0.4, 48)
    beta = rng.normal(0, 1, 10)
    trans = rng.normal(0, 0.1, 3)
    for center in (True, False):
        out = jax.jit(forward, static_argnums=2)(model, mano_params(pose=pose, shape=beta, trans=trans), center)
        ref_v, ref_j = _reference_lbs(d, pose, beta, trans, center)
        np.testing.assert_allclose(out.vertices, ref_v, atol=2e-6)
        j21 = np.concatenate([ref_j, ref_v[list(mano.MANO_TIP_VERTICES)]])[list(mano.JOINT21_ORDER)]
        np.testing.assert_allclose(out.joints, j21, atol=2e-6)
    # PCA pose: coefficients through hands_components (+ hands_mean when not flat)
    coeffs = rng.normal(0, 1, 12)
    full = mano.pca_to_pose(model, jnp.zeros(3), jnp.asarray(coeffs), flat_hand_mean=False)
    np.testing.assert_allclose(full[3:], coeffs @ d["hands_components"][:12] + d["hands_mean"], atol=1e-5)


def test_mano_reader_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        mano.load_mano(tmp_path / "nope.pkl")
    d = _fake_mano_dict(np.random.default_rng(0))
    bad = dict(d, kintree_table=np.stack([np.array([4294967295] + [0] * 15), np.arange(16)]))
    with open(tmp_path / "bad.pkl", "wb") as fh:
        pickle.dump(bad, fh)
    with pytest.raises(ValueError, match="kinematic tree"):
        mano.load_mano(tmp_path / "bad.pkl")
    del d["posedirs"]
    with open(tmp_path / "short.pkl", "wb") as fh:
        pickle.dump(d, fh)
    with pytest.raises(ValueError, match="posedirs"):
        mano.load_mano(tmp_path / "short.pkl")
    d = _fake_mano_dict(np.random.default_rng(0))
    for key, value in (("v_template", np.nan), ("weights", np.inf), ("shapedirs", 1e300)):  # 1e300: inf in float32
        arr = np.array(d[key], np.float64)
        arr.flat[7] = value
        with open(tmp_path / "nonfinite.pkl", "wb") as fh:
            pickle.dump(dict(d, **{key: arr}), fh)
        with pytest.raises(files.FileFormatError, match=f"nonfinite.pkl.*'{key}' holds NaN, inf"):
            mano.load_mano(tmp_path / "nonfinite.pkl")


def test_hand_model_picks_mano_from_env_else_builtin(tmp_path, monkeypatch):
    monkeypatch.delenv(mano.MANO_ENV_VAR, raising=False)
    assert loader.hand_model().v_template.shape == builtin.builtin_hand().v_template.shape
    monkeypatch.setenv(mano.MANO_ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="missing"):
        loader.hand_model()
    d = _fake_mano_dict(np.random.default_rng(3))
    with open(tmp_path / "MANO_RIGHT.pkl", "wb") as fh:
        pickle.dump(d, fh)
    monkeypatch.setenv(mano.MANO_ENV_VAR, str(tmp_path))
    assert loader.hand_model().v_template.shape == (778, 3)


# --- built-in hand -------------------------------------------------------------------------

def test_builtin_zero_pose_is_flat_hand_with_fingertips_at_finger_ends(hand):
    out = _fwd(hand, mano_params(pose=np.zeros(48)))
    chex.assert_shape(out.joints, (21, 3))
    chex.assert_tree_all_finite(out)
    j = np.asarray(out.joints)
    np.testing.assert_allclose(j[0], 0.0, atol=1e-7)  # wrist at trans = 0
    assert np.abs(j[:, 1]).max() < 0.03  # flat: everything near the y = 0 plane
    v = np.asarray(out.vertices)
    slices = builtin.segment_slices()
    for name, dist_joint in (("thumb", 15), ("index", 3), ("middle", 6), ("ring", 12), ("pinky", 9)):
        chain = j[mano.TIP21[name] - 3: mano.TIP21[name] + 1]  # 4 joints, base -> tip
        d = np.diff(chain, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        np.testing.assert_allclose(d @ d[0], 1.0, atol=1e-5)  # straight finger
        # the tip is the farthest point of the finger's last bone along the finger
        seg = v[slices[dist_joint]]
        assert np.all(seg @ d[0] <= chain[3] @ d[0] + 1e-6)
        assert np.linalg.norm(chain[3] - chain[2]) > 0.015  # beyond the last joint
    # fingers point along -x (MANO right-hand rest frame), thumb on +z, palm faces -y
    for name in ("index", "middle", "ring", "pinky"):
        d = j[mano.TIP21[name]] - j[mano.TIP21[name] - 3]
        assert j[mano.TIP21[name], 0] < -0.12 and d[0] < -0.85 * np.linalg.norm(d)
    assert j[mano.TIP21["thumb"], 2] > 0.07
    palm = np.asarray(out.palm_mask)[slices[0]]
    assert np.all(np.asarray(out.normals)[slices[0]][palm] @ np.array([0, -1.0, 0]) > mano.PALM_SIDE_COS)
    assert 0.25 < palm.mean() < 0.6


def test_builtin_normals_point_outwards(hand):
    out = _fwd(hand, mano_params(pose=np.random.default_rng(0).normal(0, 0.3, 48)))
    v, n = np.asarray(out.vertices), np.asarray(out.normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    for s in builtin.segment_slices():
        c = v[s].mean(0)
        assert np.mean(np.sum((v[s] - c) * n[s], 1) > 0) > 0.97


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_root_rotation_rotates_everything_about_the_wrist(hand, seed):
    rng = np.random.default_rng(seed)
    fingers = rng.normal(0, 0.3, 45)
    beta = rng.normal(0, 1, 10)
    root = Rotation.random(random_state=seed).as_rotvec()
    trans = rng.normal(0, 0.2, 3)
    a = _fwd(hand, mano_params(pose=np.concatenate([np.zeros(3), fingers]), shape=beta))
    b = _fwd(hand, mano_params(pose=np.concatenate([root, fingers]), shape=beta, trans=trans))
    R = Rotation.from_rotvec(root).as_matrix()
    np.testing.assert_allclose(b.vertices, np.asarray(a.vertices) @ R.T + trans, atol=2e-6)
    np.testing.assert_allclose(b.joints, np.asarray(a.joints) @ R.T + trans, atol=2e-6)
    np.testing.assert_allclose(b.joints[0], trans, atol=1e-6)
    np.testing.assert_allclose(b.root_rot, R, atol=1e-5)


def test_finger_flexion_about_z_curls_towards_the_palm(hand):
    pose = np.zeros(48)
    pose[3 * 1 + 2] = 0.8  # index MCP, +z
    out = _fwd(hand, mano_params(pose=pose))
    flat = _fwd(hand, mano_params(pose=np.zeros(48)))
    tip = mano.TIP21["index"]
    assert out.joints[tip, 1] < flat.joints[tip, 1] - 0.04  # palm faces -y
    np.testing.assert_allclose(out.joints[mano.TIP21["middle"]], flat.joints[mano.TIP21["middle"]], atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1])
def test_builtin_shape_blend_shapes_and_regressor_are_exact(hand, seed):
    beta = np.random.default_rng(seed).normal(0, 1.5, 10)
    out = _fwd(hand, mano_params(pose=np.zeros(48), shape=beta))
    j16 = np.asarray(out.joints)[np.argsort(mano.JOINT21_ORDER)][:16]
    np.testing.assert_allclose(j16, builtin.rest_joints(beta), atol=1e-6)
    big = _fwd(hand, mano_params(pose=np.zeros(48), shape=np.eye(10)[0] * 2.5))
    ratio = np.linalg.norm(big.joints[mano.TIP21["middle"]]) / np.linalg.norm(
        _fwd(hand, mano_params(pose=np.zeros(48))).joints[mano.TIP21["middle"]])
    np.testing.assert_allclose(ratio, 1.1, rtol=1e-5)  # beta[0]: +4 % size per unit


def test_vmap_over_hands_matches_loop(hand):
    rng = np.random.default_rng(5)
    ps = [mano_params(pose=rng.normal(0, 0.3, 48), shape=rng.normal(0, 1, 10), trans=rng.normal(0, 0.1, 3))
          for _ in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *ps)
    outs = jax.jit(jax.vmap(forward, in_axes=(None, 0)))(hand, batch)
    for i, p in enumerate(ps):
        one = _fwd(hand, p)
        np.testing.assert_allclose(outs.vertices[i], one.vertices, atol=1e-6)
        np.testing.assert_allclose(outs.joints[i], one.joints, atol=1e-6)


def test_mano_params_accepts_oakink_keys_and_rejects_bad_input():
    p = mano_params({"pose": np.zeros(48), "shape": np.ones(10), "tsl": [0.1, 0.2, 0.3]})
    np.testing.assert_allclose(p.trans, [0.1, 0.2, 0.3])
    assert mano_params(pose=np.zeros(48)).shape.shape == (10,)
    bad = [
        dict(data={"pose": np.zeros(48), "rot": np.zeros(3)}),  # unknown key
        dict(data={"pose": np.zeros(48), "tsl": np.zeros(3), "trans": np.zeros(3)}),  # twice
        dict(pose=np.zeros(47)),
        dict(pose=np.zeros(48), shape=np.zeros(9)),
        dict(pose=np.zeros(48), trans=np.zeros(2)),
        dict(pose=np.full(48, np.nan)),
        dict(pose=np.zeros(48), trans=[0, np.inf, 0]),
        dict(data={"shape": np.zeros(10)}),  # no pose
        dict(pose=["a"] * 48),
    ]
    for kw in bad:
        with pytest.raises(ValueError):
            mano_params(**kw)
    with pytest.raises(ValueError):
        forward(builtin.builtin_hand(), mano_params(pose=np.zeros((2, 48))))  # batch: vmap instead
