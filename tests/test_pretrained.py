"""The shipped checkpoints load, match their configs and sample finite rigid grasps."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hgd_jax
from hgd_jax import se3
from hgd_jax.diffusion import langevin as sampler
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.objects import make_object, sample_surface


@pytest.mark.parametrize("name", ["dit", "mlp", "dit-world", "dit-small", "mlp-small"])
def test_shipped_checkpoint_loads_and_samples(name):
    params, cfg, meta = hgd_jax.load_pretrained(name)
    backbone = name.split("-")[0]
    assert cfg.backbone == backbone and meta["ema"] is True and meta["step"] > 0
    paper_size = (cfg.width, cfg.depth, cfg.num_points, cfg.vn.knn) == (128, 4, 30, 16)
    assert paper_size != name.endswith("-small"), (name, cfg)  # the default is the paper-size model
    cloud = sample_surface(make_object("hammer", 2_000_000), 256).points
    poses = sampling.sample_grasps(params, cloud, jax.random.PRNGKey(0), model_cfg=cfg,
                                   sampler_cfg=sampler.small_sampler_config(), num_grasps=4)
    chex.assert_shape(poses, (4, 4, 4))
    chex.assert_tree_all_finite(poses)
    assert bool(jnp.all(se3.is_rigid(poses)))
    # a trained network is not the zero network of a fresh init
    leaves = jax.tree_util.tree_leaves(params["final" if backbone == "dit" else "mlp"])
    assert max(float(np.abs(np.asarray(x)).max()) for x in leaves) > 0


def test_parameter_files_record_the_world_version_and_the_data_manifest_hash(tmp_path, monkeypatch):
    import hashlib
    import json

    from hgd_jax.nn import score_network as model_lib
    from hgd_jax.train import checkpoint, pretrained
    from hgd_jax.train import loop as trainer
    from hgd_jax.train import step as training
    for name in pretrained.FILES:  # every shipped file answers both keys (None: not recorded)
        meta = hgd_jax.load_pretrained(name)[2]
        assert set(checkpoint.PROVENANCE_KEYS) <= set(meta), name
    world = hgd_jax.load_pretrained("dit-world")[2]  # trained on world shards: both recorded
    assert world["world_version"] == "1" and len(world["data_manifest_sha256"]) == 64
    assert world["labels"]["trained_objects"] > 1000 and world["init_params"]["step"] > 0
    # a parameter file exported from a run on labelled world shards carries them back through load_pretrained
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "manifest.json").write_text(json.dumps({"format": "hgd-jax-label-manifest", "world_version": "1"}))
    cfg = model_lib.small_config(width=16, depth=1, num_heads=2, num_points=6, time_freq_dim=16,
                                 vn=model_lib.vn_pointnet.VNConfig(hidden=8, latent=6, knn=4))
    tcfg = training.TrainConfig()
    opt = training.make_optimizer(tcfg)
    state = training.init_state(jax.random.PRNGKey(0), cfg, opt)
    trainer.save_train_state(str(tmp_path / "state.npz"), state, jax.random.PRNGKey(1), cfg, tcfg,
                             {"data_hash": "c", **trainer.data_provenance(labels)})
    monkeypatch.setattr(pretrained, "ASSETS", str(tmp_path))
    trainer.export_params(str(tmp_path / "state.npz"), pretrained.pretrained_path("dit"), opt)
    params, cfg2, meta = hgd_jax.load_pretrained("dit")
    assert cfg2 == cfg and meta["world_version"] == "1" and meta["data_hash"] == "c"
    assert meta["data_manifest_sha256"] == hashlib.sha256((labels / "manifest.json").read_bytes()).hexdigest()


def test_unknown_backbone_is_rejected():
    with pytest.raises(ValueError, match="backbone"):
        hgd_jax.load_pretrained("cnn")


@pytest.mark.parametrize("name", ["dit", "mlp", "dit-world", "dit-small", "mlp-small"])
def test_shipped_checkpoint_is_at_most_20_mb(name):
    import os
    assert os.path.getsize(hgd_jax.pretrained_path(name)) <= 20 * 2**20


# Simulated-success floor of the shipped checkpoints: unguided grasps (the paper's sampler,
# 70 x 2 + 50 steps) on four procedural test-split objects, checked by the simulator's
# protocol.  Measured on the 2-core CPU with
#   python -c "import tests.test_pretrained as t; print(t._success_rate('dit-small', 32), t._success_rate('dit', 16))"
# dit-small: 0.742 (95 / 128: mug 0.66, hammer 1.0, can 1.0, bottle 0.31); dit: 0.938 (60 / 64);
# a freshly initialised network (zero score): 0.0 (every grasp misses the object).
# Sampling and check are deterministic on the CPU; the floors are about half the measured
# rates, so a broken checkpoint, sampler or grasp convention fails.  The check is
# hgd_jax.sim.reference_check, the same protocol as the MJX GraspChecker in plain MuJoCo
# (the two agree on 96-98 % of grasps, docs/sim.md): on the CPU it checks these grasps in
# ~8 s, where the MJX checker's compile alone takes minutes.
SUCCESS_FLOOR = {"dit-small": (32, 0.35), "dit": (16, 0.45)}  # grasps per object, floor
FLOOR_OBJECTS = ("mug", "hammer", "can", "bottle")


def _success_rate(name: str, grasps_per_object: int) -> float:
    from hgd_jax import sim
    params, cfg, meta = hgd_jax.load_pretrained(name)
    points = meta["sizes"]["points"]  # the training cloud size: 256 (small), 1024 (paper size)
    outcomes = []
    for i, category in enumerate(FLOOR_OBJECTS):
        obj = make_object(category, 2_000_000)  # the first test-split instance
        cloud = sample_surface(obj, points, seed=i).points
        poses = sampling.sample_grasps(params, cloud, jax.random.PRNGKey(i), model_cfg=cfg,
                                       sampler_cfg=sampler.SamplerConfig(), num_grasps=grasps_per_object)
        outcomes.append(np.asarray(sim.reference_check(obj, np.asarray(poses)).outcome))
    return float(np.mean(np.concatenate(outcomes) == sim.SUCCESS))


@pytest.mark.parametrize("name", sorted(SUCCESS_FLOOR))
def test_shipped_checkpoint_grasps_in_simulation(name):
    grasps, floor = SUCCESS_FLOOR[name]
    rate = _success_rate(name, grasps)
    assert rate >= floor, f"{name}: simulated success {rate:.3f} < floor {floor} (measured 0.742 / 0.938)"
