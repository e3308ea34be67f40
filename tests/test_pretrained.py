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


@pytest.mark.parametrize("name", ["dit", "mlp", "dit-small", "mlp-small"])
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


def test_unknown_backbone_is_rejected():
    with pytest.raises(ValueError, match="backbone"):
        hgd_jax.load_pretrained("cnn")


@pytest.mark.parametrize("name", ["dit", "mlp", "dit-small", "mlp-small"])
def test_shipped_checkpoint_is_at_most_20_mb(name):
    import os
    assert os.path.getsize(hgd_jax.pretrained_path(name)) <= 20 * 2**20
