"""hgd_jax.sample composes with JAX transformations (the optax way: jit the public function).

* A fresh process whose first call of ``sample`` is inside ``jax.jit``, then eager and
  jitted calls alternating with the same static config, then ``vmap`` over objects and
  ``grad`` w.r.t. the cloud and a knob: no tracer errors, everything finite, and nothing
  traced is cached (eager calls after jitted ones still run and repeat).
* The three-argument call ``sample(params, cloud, mano)`` is deterministic (a fixed
  default key); a positional key changes the grasps.
* What is differentiable, as ``sample``'s docstring and docs/composing.md state it: the
  cloud and the hand's global rotation carry gradient; the hand's translation does not,
  because the target is piecewise constant in it (the contact selection is discrete).
* The code blocks of docs/composing.md run.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hgd_jax
from hgd_jax import api
from hgd_jax.diffusion.langevin import SamplerConfig, small_sampler_config
from hgd_jax.hand import builtin, mano as mano_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = SamplerConfig(num_levels=6, steps_per_level=1, refine_steps=2)  # 8 steps: compile-bound, fast on a CPU

FRESH_PROCESS = r'''
import jax, jax.numpy as jnp, numpy as np
import hgd_jax
from hgd_jax.diffusion.langevin import SamplerConfig
from hgd_jax.hand import mano as mano_lib

params, model_cfg, _ = hgd_jax.load_pretrained("dit-small")
rng = np.random.default_rng(0)
cloud = (rng.normal(size=(128, 3)) * 0.03).astype(np.float32)          # (N, 3) m
mano = mano_lib.mano_params(pose=np.zeros(48, np.float32), trans=np.array([0.0, 0.0, 0.1], np.float32))
key = jax.random.PRNGKey(1)
NG = 4

def run(c, k):   # hgd_jax.api is first imported, and the hand first built, under this trace
    cfg = hgd_jax.SampleConfig(model=model_cfg, sampler=SamplerConfig(6, 1, 2))
    return hgd_jax.sample(params, c, mano, k, num_grasps=NG, config=cfg)

jitted = jax.jit(run)
results = []
for i in range(4):                                   # jit, eager, jit, eager: same static config
    results.append(jitted(cloud, key) if i % 2 == 0 else run(cloud, key))
for r in results:
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in (r.grasps, r.loss, r.target.point, r.target.rot))
assert np.array_equal(results[0].grasps, results[2].grasps)          # jit is repeatable
assert np.array_equal(results[1].grasps, results[3].grasps)          # eager is repeatable
for r in results[1:]:                                                # the demonstration's target: same
    assert np.allclose(r.target.point, results[0].target.point, atol=1e-6)
    assert np.allclose(r.target.rot, results[0].target.rot, atol=1e-6)

# vmap over objects (two clouds, two keys)
clouds = np.stack([cloud, cloud[::-1] * 1.1])
v = jax.jit(jax.vmap(run))(clouds, jax.random.split(key, 2))
assert v.grasps.shape == (2, NG, 4, 4) and bool(jnp.all(jnp.isfinite(v.grasps)))
for b in range(2):
    one = run(clouds[b], jax.random.split(key, 2)[b])
    assert np.allclose(v.target.point[b], one.target.point, atol=1e-6)
    assert int(v.num_contacts[b]) == int(one.num_contacts)

# grad of a scalar of the result w.r.t. the cloud and a knob (guidance_scale)
cfg = hgd_jax.SampleConfig(model=model_cfg, sampler=SamplerConfig(6, 1, 2))

def objective(c, alpha):
    knobs = hgd_jax.default_knobs(guidance_scale=alpha)
    r = hgd_jax.sample(params, c, mano, key, num_grasps=NG, config=cfg, knobs=knobs)
    return jnp.mean(r.region_distance) + jnp.mean(r.grasps[:, :3, 3])

g_cloud, g_alpha = jax.jit(jax.grad(objective, argnums=(0, 1)))(jnp.asarray(cloud), jnp.float32(20.0))
assert g_cloud.shape == cloud.shape and bool(jnp.all(jnp.isfinite(g_cloud))) and float(jnp.abs(g_cloud).max()) > 0
assert bool(jnp.isfinite(g_alpha)) and float(g_alpha) != 0.0
r = run(cloud, key)                                   # and eager still works afterwards
assert np.array_equal(r.grasps, results[1].grasps)
print("COMPOSABLE-OK")
'''


def test_fresh_process_first_call_inside_jit_then_eager_vmap_grad():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", FRESH_PROCESS], env=env, capture_output=True, text=True,
                       timeout=600, cwd=ROOT)
    assert r.returncode == 0 and "COMPOSABLE-OK" in r.stdout, r.stdout[-3000:] + r.stderr[-6000:]


# --- in-process tests -------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    params, model_cfg, _ = hgd_jax.load_pretrained("dit-small")
    return params, model_cfg


def demo(seed: int = 0, n: int = 128):
    """A right hand (random wrist rotation) and a cloud near its palm: half the points 2 mm
    off palm-side vertices (contacts), half 3 cm out."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    pose = np.zeros(48, np.float32)
    pose[:3] = Rotation.random(random_state=seed).as_rotvec()
    p = mano_lib.mano_params(pose=pose, trans=rng.uniform(-0.05, 0.05, 3).astype(np.float32))
    out = mano_lib.forward(builtin.builtin_hand(), p)
    pm = np.flatnonzero(np.asarray(out.palm_mask))
    v, nrm = np.asarray(out.vertices), np.asarray(out.normals)
    near, far = rng.choice(pm, n // 2, replace=False), rng.choice(pm, n - n // 2, replace=False)
    cloud = np.concatenate([v[near] + 0.002 * nrm[near], v[far] + 0.03 * nrm[far]]).astype(np.float32)
    return cloud, p


def test_three_argument_call_is_deterministic_and_a_positional_key_changes_it():
    params, model_cfg, _ = hgd_jax.load_pretrained("dit")  # the default ModelConfig's checkpoint
    assert model_cfg == api.SampleConfig().model
    cloud, p = demo(1)
    mano = {"pose": np.asarray(p.pose), "shape": np.zeros(10), "tsl": np.asarray(p.trans)}
    a = hgd_jax.sample(params, cloud, mano)
    b = hgd_jax.sample(params, cloud, mano)
    assert a.grasps.shape == (1, 4, 4) and bool(jnp.all(jnp.isfinite(a.grasps)))
    assert np.array_equal(a.grasps, b.grasps)
    d = hgd_jax.sample(params, cloud, mano, key=jax.random.PRNGKey(api.DEFAULT_SEED))  # the documented default
    assert np.array_equal(a.grasps, d.grasps)
    c = hgd_jax.sample(params, cloud, mano, jax.random.PRNGKey(api.DEFAULT_SEED + 7))  # positional key
    assert np.abs(np.asarray(c.grasps) - np.asarray(a.grasps)).max() > 1e-3


def test_factories_do_no_array_work_inside_a_trace(small):
    """Building (and caching) a sampler inside a trace captures no tracer: the cached
    function still runs eagerly afterwards, and the hand built under a trace is concrete."""
    params, model_cfg = small
    cfg = api.SampleConfig(model=model_cfg, sampler=SamplerConfig(5, 1, 1))  # a config no other test uses
    seen = {}

    def traced(x):
        seen["fn"] = api._jitted(cfg, 2, None)
        seen["hand"] = builtin._build.__wrapped__("float32")  # the builder without its cache, under the trace
        return x

    jax.jit(traced)(1.0)
    assert not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(seen["hand"]))
    cloud, p = demo(0)
    r = seen["fn"](params, jnp.asarray(cloud), p, jax.random.PRNGKey(0), api.default_knobs(),
                   api.resolve_hand(cfg))
    assert bool(jnp.all(jnp.isfinite(r.grasps)))
    assert isinstance(__import__("hgd_jax.diffusion.langevin", fromlist=["x"]).level_times(TINY), np.ndarray)


def _objective(params, model_cfg, guided, out, sampler=TINY):
    cfg = api.SampleConfig(model=model_cfg, sampler=sampler, guided=guided)

    def f(cloud, pose, trans):
        mano = mano_lib.ManoParams(pose, jnp.zeros(10), trans)
        r = hgd_jax.sample(params, cloud, mano, jax.random.PRNGKey(2), num_grasps=4, config=cfg)
        return out(r)
    return f


def test_gradient_wrt_hand_rotation_is_nonzero_and_wrt_translation_is_zero(small):
    """D_direct = R_root @ HAND_TO_GRIPPER depends smoothly on the global rotation
    pose[:3]; P_region (mean of the selected cloud points) and the contact selection are
    piecewise constant in the hand's translation, so its gradient is exactly 0 -- and a
    small translation indeed leaves the target (and the grasps) unchanged."""
    params, model_cfg = small
    cloud, p = demo(0)
    cloud = jnp.asarray(cloud)
    # guided: the grasps follow D_direct, so their orientation depends on the hand's rotation
    f = _objective(params, model_cfg, True, lambda r: jnp.sum(r.grasps[:, :3, :3] * jnp.eye(3)) + jnp.mean(r.angle))
    g_cloud, g_rot, g_trans = jax.grad(f, argnums=(0, 1, 2))(cloud, p.pose, p.trans)
    assert bool(jnp.all(jnp.isfinite(g_cloud))) and float(jnp.abs(g_cloud).max()) > 0
    assert bool(jnp.all(jnp.isfinite(g_rot[:3]))) and float(jnp.abs(g_rot[:3]).max()) > 0
    assert float(jnp.abs(g_rot[3:]).max()) == 0.0  # finger pose: contact selection only
    assert float(jnp.abs(g_trans).max()) == 0.0
    # the zero is the true derivative: a 0.1 mm shift of the hand changes nothing
    cfg = api.SampleConfig(model=model_cfg, sampler=TINY)
    a = hgd_jax.sample(params, cloud, p, jax.random.PRNGKey(2), num_grasps=4, config=cfg)
    moved = mano_lib.ManoParams(p.pose, p.shape, p.trans + jnp.array([1e-4, -1e-4, 1e-4]))
    b = hgd_jax.sample(params, cloud, moved, jax.random.PRNGKey(2), num_grasps=4, config=cfg)
    assert int(a.num_contacts) > 0 and int(a.num_contacts) == int(b.num_contacts)
    assert np.array_equal(a.target.point, b.target.point) and np.array_equal(a.grasps, b.grasps)


def test_gradient_wrt_hand_rotation_matches_finite_differences_unguided(small):
    """Unguided, the grasps do not depend on the hand; the returned angle to D_direct does,
    smoothly: d mean(angle) / d pose[:3] equals a central finite difference."""
    params, model_cfg = small
    cloud, p = demo(3)
    # the gradient of docs/composing.md's grad block (unguided, the short schedule, 4 grasps, w.r.t.
    # cloud, rotation and translation, a 128-point cloud): the page's block reuses this compiled gradient
    f = _objective(params, model_cfg, False, lambda r: jnp.mean(r.angle), small_sampler_config())
    g = jax.grad(f, argnums=(0, 1, 2))(jnp.asarray(cloud), p.pose, p.trans)[1][:3]
    h = 1e-2
    fd = []
    for i in range(3):
        e = jnp.zeros(48).at[i].set(h)
        fd.append((f(jnp.asarray(cloud), p.pose + e, p.trans) - f(jnp.asarray(cloud), p.pose - e, p.trans)) / (2 * h))
    fd = np.asarray(fd)
    assert np.abs(fd).max() > 1e-2
    np.testing.assert_allclose(np.asarray(g), fd, rtol=0.05, atol=5e-3)


def _doc_blocks():
    text = open(os.path.join(ROOT, "docs", "composing.md")).read()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_docs_composing_code_blocks_run():
    blocks = _doc_blocks()
    assert len(blocks) >= 3
    code = "\n".join(textwrap.dedent(b) for b in blocks)
    # in this process (the fresh-process case is tested above), so the compiled samplers of the
    # other tests are reused; the blocks' asserts are the test
    exec(compile(code, "docs/composing.md", "exec"), {"__name__": "docs_composing"})
