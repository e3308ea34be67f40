"""Partial-view augmentation (hgd_jax.perception.partial_views): the output is a subset of the
input cloud, back faces and occluded points are never kept, p = 0 is the identity; the batch
samplers draw it (one process equals the replicated sampler); experiments.train --partial-views
and --init-params."""
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.data.dataset import DatasetWriter, ObjectRecord
from hgd_jax.perception import partial_views as pv
from hgd_jax.train import checkpoint
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training


def _sphere(n=512, radius=0.05, seed=0):
    """Points uniform on a sphere (object frame, metres) and their outward normals."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (radius * d).astype(np.float32), d.astype(np.float32)


def _plate(n_side, half, z, normal_z, seed=0):
    """A square plate of n_side^2 jittered points at height z (metres), normals (0, 0, normal_z)."""
    rng = np.random.default_rng(seed)
    g = (np.arange(n_side) + 0.5) / n_side * 2 * half - half
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], -1) + rng.normal(scale=half / n_side / 4, size=(x.size, 3))
    p[:, 2] = z
    return p.astype(np.float32), np.tile(np.array([0.0, 0.0, normal_z], np.float32), (len(p), 1))


@pytest.fixture(scope="module")
def sphere():
    return _sphere()


_VIEWS = jax.jit(jax.vmap(pv.view_indices, in_axes=(None, 0, None, None)), static_argnums=2)
_MASKS = jax.jit(jax.vmap(pv.visible_mask, in_axes=(None, 0, None)))


def _views(pts, nrm, num_points, seeds):
    """view_indices of the cloud for several keys (one compiled, vmapped call)."""
    return _VIEWS(pts, jax.vmap(jax.random.PRNGKey)(jnp.arange(seeds)), num_points, nrm)


def test_view_is_a_subset_of_the_input_and_deterministic(sphere):
    pts, nrm = (jnp.asarray(a) for a in sphere)
    views = _views(pts, nrm, 300, 4)
    again = _views(pts, nrm, 300, 4)
    chex.assert_trees_all_equal(views, again)
    for index, vis in zip(np.asarray(views.index), np.asarray(views.visible)):
        out = np.asarray(pts)[index]
        assert out.shape == (300, 3)
        # every output point is exactly one of the input points, and one the camera sees
        assert np.abs(out[:, None] - np.asarray(pts)[None]).max(-1).min(-1).max() == 0.0
        assert vis[index].all()
        k = int(vis.sum())
        assert 150 < k < 300  # about half the sphere faces the camera
        # every visible point once (without replacement), then again in the same order
        assert len(np.unique(index[:k])) == k and np.array_equal(index[k:], index[:300 - k])


def test_point_facing_away_from_the_camera_is_never_kept(sphere):
    pts, nrm = (jnp.asarray(a) for a in sphere)
    views = _views(pts, nrm, 256, 8)
    for index, eye in zip(np.asarray(views.index), np.asarray(views.eye)):
        p, n = np.asarray(pts)[index], np.asarray(nrm)[index]
        assert np.all(np.einsum("mc,mc->m", n, eye - p) > 0)
    # without normals the depth buffer alone hides the far side (but for a few points behind
    # gaps between the sparse front points) and keeps the near side
    vis = np.asarray(_MASKS(pts, views.eye, pts.mean(0)))
    to_eye = np.asarray(views.eye)[:, None] - np.asarray(pts)[None]
    cos = np.einsum("mc,kmc->km", np.asarray(nrm), to_eye / np.linalg.norm(to_eye, axis=-1, keepdims=True))
    assert vis[cos < -0.35].mean() < 0.1 and vis[cos > 0.35].mean() > 0.95
    # a plate whose normals point away from a camera in front of it: nothing is seen
    plate, up = _plate(16, 0.04, 0.0, -1.0)
    eye = jnp.array([0.01, -0.02, 0.6])
    assert not np.asarray(pv.visible_mask(jnp.asarray(plate), eye, jnp.zeros(3), jnp.asarray(up))).any()


def test_depth_buffer_hides_a_plate_behind_another():
    front, nf = _plate(24, 0.05, 0.02, 1.0, seed=1)
    back, nb = _plate(16, 0.03, -0.02, 1.0, seed=2)  # smaller, 4 cm behind: entirely covered
    pts, nrm = np.concatenate([front, back]), np.concatenate([nf, nb])
    eye = jnp.array([0.0, 0.0, 0.6])
    for normals in (None, jnp.asarray(nrm)):
        vis = np.asarray(pv.visible_mask(jnp.asarray(pts), eye, jnp.zeros(3), normals))
        assert vis[:len(front)].all() and not vis[len(front):].any()
    # seen from the side of the stack the back plate shows
    side = np.asarray(pv.visible_mask(jnp.asarray(pts), jnp.array([0.6, 0.0, -0.02]), jnp.zeros(3)))
    assert side[len(front):].any()


def test_zero_probability_is_the_identity_and_one_always_views(sphere):
    pts, nrm = sphere
    clouds = jnp.asarray(np.stack([pts, pts[::-1], pts * 2]))
    normals = jnp.asarray(np.stack([nrm, nrm[::-1], nrm]))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    fn = jax.jit(pv.partial_views, static_argnums=3)
    chex.assert_trees_all_equal(fn(clouds, keys, 0.0, 512, normals), clouds)
    chex.assert_trees_all_equal(fn(clouds, keys, 0.0, 512), clouds)
    viewed = np.asarray(fn(clouds, keys, 1.0, 512, normals))
    for c, v in zip(np.asarray(clouds), viewed):
        # a view of about half the sphere: fewer distinct points than the cloud, all of them its points
        assert len(np.unique(v, axis=0)) < 300
        assert np.abs(v[:, None] - c[None]).max(-1).min(-1).max() == 0.0
    with pytest.raises(ValueError, match="one key per object"):
        pv.partial_views(clouds, keys[:2], 0.5, 512)
    with pytest.raises(ValueError, match="num_points"):
        pv.view_indices(clouds[0], keys[0], 600)
    with pytest.raises(ValueError, match="distance"):
        pv.default_knobs(distance_min=0.0)
    with pytest.raises(ValueError, match="partial_views"):
        training.TrainConfig(partial_views=1.5)


def _sphere_records(n=3):
    recs = []
    for i in range(n):
        pts, nrm = _sphere(96, 0.03 + 0.01 * i, seed=i)
        rot = np.asarray(se3.random_rotation(jax.random.PRNGKey(i), (8,)))
        g = np.tile(np.eye(4, dtype=np.float32), (8, 1, 1))
        g[:, :3, :3] = rot
        g[:, :3, 3] = 0.1 * rot[:, :3, 2]
        recs.append(ObjectRecord(name=f"ball_{i}", category="ball", cloud=pts, grasps=g, success=np.ones(8, bool),
                                 cloud_normals=nrm))
    return recs


def test_batch_samplers_draw_views_of_the_stored_clouds():
    recs = _sphere_records()
    ds = trainer.to_device_dataset(recs, max_grasps=8, cloud_points=96, with_normals=True)
    assert trainer.to_device_dataset(recs, max_grasps=8, cloud_points=96).normals is None
    # the normals stay on their points: on a sphere a point's normal is its direction
    c, n = np.asarray(ds.clouds), np.asarray(ds.normals)
    np.testing.assert_allclose(c / np.linalg.norm(c, axis=-1, keepdims=True), n, atol=1e-5)
    key = jax.random.PRNGKey(5)
    batch = jax.jit(trainer.make_batch_sampler(ds, 6, 3, 64, partial_views=0.5))(key)
    viewed = 0
    for cloud, grasp in zip(np.asarray(batch["cloud"]), np.asarray(batch["grasps"])):
        obj = int(np.argmin([np.abs(grasp[0] - r.successes()).max(axis=(1, 2)).min() for r in recs]))
        stored = np.asarray(ds.clouds[obj])
        assert np.abs(cloud[:, None] - stored[None]).max(-1).min(-1).max() == 0.0
        distinct = len(np.unique(cloud, axis=0))
        assert distinct == 64 or distinct < 60  # the full cloud's 64 points, or about half a sphere of 96
        viewed += distinct < 64
    assert 0 < viewed < 6
    # one process: the process path draws the same batch as the replicated sampler
    mesh = trainer.process_mesh(jax.devices()[:1])
    data = trainer.process_dataset(ds, mesh)
    got = jax.jit(trainer.make_process_batch_sampler(6, 3, 64, mesh, partial_views=0.5))(data, key)
    chex.assert_trees_all_equal(got, batch)


def test_process_train_draws_views_only_when_asked():
    ds = trainer.to_device_dataset(_sphere_records(), max_grasps=8, cloud_points=96, with_normals=True)
    mesh = trainer.process_mesh(jax.devices()[:1])
    data = trainer.process_dataset(ds, mesh)
    from experiments import train
    cfg = train.model_config("tiny", "dit", "float32")
    programs = {}
    for p in (0.0, 0.5):
        tcfg = training.TrainConfig(partial_views=p)
        opt = training.make_optimizer(tcfg)
        state = jax.eval_shape(lambda: training.init_state(jax.random.PRNGKey(0), cfg, opt))
        run = trainer.make_process_train(cfg, tcfg, opt, 2, 3, 32, 1, mesh)
        programs[p] = str(jax.make_jaxpr(run)(state, data, jax.random.PRNGKey(1)))
    # the depth buffer (a scatter-min) is in the training program only with partial views
    assert "scatter-min" not in programs[0.0] and "scatter-min" in programs[0.5]


def _random_params(cfg, seed=0):
    """Parameters of the model ``cfg`` (random numbers of the right shapes, NumPy)."""
    from hgd_jax.nn import score_network as model_lib
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: model_lib.init(jax.random.PRNGKey(0), cfg))
    return jax.tree_util.tree_map(lambda s: (0.1 * rng.normal(size=s.shape)).astype(s.dtype), shapes)


def _sphere_dataset(tmp_path) -> str:
    """The sphere records written as a dataset folder under tmp_path; its path."""
    data = str(tmp_path / "data")
    w = DatasetWriter(data, {"source": "test"})
    for r in _sphere_records():
        w.add(r)
    return data


def test_train_cli_partial_views_and_init_params(tmp_path):
    from experiments import train
    data = _sphere_dataset(tmp_path)
    init = str(tmp_path / "init.npz")
    cfg = train.model_config("tiny", "dit", "float32")
    params = _random_params(cfg)
    checkpoint.save_params(init, params, cfg, meta={"step": 7, "data": "elsewhere"})
    out = str(tmp_path / "run")
    common = ["--config", "tiny", "--data", data, "--no-plot", "--init-params", init, "--out", out]
    # zero steps: the exported parameters are the initial ones, and the run records where they came from
    assert train.main(common + ["--steps", "0", "--partial-views", "0.5"]) == 0
    got, _, meta = checkpoint.load_params(os.path.join(out, "params.npz"))
    chex.assert_trees_all_equal(got, params)
    assert meta["init_params"]["file"] == init and meta["init_params"]["step"] == 7
    assert meta["init_params"]["data"] == "elsewhere" and len(meta["init_params"]["sha256"]) == 64
    assert meta["partial_views"] == {"prob": 0.5, "normals": True}
    _, _, _, tcfg, _ = trainer.load_train_state(os.path.join(out, "state.npz"), training.make_optimizer())
    assert tcfg.partial_views == 0.5
    with pytest.raises(SystemExit, match="partial-views 0.5"):  # a resume keeps the run's probability
        train.main(common + ["--steps", "4", "--resume"])
    small = train.model_config("small", "dit", "float32")
    checkpoint.save_params(init, _random_params(small), small)
    with pytest.raises(SystemExit, match="is not this run's"):
        train.main(common + ["--steps", "0", "--overwrite"])


def test_train_cli_local_k_from_a_model_without_it(tmp_path):
    """--local-k with --init-params of the same network without local geometry: the run starts
    as that network (same outputs), its new layers exported; a local model of another k is refused."""
    from experiments import train
    from hgd_jax.nn import score_network as model_lib
    data = _sphere_dataset(tmp_path)
    init = str(tmp_path / "init.npz")
    base_cfg = train.model_config("tiny", "dit", "float32")
    base = _random_params(base_cfg)
    checkpoint.save_params(init, base, base_cfg)
    out = str(tmp_path / "run")
    common = ["--config", "tiny", "--data", data, "--no-plot", "--init-params", init, "--out", out]
    assert train.main(common + ["--steps", "0", "--local-k", "3"]) == 0
    got, cfg, _ = checkpoint.load_params(os.path.join(out, "params.npz"))
    assert cfg.local_k == 3 and "local" in got
    chex.assert_trees_all_equal({k: v for k, v in got.items() if k != "local"}, base)
    cloud = jnp.asarray(np.random.default_rng(0).normal(size=(64, 3)) * 0.3, jnp.float32)
    rot, trans, t = jnp.broadcast_to(jnp.eye(3), (2, 3, 3)), jnp.array([[0.1, 0.0, 0.2], [0.0, -0.3, 0.1]]), 0.4
    out_local = model_lib.apply(got, model_lib.encode_object(got, cloud, cfg), rot, trans, t, cfg)
    out_base = model_lib.apply(base, model_lib.encode_object(base, cloud, base_cfg), rot, trans, t, base_cfg)
    np.testing.assert_allclose(np.asarray(out_local), np.asarray(out_base), atol=1e-6)
    assert float(jnp.max(jnp.abs(out_base))) > 0  # the comparison is not of two zero outputs
    checkpoint.save_params(init, got, cfg)  # local_k 3 into a local_k 2 run
    with pytest.raises(SystemExit, match="local-k"):
        train.main(common + ["--steps", "0", "--local-k", "2", "--overwrite"])
