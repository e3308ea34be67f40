"""Score network: VN equivariance, adaLN-Zero identity at init, shapes, no NaN under jit."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hgd_jax import gripper, se3
from hgd_jax.nn import layers
from hgd_jax.nn import score_network as model
from hgd_jax.nn import vn_pointnet

CFG = model.small_config()


def _cloud(key, n=128):
    """A skewed, centred cloud (VN features of a centrally symmetric cloud vanish by design)."""
    x = jax.random.exponential(key, (n, 3)) * 0.4
    return x - x.mean(0)


@pytest.mark.parametrize("knn", [0, 8])
def test_vn_encoder_equivariant_and_invariant(knn):
    cfg = vn_pointnet.VNConfig(hidden=16, latent=12, knn=knn)
    key = jax.random.PRNGKey(0)
    p = vn_pointnet.init(key, cfg)
    x = _cloud(jax.random.PRNGKey(1))
    rot = jnp.asarray(Rotation.random(random_state=2).as_matrix(), jnp.float32)
    enc = jax.jit(lambda c: vn_pointnet.apply(p, c, cfg))
    f, fr = enc(x), enc(x @ rot.T)
    chex.assert_shape(f["equivariant"], (12, 3))
    chex.assert_shape(f["invariant"], (36,))
    chex.assert_tree_all_finite(f)
    np.testing.assert_allclose(fr["equivariant"], f["equivariant"] @ rot.T, atol=1e-4)
    np.testing.assert_allclose(fr["invariant"], f["invariant"], atol=1e-4)
    # and the features are not trivially zero / constant
    assert float(jnp.std(f["invariant"])) > 1e-3


def test_vn_features_depend_on_the_shape():
    cfg = vn_pointnet.VNConfig(hidden=16, latent=12, knn=8)
    p = vn_pointnet.init(jax.random.PRNGKey(0), cfg)
    a = vn_pointnet.apply(p, _cloud(jax.random.PRNGKey(1)), cfg)["invariant"]
    stretched = _cloud(jax.random.PRNGKey(1)) * jnp.array([2.0, 0.5, 1.0])
    b = vn_pointnet.apply(p, stretched, cfg)["invariant"]
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3


@pytest.mark.parametrize("backbone", ["dit", "mlp"])
def test_fresh_model_outputs_exactly_zero(backbone):
    cfg = model.small_config(backbone=backbone)
    p = model.init(jax.random.PRNGKey(0), cfg)
    feat = model.encode_object(p, _cloud(jax.random.PRNGKey(1)), cfg)
    rot = se3.random_rotation(jax.random.PRNGKey(2), (5,))
    out = jax.jit(lambda r, t: model.apply(p, feat, r, t, jnp.full((5,), 0.3), cfg))(rot, jnp.ones((5, 3)))
    chex.assert_shape(out, (5, 6))
    assert np.all(np.asarray(out) == 0.0)


def test_fresh_dit_block_is_identity_and_trained_one_is_not():
    d = 32
    p = model._dit_block_init(jax.random.PRNGKey(0), d, 4)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 7, d))
    c = jax.random.normal(jax.random.PRNGKey(2), (3, d))
    y = model.dit_block(p, x, c, num_heads=4)
    assert np.array_equal(np.asarray(y), np.asarray(x))
    p["ada"]["w"] = 0.1 * jax.random.normal(jax.random.PRNGKey(3), p["ada"]["w"].shape)
    y2 = model.dit_block(p, x, c, num_heads=4)
    assert float(jnp.max(jnp.abs(y2 - x))) > 1e-3


def test_model_output_depends_on_grasp_object_and_noise_level_once_trained():
    cfg = CFG
    p = model.init(jax.random.PRNGKey(0), cfg)
    # perturb every zero-initialised weight so the network is generic
    leaves, tree = jax.tree_util.tree_flatten(p)
    keys = jax.random.split(jax.random.PRNGKey(9), len(leaves))
    p = jax.tree_util.tree_unflatten(tree, [l + 0.05 * jax.random.normal(k, l.shape) for l, k in zip(leaves, keys)])
    f1 = model.encode_object(p, _cloud(jax.random.PRNGKey(1)), cfg)
    f2 = model.encode_object(p, _cloud(jax.random.PRNGKey(5)) * 0.5, cfg)
    rot = se3.random_rotation(jax.random.PRNGKey(2), (4,))
    tr = jnp.zeros((4, 3))
    base = model.apply(p, f1, rot, tr, 0.5, cfg)
    chex.assert_tree_all_finite(base)
    for other in [model.apply(p, f2, rot, tr, 0.5, cfg), model.apply(p, f1, rot, tr + 0.3, 0.5, cfg),
                  model.apply(p, f1, rot, tr, 0.05, cfg)]:
        assert float(jnp.max(jnp.abs(other - base))) > 1e-4
    # grasps are processed independently: the batch order does not matter
    perm = jnp.array([2, 0, 3, 1])
    np.testing.assert_allclose(model.apply(p, f1, rot[perm], tr, 0.5, cfg), base[perm], atol=1e-5)


def test_gripper_points_are_fixed_and_in_the_box():
    a, b = gripper.gripper_points(30), gripper.gripper_points(30)
    assert a.shape == (30, 3) and np.array_equal(a, b)
    lo = gripper.POINTS_BOX_CENTER - gripper.POINTS_BOX_SIZE / 2
    hi = gripper.POINTS_BOX_CENTER + gripper.POINTS_BOX_SIZE / 2
    assert np.all(a >= lo) and np.all(a <= hi)
    assert len(np.unique(a.round(6), axis=0)) == 30
    pose = se3.make_pose(se3.so3_exp(jnp.array([0.0, 0.0, 0.7])), jnp.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(gripper.grasp_points(pose, a), a @ np.asarray(pose[:3, :3]).T + pose[:3, 3], atol=1e-6)
    np.testing.assert_allclose(gripper.grasp_center(pose), pose[:3, :3] @ gripper.GRASP_CENTER + pose[:3, 3], atol=1e-6)


def test_attention_is_permutation_equivariant():
    p = layers.attention_init(jax.random.PRNGKey(0), 16)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 5, 16))
    perm = jnp.array([4, 2, 0, 1, 3])
    np.testing.assert_allclose(layers.attention(p, x[:, perm], 4), layers.attention(p, x, 4)[:, perm], atol=1e-5)


def test_attention_is_softmax_qk_v_per_head():
    """The attention core against the formula written out: softmax(Q K^T / sqrt(d_head)) V,
    heads split from the fused qkv projection, for (G, D) and (B1, B2, G, D) inputs."""
    d, heads = 16, 4
    hd = d // heads
    p = layers.attention_init(jax.random.PRNGKey(2), d)
    p = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(3), a.shape), p)  # nonzero biases

    def reference(x):
        *batch, g, _ = x.shape
        qkv = (x @ p["qkv"]["w"] + p["qkv"]["b"]).reshape(*batch, g, 3, heads, hd)
        q, k, v = qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :]
        w = jax.nn.softmax(jnp.einsum("...qhd,...khd->...hqk", q, k) / np.sqrt(hd), axis=-1)
        y = jnp.einsum("...hqk,...khd->...qhd", w, v).reshape(*batch, g, d)
        return y @ p["out"]["w"] + p["out"]["b"]

    for shape in ((7, d), (2, 3, 7, d)):
        x = jax.random.normal(jax.random.PRNGKey(4), shape)
        y = layers.attention(p, x, heads)
        chex.assert_shape(y, shape)
        np.testing.assert_allclose(y, reference(x), atol=1e-5, rtol=1e-5)
    x = jax.random.normal(jax.random.PRNGKey(5), (2, 7, d))
    assert not np.allclose(layers.attention(p, x, heads), layers.attention(p, x, 2), atol=1e-3)  # heads matter


def test_sinusoidal_embedding_shape_and_range():
    e = layers.sinusoidal_embedding(jnp.array([0.0, 10.0, 999.0]), 33)
    chex.assert_shape(e, (3, 33))
    assert float(jnp.max(jnp.abs(e))) <= 1.0
    np.testing.assert_allclose(e[0, :16], 1.0)  # cos(0)


def test_config_validation():
    with pytest.raises(ValueError, match="backbone"):
        model.ModelConfig(backbone="cnn")
    with pytest.raises(ValueError, match="divisible"):
        model.ModelConfig(width=30, num_heads=8)


def _generic_params(cfg, seed=9):
    p = model.init(jax.random.PRNGKey(0), cfg)
    leaves, tree = jax.tree_util.tree_flatten(p)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return jax.tree_util.tree_unflatten(tree, [l + 0.05 * jax.random.normal(k, l.shape) for l, k in zip(leaves, keys)])


@pytest.mark.parametrize("backbone", ["dit", "mlp"])
def test_precomputed_conditioning_and_bf16_match_float32(backbone):
    from hgd_jax.diffusion import score_matching as diffusion
    cfg = model.small_config(backbone=backbone)
    p = _generic_params(cfg)
    feat = model.encode_object(p, _cloud(jax.random.PRNGKey(1)), cfg)
    rot, tr = se3.random_rotation(jax.random.PRNGKey(2), (6,)), 0.3 * jnp.ones((6, 3))
    table = jnp.array([0.9, 0.4, 0.01])
    lv = diffusion.NoiseLevel(table[1], jnp.int32(1))
    direct = diffusion.make_score_fn(p, feat, cfg)(rot, tr, lv)
    tabled = diffusion.make_score_fn(p, feat, cfg, table)(rot, tr, lv)
    np.testing.assert_allclose(tabled, direct, rtol=1e-5, atol=1e-5)
    cfg16 = dataclasses.replace(cfg, compute_dtype="bfloat16")
    low = diffusion.make_score_fn(p, feat, cfg16, table)(rot, tr, lv)
    assert low.dtype == jnp.float32
    rel = float(jnp.linalg.norm(low - direct) / jnp.linalg.norm(direct))
    assert 0 < rel < 3e-2, rel


# --------------------------------------------------------------------------- local geometry (local_k)


def _jittered(p, key, scale=0.05):
    """Parameters with every leaf moved off its init (zero-init layers included)."""
    leaves, tree = jax.tree_util.tree_flatten(p)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(tree, [a + scale * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)])


def test_local_geometry_is_the_k_nearest_cloud_points():
    cloud = _cloud(jax.random.PRNGKey(1), 200)
    xg = 0.3 * jax.random.normal(jax.random.PRNGKey(2), (4, 5, 3))
    f = jax.jit(lambda c, x: model.local_geometry(c, x, 3))(cloud, xg)
    chex.assert_shape(f, (4, 5, 12))
    c, x = np.asarray(cloud), np.asarray(xg)
    d = np.linalg.norm(c[None, None] - x[:, :, None], axis=-1)  # (4, 5, 200)
    near = np.argsort(d, -1)[..., :3]
    np.testing.assert_allclose(np.asarray(f[..., 9:]), np.take_along_axis(d, near, -1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(f[..., :9]).reshape(4, 5, 3, 3), c[near] - x[:, :, None], atol=1e-5)
    # one cloud per grasp gives the same as the shared cloud
    fb = model.local_geometry(jnp.broadcast_to(cloud, (4, 200, 3)), xg, 3)
    np.testing.assert_allclose(np.asarray(fb), np.asarray(f), atol=1e-6)


def test_local_model_starts_as_its_base_and_reads_the_surface_near_the_gripper():
    base_cfg, cfg = model.small_config(), model.small_config(local_k=4)
    base = _jittered(model.init(jax.random.PRNGKey(0), base_cfg), jax.random.PRNGKey(9))
    p = model.init_from(jax.random.PRNGKey(1), base, cfg)
    cloud = _cloud(jax.random.PRNGKey(3))
    rot = se3.random_rotation(jax.random.PRNGKey(4), (3,))
    trans = 0.2 * jax.random.normal(jax.random.PRNGKey(5), (3, 3))
    t = jnp.full((3,), 0.3)
    encode = {c: jax.jit(lambda pp, cl, c=c: model.encode_object(pp, cl, c)) for c in (base_cfg, cfg)}
    apply = {c: jax.jit(lambda pp, code, c=c: model.apply(pp, code, rot, trans, t, c)) for c in (base_cfg, cfg)}
    run = lambda pp, cl, c: apply[c](pp, encode[c](pp, cl))  # noqa: E731
    out_base = run(base, cloud, base_cfg)
    np.testing.assert_allclose(np.asarray(run(p, cloud, cfg)), np.asarray(out_base), atol=1e-6)
    # with trained (non-zero) local layers the output follows the points next to the gripper
    p = {**p, "local": _jittered(p["local"], jax.random.PRNGKey(6), 0.3)}
    xg = jnp.einsum("bij,gj->bgi", rot, jnp.asarray(gripper.gripper_points(cfg.num_points) * cfg.trans_scale,
                                                     jnp.float32)) + trans[:, None]
    d = jnp.min(jnp.linalg.norm(cloud[:, None, None] - xg[None], axis=-1), axis=(1, 2))  # (N,) to the nearest gripper point
    code = encode[cfg](p, cloud)
    with_cloud = lambda c: apply[cfg](p, {**code, "cloud": c})  # noqa: E731  f_o held fixed
    out = with_cloud(cloud)
    np.testing.assert_allclose(np.asarray(out), np.asarray(run(p, cloud, cfg)), atol=1e-6)
    assert not np.allclose(np.asarray(out), np.asarray(out_base), atol=1e-4)
    shift = jnp.array([0.05, -0.05, 0.05])
    # a point next to a gripper point changes the output; the farthest point (no gripper point's neighbour) does not
    assert float(jnp.max(jnp.abs(with_cloud(cloud.at[jnp.argmin(d)].add(shift)) - out))) > 1e-4
    np.testing.assert_allclose(np.asarray(with_cloud(cloud.at[jnp.argmax(d)].add(shift))), np.asarray(out), atol=1e-6)


def test_local_k_config_errors():
    with pytest.raises(ValueError, match="backbone='dit'"):
        model.small_config(backbone="mlp", local_k=4)
    with pytest.raises(ValueError, match="Pallas"):
        model.small_config(local_k=4, kernel="pallas")
    with pytest.raises(ValueError, match="local_k must be"):
        model.small_config(local_k=-1)
