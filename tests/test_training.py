"""DSM training: the loss falls on a toy distribution and the trained sampler finds its modes."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import se3
from hgd_jax.train import checkpoint
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.nn import score_network as model
from hgd_jax.diffusion import langevin as sampler
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.train import step as training

CFG = model.small_config()
TCFG = training.TrainConfig(learning_rate=2e-3, ema_decay=0.99)


def _toy():
    x = jax.random.exponential(jax.random.PRNGKey(0), (128, 3)) * 0.03
    cloud = x - x.mean(0)
    modes = se3.make_pose(se3.so3_exp(jnp.array([[0, 0, 0.0], [2.0, 0, 0], [0, 1.5, 1.0]])),
                          jnp.array([[0.02, 0, -0.1], [0, 0.05, 0.0], [-0.03, -0.02, 0.04]]))

    def sample_batch(k):
        idx = jax.random.randint(k, (4, 32), 0, 3)
        return {"cloud": jnp.broadcast_to(cloud, (4, 128, 3)), "grasps": modes[idx]}

    return cloud, modes, sample_batch


def test_dsm_loss_is_one_at_init_and_masks_padding():
    cloud, modes, sample_batch = _toy()
    p = model.init(jax.random.PRNGKey(0), CFG)
    batch = sample_batch(jax.random.PRNGKey(1))
    loss, _ = diffusion.dsm_loss(p, batch, jax.random.PRNGKey(2), CFG)
    # a zero network predicts eps = 0, so the loss is E|eps|^2 / 6 = 1
    assert abs(float(loss) - 1.0) < 0.15
    # padded grasps are ignored: garbage under a False mask changes nothing
    mask = jnp.arange(32)[None, :].repeat(4, 0) < 16
    g2 = jnp.where(mask[..., None, None], batch["grasps"], jnp.nan)
    l1, _ = diffusion.dsm_loss(p, dict(batch, mask=mask), jax.random.PRNGKey(2), CFG)
    l2, _ = diffusion.dsm_loss(p, dict(batch, grasps=g2, mask=mask), jax.random.PRNGKey(2), CFG)
    assert np.isfinite(float(l2)) and abs(float(l1) - float(l2)) < 1e-6


def test_multi_step_scan_equals_repeated_single_steps():
    _, _, sample_batch = _toy()
    opt = training.make_optimizer(TCFG)
    step = training.make_train_step(CFG, opt, TCFG)
    st0 = training.init_state(jax.random.PRNGKey(0), CFG, opt)
    st_scan, key_scan, m = jax.jit(training.make_multi_step(step, 3, sample_batch))(st0, jax.random.PRNGKey(7))
    st, key = st0, jax.random.PRNGKey(7)
    jstep = jax.jit(step)
    for _ in range(3):
        key, kb, ks = jax.random.split(key, 3)
        st, _ = jstep(st, sample_batch(kb), ks)
    chex.assert_trees_all_close(st.params, st_scan.params, atol=1e-5)
    assert int(st_scan.step) == 3 and m["loss"].shape == (3,)
    assert np.array_equal(np.asarray(key), np.asarray(key_scan))


@pytest.mark.slow
def test_training_on_toy_poses_then_sampling_finds_them():
    cloud, modes, sample_batch = _toy()
    opt = training.make_optimizer(TCFG)
    step = training.make_train_step(CFG, opt, TCFG)
    run = jax.jit(training.make_multi_step(step, 200, sample_batch))
    st, key = training.init_state(jax.random.PRNGKey(0), CFG, opt), jax.random.PRNGKey(1)
    losses = []
    for _ in range(3):
        st, key, m = run(st, key)
        losses.append(np.asarray(m["loss"]))
    losses = np.concatenate(losses)
    assert losses[-50:].mean() < 0.5 * losses[:20].mean()

    def errors(params):
        out = sampling.sample_grasps(params, cloud, jax.random.PRNGKey(3), model_cfg=CFG, num_grasps=64)
        d_t = jnp.linalg.norm(out[:, None, :3, 3] - modes[None, :, :3, 3], axis=-1)  # (64, 3) m
        d_r = se3.geodesic_distance(out[:, None, :3, :3], modes[None, :, :3, :3])  # (64, 3) rad
        j = jnp.argmin(d_t + 0.05 * d_r, axis=1)
        pick = lambda d: np.take_along_axis(np.asarray(d), np.asarray(j)[:, None], 1)[:, 0]
        return pick(d_t), pick(d_r), np.bincount(np.asarray(j), minlength=3)

    t_err, r_err, counts = errors(st.ema_params)
    t0, r0, _ = errors(model.init(jax.random.PRNGKey(0), CFG))  # untrained: samples from the prior
    assert np.median(t_err) < 0.02 and np.median(r_err) < 0.4, (np.median(t_err), np.median(r_err))
    assert np.median(t0) > 2 * np.median(t_err) and np.median(r0) > 2 * np.median(r_err)
    assert np.all(counts > 0), counts  # every mode is found


def test_param_file_round_trip_and_structure_errors(tmp_path):
    p = model.init(jax.random.PRNGKey(0), CFG)
    path = str(tmp_path / "m.npz")
    checkpoint.save_params(path, p, CFG, meta={"note": "test"})
    p2, cfg2, meta = checkpoint.load_params(path)
    assert cfg2 == CFG and meta == {"note": "test"}
    chex.assert_trees_all_equal(p, p2)
    # numpy-readable, with the config record
    with np.load(path) as z:
        assert str(z["__format__"]) == "hgd-jax-params" and "params/encoder/edge/lin/w" in z.files
    # a file whose config says one thing and whose arrays say another fails clearly
    other = model.init(jax.random.PRNGKey(0), model.small_config(depth=1))
    arrays = checkpoint.flatten(other, "params")
    with np.load(path) as z:
        for k in ("__format__", "__version__", "__config__"):
            arrays[k] = z[k]
    bad = str(tmp_path / "bad.npz")
    checkpoint.save_npz(bad, arrays)
    with pytest.raises(ValueError, match="does not match"):
        checkpoint.load_params(bad)
    with pytest.raises(FileNotFoundError):
        checkpoint.load_params(str(tmp_path / "missing.npz"))
    np.savez(str(tmp_path / "plain.npz"), a=np.zeros(3))
    with pytest.raises(ValueError, match="not a readable hgd-jax parameter file"):
        checkpoint.load_params(str(tmp_path / "plain.npz"))
