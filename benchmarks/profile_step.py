"""Where the sampling time goes: one Langevin step vs the whole loop, and kernels per step.

    python -m benchmarks.profile_step --grasps 1,100 [--dtype bfloat16] [--unroll 1]

For each grasp count it times (median of repeated runs, ``block_until_ready``):
- the full guided sampler (encode + 190 steps),
- ``k`` steps unrolled in one jitted call, from which the per-step cost follows,
- the network forward alone and the guidance gradient alone,
and counts the kernels XLA emits for one step (fusions, GEMM / custom calls in the
optimised HLO), which bounds the launch-limited time per step.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import statistics
import time

import jax
import jax.numpy as jnp

from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import grasp_sampler as sampling


def _time(f, *args, repeats=30):
    jax.block_until_ready(f(*args))
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _kernels(compiled) -> dict:
    txt = compiled.as_text()
    entry = txt[txt.find("ENTRY"):]
    body = entry.split("\n}")[0]
    return {
        "fusions": len(re.findall(r"= \S+ fusion\(", body)),
        "custom_calls": len(re.findall(r"custom-call\(", body)),
        "gemms": len(re.findall(r"^.*(?:cublas|gemm).*$", body, re.M)),  # lines, not matches: one cuBLAS line names both
        "instructions": body.count("\n"),
    }


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--grasps", default="1,100")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--kernel", choices=["xla", "pallas"], default="xla")
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--steps", type=int, default=8, help="steps per timed multi-step call")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = model_lib.ModelConfig(compute_dtype=args.dtype, kernel=args.kernel)
    sc = dataclasses.replace(sampler_lib.SamplerConfig(), unroll=args.unroll)
    key = jax.random.PRNGKey(0)
    params = model_lib.init(key, cfg)
    cloud = jax.random.normal(key, (1024, 3)) * 0.05
    target = guidance.GraspTarget(jnp.zeros(3), jnp.eye(3))
    kn, gk = sampler_lib.default_knobs(), guidance.default_knobs()
    rows = []
    for g in [int(x) for x in args.grasps.split(",")]:
        full = jax.jit(sampling.make_grasp_sampler(cfg, sc, g))
        t_full = _time(full, params, cloud, key, kn, target, gk, jnp.eye(4), repeats=10)
        norm = diffusion.normalize_cloud(cloud, cfg.trans_scale)

        def steps(p, rot, trans, k, n=args.steps):
            feat = model_lib.encode_object(p, norm.cloud, cfg)
            score = diffusion.make_score_fn(p, feat, cfg, sampler_lib.level_times(sc))
            loss = lambda r, t: guidance.constraint_loss(r, diffusion.from_network(t, norm), target, gk)
            score = sampler_lib.guided_score(score, loss, kn.guidance_scale)
            one = sampler_lib.make_langevin_sampler(sampler_lib.SamplerConfig(num_levels=n, steps_per_level=1,
                                                                              refine_steps=0))
            return one(score, rot, trans, k, kn)

        rot = jnp.broadcast_to(jnp.eye(3), (g, 3, 3))
        tr = jnp.zeros((g, 3))
        f1 = jax.jit(lambda p, r, t, k: steps(p, r, t, k, 1))
        fn = jax.jit(steps)
        t1, tn = _time(f1, params, rot, tr, key), _time(fn, params, rot, tr, key)
        per_step = (tn - t1) / (args.steps - 1)
        feat = model_lib.encode_object(params, norm.cloud, cfg)
        net = jax.jit(lambda p, r, t: model_lib.apply(p, feat, r, t, jnp.float32(0.5), cfg))
        t_net = _time(net, params, rot, tr)
        loss = lambda r, t: guidance.constraint_loss(r, diffusion.from_network(t, norm), target, gk)
        gr = jax.jit(sampler_lib.tangent_grad(loss))
        t_grad = _time(gr, rot, tr)
        k_step = _kernels(f1.lower(params, rot, tr, key).compile())
        row = dict(grasps=g, dtype=args.dtype, kernel=args.kernel, unroll=args.unroll, full_s=t_full, per_step_s=per_step,
                   steps=sc.num_steps, loop_share=per_step * sc.num_steps / t_full,
                   network_call_s=t_net, guidance_grad_call_s=t_grad, kernels_one_step_call=k_step)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"device: {jax.devices()[0].device_kind}")
    print("| grasps | full ms | per step us | steps x per step / full | net call us | grad call us | fusions/step-call |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['grasps']} | {r['full_s']*1e3:.2f} | {r['per_step_s']*1e6:.1f} | {r['loop_share']:.2f} | "
              f"{r['network_call_s']*1e6:.1f} | {r['guidance_grad_call_s']*1e6:.1f} | {r['kernels_one_step_call']['fusions']} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
