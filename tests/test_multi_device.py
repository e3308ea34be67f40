"""Sharded sampling and the multi-device benchmark on 4 CPU 'devices' (a subprocess with
``--xla_force_host_platform_device_count=4``): the same code the multi-GPU run uses."""
import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(script: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script) % ROOT], env=env, capture_output=True,
                          text=True, timeout=600, cwd=ROOT)


def test_sharded_sampler_matches_vmap_on_one_device_and_rejects_uneven_objects():
    r = _run("""
        import sys
        sys.path.insert(0, %r)
        import jax, jax.numpy as jnp, numpy as np, pytest
        from tests.test_trainer import TINY
        from hgd_jax import se3
        from hgd_jax.diffusion import guidance
        from hgd_jax.nn import score_network as model
        from hgd_jax.diffusion import langevin as sampler
        from hgd_jax.diffusion import grasp_sampler as sampling
        from hgd_jax.train import loop as trainer
        assert jax.device_count() == 4
        sc = sampler.SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2)
        params = model.init(jax.random.PRNGKey(0), TINY)
        # non-zero output layers so the score matters (a fresh model outputs exactly zero)
        params = jax.tree_util.tree_map(lambda x: x + 0.05, params)
        n_obj, g = 8, 3
        clouds = jax.random.normal(jax.random.PRNGKey(1), (n_obj, 40, 3)) * 0.05
        keys = jax.random.split(jax.random.PRNGKey(2), n_obj)
        tgt = guidance.GraspTarget(0.01 * jnp.ones((n_obj, 3)), se3.random_rotation(jax.random.PRNGKey(3), (n_obj,)))
        args = (params, clouds, keys, sampler.default_knobs(), tgt, guidance.default_knobs(), jnp.eye(4))
        ref = jax.jit(jax.vmap(sampling.make_grasp_sampler(TINY, sc, g),
                               in_axes=(None, 0, 0, None, 0, None, None)))(*args)
        fn = sampling.make_sharded_sampler(TINY, sc, g, trainer.data_mesh())
        out = fn(*args)
        assert out.shape == (n_obj, g, 4, 4) and len(out.sharding.device_set) == 4
        assert np.all(np.isfinite(np.asarray(out)))
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-4)
        assert not np.allclose(np.asarray(out[0]), np.asarray(out[1]))  # objects really differ
        with pytest.raises(ValueError, match="multiple of the 4 devices"):
            fn(params, clouds[:6], keys[:6], sampler.default_knobs(),
               jax.tree_util.tree_map(lambda x: x[:6], tgt), guidance.default_knobs(), jnp.eye(4))
        print("OK")
    """)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr


def test_multi_gpu_benchmark_runs_on_4_cpu_devices_and_loss_curves_agree(tmp_path):
    out = str(tmp_path / "mg.json")
    r = _run("""
        import sys, json
        sys.path.insert(0, %r)
        from benchmarks import multi_gpu
        # one device count keeps the compiles few; the loss curve still runs on 1 and on 4 devices
        assert multi_gpu.main(["--small", "--devices", "4", "--repeats", "1", "--out", sys.argv[1]]) == 0
        d = json.load(open(sys.argv[1]))
        assert [r["devices"] for r in d["train"]] == [4] and [r["devices"] for r in d["sample"]] == [4]
        assert d["train"][0]["global_objects"] == 4 * 2 and d["loss_curve"]["devices"] == 4  # 2 objects per device
        assert len(d["loss_curve"]["loss_1"]) == len(d["loss_curve"]["loss_n"]) == d["loss_curve"]["steps"]
        assert d["loss_curve"]["max_abs_diff"] < 1e-4, d["loss_curve"]
        print("OK")
    """.replace('sys.argv[1]', repr(out)))
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
