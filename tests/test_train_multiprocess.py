"""Data-parallel training over two processes (``jax.distributed`` on localhost, one CPU device
each): the loss and parameters after a few steps equal one process training on the same global
batch, each process holds only its share of the objects, and only process 0 writes files."""
import dataclasses
import os
import socket
import subprocess
import sys
import textwrap

import chex
import jax
import numpy as np

from hgd_jax.train import loop as trainer
from hgd_jax.train import step as training
from tests.test_trainer import TINY as TINY_DIT, _records

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dataclasses.replace(TINY_DIT, backbone="mlp")  # the MLP score network compiles fastest
STEPS, BATCH_OBJECTS, GRASPS, POINTS = 2, 4, 4, 32  # 2 objects of each process's part per step
NUM_RECORDS = 5  # process 0 holds 3 objects, process 1 holds 2: rows of different lengths


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config():
    """TrainConfig, optimiser, initial state (jitted init: one compile instead of many small ones)
    and base key."""
    tcfg = training.TrainConfig(learning_rate=1e-3, ema_decay=0.9)
    opt = training.make_optimizer(tcfg)
    k_init, base = jax.random.split(jax.random.PRNGKey(0))
    return tcfg, opt, jax.jit(lambda k: training.init_state(k, TINY, opt))(k_init), base


def _share(i: int, n: int = 2):
    return trainer.to_device_dataset(trainer.process_share(_records(NUM_RECORDS), i, n), max_grasps=16,
                                     cloud_points=96)


def reference(state, base, opt, tcfg):
    """One process on one device, the same global batch spelled out: part p drawn from process
    p's objects by :func:`make_batch_sampler` with ``fold_in(kb, p)``, the noise from ``ks``."""
    parts = [trainer.make_batch_sampler(_share(p), BATCH_OBJECTS // 2, GRASPS, POINTS) for p in (0, 1)]
    step = training.make_train_step(TINY, opt, tcfg)

    def body(state, s):
        kb, ks = jax.random.split(jax.random.fold_in(base, s))
        halves = [parts[p](jax.random.fold_in(kb, p)) for p in (0, 1)]
        return step(state, jax.tree_util.tree_map(lambda a, b: jax.numpy.concatenate([a, b]), *halves), ks)

    return jax.jit(lambda st: jax.lax.scan(body, st, jax.numpy.arange(STEPS)))(state)


# Each process: join, train STEPS steps on its share, save (only process 0 writes); process 0
# then also runs the one-process reference on its own device and saves it for the comparison.
SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, %(root)r)
    import jax, numpy as np
    from hgd_jax.train import loop as trainer
    pid = int(sys.argv[1])
    assert trainer.init_distributed("127.0.0.1:%(port)d", 2, pid) == (pid, 2)
    assert jax.device_count() == 2 and jax.local_device_count() == 1
    from tests.test_train_multiprocess import _config, _share, reference, TINY, STEPS, BATCH_OBJECTS, GRASPS, POINTS
    tcfg, opt, state0, base = _config()
    mesh = trainer.process_mesh()
    assert dict(mesh.shape) == {"hosts": 2, "local": 1}
    data = trainer.process_dataset(_share(pid), mesh)
    assert data.clouds.shape[:2] == (2, 3) and not data.clouds.is_fully_addressable
    assert np.asarray(data.num_objects.addressable_data(0)).tolist() == [3 - pid]  # this process's row only
    state, key = trainer.replicate((jax.tree_util.tree_map(np.asarray, state0), np.asarray(base)), mesh)
    run = trainer.make_process_train(TINY, tcfg, opt, BATCH_OBJECTS, GRASPS, POINTS, STEPS, mesh)
    state, metrics = run(state, data, key)
    trainer.save_train_state(%(tmp)r + f"/state-{pid}.npz", state, key, TINY, tcfg, {"process": pid})
    trainer.export_params(%(tmp)r + "/state-0.npz", %(tmp)r + f"/params-{pid}.npz", opt)
    np.save(%(tmp)r + f"/loss-{pid}.npy", trainer.host_values(metrics)["loss"])
    if pid == 0:
        trainer.save_train_state(%(tmp)r + "/initial.npz", state0, base, TINY, tcfg)
        ref, ref_metrics = reference(state0, base, opt, tcfg)
        trainer.save_train_state(%(tmp)r + "/reference.npz", ref, base, TINY, tcfg)
        np.save(%(tmp)r + "/loss-reference.npy", np.asarray(ref_metrics["loss"]))
    print("OK", pid, int(trainer.host_values(state.step)))
""")


def test_two_processes_train_like_one_process_on_the_same_global_batch(tmp_path):
    script = SCRIPT % {"root": ROOT, "port": _free_port(), "tmp": str(tmp_path)}
    # one CPU device per process; the lowest LLVM optimisation level compiles the step in half the time
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=1 --xla_backend_optimization_level=0")
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env, cwd=ROOT) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0 and "OK" in o, o + e
    loss = [np.load(tmp_path / f"loss-{i}.npy") for i in (0, 1)]
    ref_loss = np.load(tmp_path / "loss-reference.npy")
    assert loss[0].shape == (STEPS,)
    np.testing.assert_array_equal(loss[0], loss[1])  # one replicated result
    np.testing.assert_allclose(loss[0], ref_loss, rtol=1e-5, atol=1e-6)
    assert len(set(ref_loss.tolist())) == STEPS  # a different batch every step
    # only process 0 wrote its checkpoint and the parameter file; they hold the reference state
    assert sorted(f.name for f in tmp_path.iterdir() if f.name.startswith(("state", "params"))) == \
        ["params-0.npz", "state-0.npz"]
    opt = training.make_optimizer(training.TrainConfig(learning_rate=1e-3, ema_decay=0.9))
    state, _, cfg, _, record = trainer.load_train_state(str(tmp_path / "state-0.npz"), opt)
    ref = trainer.load_train_state(str(tmp_path / "reference.npz"), opt)[0]
    assert cfg == TINY and record["step"] == STEPS and record["extra"] == {"process": 0}
    chex.assert_trees_all_close(state.params, ref.params, rtol=1e-4, atol=1e-6)
    chex.assert_trees_all_close(state.ema_params, ref.ema_params, rtol=1e-4, atol=1e-6)
    init = trainer.load_train_state(str(tmp_path / "initial.npz"), opt)[0]
    moved = [float(np.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(state.params),
                                                        jax.tree_util.tree_leaves(init.params))]
    assert max(moved) > 1e-4  # the steps really trained



def test_process_share_and_single_process_identity():
    items = list(range(7))
    assert [trainer.process_share(items, p, 3) for p in range(3)] == [[0, 3, 6], [1, 4], [2, 5]]
    assert trainer.init_distributed(None, 1, None) == (0, 1)  # one process: nothing to join
    assert trainer.is_main_process()
