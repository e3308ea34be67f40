"""Training loop: exact resume, data-parallel == single device, the one-process batch of the
process path, checkpoint files and what data they record, CLI."""
import os
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.train import checkpoint
from hgd_jax.nn import score_network as model
from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training
from hgd_jax.data.dataset import DatasetWriter, ObjectRecord

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = model.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16,
                          vn=model.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))


def _records(n=4, seed=0):
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(n):
        cloud = rng.exponential(size=(96, 3)).astype(np.float32) * 0.03
        rot = np.asarray(se3.random_rotation(jax.random.PRNGKey(i), (10,)))
        g = np.tile(np.eye(4, dtype=np.float32), (10, 1, 1))
        g[:, :3, :3] = rot
        g[:, :3, 3] = rng.normal(size=(10, 3)) * 0.05
        recs.append(ObjectRecord(name=f"toy_{i}", category="toy", cloud=cloud, grasps=g,
                                 success=np.arange(10) % 3 != 0))
    return recs


def _setup(seed=0):
    ds = trainer.to_device_dataset(_records(), max_grasps=16, cloud_points=96)
    tcfg = training.TrainConfig(learning_rate=1e-3, ema_decay=0.9)
    opt = training.make_optimizer(tcfg)
    sample = trainer.make_batch_sampler(ds, 2, 4, 32)
    k_init, base = jax.random.split(jax.random.PRNGKey(seed))
    return ds, tcfg, opt, sample, training.init_state(k_init, TINY, opt), base


def test_device_dataset_keeps_only_successes_and_batches_draw_real_grasps():
    recs = _records()
    ds = trainer.to_device_dataset(recs, max_grasps=16, cloud_points=96)
    assert ds.grasps.shape == (4, 16, 4, 4) and list(np.asarray(ds.counts)) == [r.num_success for r in recs]
    batch = trainer.make_batch_sampler(ds, 3, 50, 32)(jax.random.PRNGKey(0))
    chex.assert_shape(batch["cloud"], (3, 32, 3))
    goods = np.concatenate([r.successes() for r in recs])
    flat = np.asarray(batch["grasps"]).reshape(-1, 4, 4)
    # every drawn grasp is one of the successful ones (never padding, never a failure)
    d = np.abs(flat[:, None] - goods[None]).reshape(len(flat), len(goods), -1).max(-1).min(-1)
    assert d.max() < 1e-6


def test_resume_continues_exactly(tmp_path):
    ds, tcfg, opt, sample, state0, base = _setup()
    mesh = trainer.data_mesh(jax.devices()[:1])
    run2 = trainer.make_parallel_train(TINY, tcfg, opt, sample, 2, mesh)
    s_a, _ = run2(trainer.replicate(state0, mesh), base)
    s_a, m_a = run2(s_a, base)  # 4 steps straight
    _, _, _, _, state0, base = _setup()  # fresh copies (the step donates its input)
    s_b, _ = run2(trainer.replicate(state0, mesh), base)
    path = str(tmp_path / "state.npz")
    trainer.save_train_state(path, s_b, base, TINY, tcfg, {"data_hash": "x"})
    s_c, key_c, cfg_c, tcfg_c, rec = trainer.load_train_state(path, opt)
    assert cfg_c == TINY and tcfg_c == tcfg and rec["step"] == 2 and rec["extra"]["data_hash"] == "x"
    s_c, m_c = run2(trainer.replicate(s_c, mesh), trainer.replicate(key_c, mesh))
    assert int(s_c.step) == int(s_a.step) == 4
    chex.assert_trees_all_close(s_c.params, s_a.params, atol=1e-6)
    chex.assert_trees_all_close(s_c.ema_params, s_a.ema_params, atol=1e-6)
    np.testing.assert_allclose(m_c["loss"], m_a["loss"], atol=1e-6)
    # the exported parameter file carries the EMA weights
    out = str(tmp_path / "params.npz")
    trainer.export_params(path, out, opt)
    p, cfg, meta = checkpoint.load_params(out)
    chex.assert_trees_all_close(p, s_b.ema_params, atol=0)
    assert meta["step"] == 2 and meta["ema"] is True


def test_no_tmp_files_left_and_foreign_file_rejected(tmp_path):
    ds, tcfg, opt, sample, state0, base = _setup()
    path = str(tmp_path / "state.npz")
    trainer.save_train_state(path, state0, base, TINY, tcfg)
    assert os.listdir(tmp_path) == ["state.npz"]
    checkpoint.save_params(str(tmp_path / "p.npz"), state0.params, TINY)
    with pytest.raises(ValueError, match="not a readable hgd-jax training checkpoint"):
        trainer.load_train_state(str(tmp_path / "p.npz"), opt)


def test_data_parallel_on_4_cpu_devices_matches_one_device():
    script = textwrap.dedent("""
        import os, sys
        import jax, numpy as np
        sys.path.insert(0, %r)
        from tests.test_trainer import _setup, TINY
        from hgd_jax.train import loop as trainer
        assert jax.device_count() == 4, jax.devices()
        out = {}
        # one device, the replicated sampler; four devices, the process path experiments.train
        # runs (one process: the same batches, each device gathering its own rows)
        for n in (1, 4):
            ds, tcfg, opt, _, state0, base = _setup()
            if n == 1:
                mesh = trainer.data_mesh(jax.devices()[:1])
                run = trainer.make_parallel_train(TINY, tcfg, opt, trainer.make_batch_sampler(ds, 4, 4, 32), 3, mesh)
                s, m = run(trainer.replicate(state0, mesh), trainer.replicate(base, mesh))
            else:
                mesh = trainer.process_mesh()
                assert dict(mesh.shape) == {"hosts": 1, "local": 4}
                run = trainer.make_process_train(TINY, tcfg, opt, 4, 4, 32, 3, mesh)
                s, m = run(trainer.replicate(state0, mesh), trainer.process_dataset(ds, mesh),
                           trainer.replicate(base, mesh))
            out[n] = (np.asarray(m["loss"]), jax.tree_util.tree_leaves(jax.device_get(s.params)))
        np.testing.assert_allclose(out[4][0], out[1][0], rtol=1e-4, atol=1e-5)
        for a, b in zip(out[4][1], out[1][1]):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
        print("OK", out[1][0])
    """ % ROOT)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr


def test_one_process_batch_sampler_draws_the_replicated_samplers_batch():
    ds = trainer.to_device_dataset(_records(), max_grasps=16, cloud_points=96)
    mesh = trainer.process_mesh(jax.devices()[:1])
    data = trainer.process_dataset(ds, mesh)
    assert data.clouds.shape == (1, 4, 96, 3) and np.asarray(data.num_objects).tolist() == [4]
    key = jax.random.PRNGKey(3)
    got = jax.jit(trainer.make_process_batch_sampler(3, 5, 32, mesh))(data, key)
    want = trainer.make_batch_sampler(ds, 3, 5, 32)(key)
    chex.assert_trees_all_equal(got, want)
    with pytest.raises(ValueError, match="stored cloud size"):
        jax.jit(trainer.make_process_batch_sampler(3, 5, 97, mesh))(data, key)


def test_data_provenance_reads_dataset_and_label_manifests(tmp_path):
    import hashlib
    import json
    assert trainer.data_provenance(None) == {"world_version": None, "data_manifest_sha256": None}
    assert trainer.data_provenance(tmp_path) == {"world_version": None, "data_manifest_sha256": None}
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "manifest.json").write_text(json.dumps({"format": "hgd-jax-label-manifest", "world": "world",
                                                      "world_version": "1", "shards": []}))
    got = trainer.data_provenance(labels)
    assert got == {"world_version": "1",
                   "data_manifest_sha256": hashlib.sha256((labels / "manifest.json").read_bytes()).hexdigest()}
    (labels / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json"):
        trainer.data_provenance(labels)


def test_train_cli_runs_and_resumes(tmp_path):
    from experiments import train
    data = str(tmp_path / "data")
    w = DatasetWriter(data, {"source": "test", "world_version": "7"})
    for r in _records():
        w.add(r)
    common = ["--data", data, "--batch-objects", "2", "--grasps-per-object", "4", "--points", "32",
              "--steps-per-call", "2", "--no-plot", "--out", str(tmp_path / "run")]
    assert train.main(common + ["--steps", "2"]) == 0
    with pytest.raises(SystemExit, match="holds a run"):  # a second plain run may not erase the first
        train.main(common + ["--steps", "4"])
    assert train.main(common + ["--steps", "4", "--resume"]) == 0
    log = np.genfromtxt(str(tmp_path / "run" / "log.csv"), delimiter=",", names=True)
    assert list(log["step"]) == [2, 4] and np.all(np.isfinite(log["loss"]))
    assert log["wall_s"][1] > log["wall_s"][0]  # the resumed call's wall time goes on from the first's
    p, cfg, meta = checkpoint.load_params(str(tmp_path / "run" / "params.npz"))
    assert meta["step"] == 4
    # the parameter file records what it was trained on: the world's version and the manifest's sha256
    import hashlib
    assert meta["world_version"] == "7"
    assert meta["data_manifest_sha256"] == hashlib.sha256(open(os.path.join(data, "manifest.json"), "rb").read()
                                                          ).hexdigest()
