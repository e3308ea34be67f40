"""The DiT's multi-head self-attention against ``jax.nn.dot_product_attention``, at the DiT's shapes.

    python -m benchmarks.attention                               # defaults for the device found
    python -m benchmarks.attention --grasps 1,100,3200 --out benchmarks/results/attention-<card>.json

Shapes: the paper-size score network (``hgd_jax.nn.score_network.ModelConfig()``: width 128,
8 heads of 16, one token per gripper point, 30 tokens), a batch of 1, 100 and 3200 grasps
(3200 = 32 objects x 100 grasps, one sampling call of the 32-object latency row); float32
unless ``--dtype bfloat16``.  Every variant is the whole attention layer with the project's
parameters (QKV projection, attention, output projection); only the attention core differs:

- ``project``: :func:`hgd_jax.nn.layers.attention`, the function the DiT blocks call;
- ``einsum``: the formula written out, softmax(Q K^T / sqrt(d_head)) V with two einsums;
- ``jax_default``: ``jax.nn.dot_product_attention(..., implementation=None)`` (JAX picks);
- ``jax_xla``: ``implementation="xla"``;
- ``jax_cudnn``: ``implementation="cudnn"`` (GPU only; cuDNN's fused attention takes
  float16 / bfloat16 inputs, so Q, K, V are cast to bfloat16 and its output back).

Per variant and batch: the forward pass under ``jax.jit``; each timed dispatch runs the layer
``--inner`` times in a ``fori_loop`` (x <- x + 1e-3 * attention(x), so no call can be
hoisted), so on a GPU the time is the kernels', not Python's dispatch; ``median_ms`` etc. are
per layer call (dispatch time / inner), over ``--reps`` dispatches after a warm-up.
``time_over_project`` = the variant's median / the project's median in the same run (< 1:
faster than the project's).  ``max_abs_diff_vs_project``: the largest absolute difference
between the variant's and the project's output for one call on the same input (inputs
~ N(0, 1)); ``max_abs_output`` gives its scale.  A variant that fails to compile is recorded
with its error.  Writes JSON after every row (``--out``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import atomic
from hgd_jax.nn import layers
from hgd_jax.nn import score_network as model_lib

Params = dict
VARIANTS = ("project", "einsum", "jax_default", "jax_xla", "jax_cudnn")
GPU_ONLY = ("jax_cudnn",)


class Shapes(NamedTuple):
    """The attention's sizes: width d = heads x head_dim, tokens per grasp."""
    width: int
    heads: int
    tokens: int

    @property
    def head_dim(self) -> int:
        return self.width // self.heads


def dit_shapes(model: str) -> Shapes:
    """The DiT's attention sizes for ``model`` ("paper": ModelConfig(); "small": small_config())."""
    if model not in ("paper", "small"):
        raise ValueError(f"model must be 'paper' or 'small', got {model!r}")
    cfg = model_lib.ModelConfig() if model == "paper" else model_lib.small_config()
    return Shapes(cfg.width, cfg.num_heads, cfg.num_points)


def _qkv(p: Params, x: jax.Array, heads: int):
    """The project's QKV projection and head split: x (B, G, D) -> q, k, v (B, G, H, hd)."""
    b, g, d = x.shape
    qkv = layers.dense(p["qkv"], x).reshape(b, g, 3, heads, d // heads)  # (B, G, 3, H, hd)
    return qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]


def _out(p: Params, y: jax.Array) -> jax.Array:
    """Merge heads and project: y (B, G, H, hd) -> (B, G, D)."""
    b, g, h, hd = y.shape
    return layers.dense(p["out"], y.reshape(b, g, h * hd))


def einsum_core(q, k, v):
    """softmax(Q K^T / sqrt(hd)) V per head; q, k, v (B, G, H, hd) -> (B, G, H, hd)."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(q.shape[-1])  # (B, H, G, G)
    return jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v)


def jax_core(implementation: str | None, cast_bf16: bool = False):
    """``jax.nn.dot_product_attention`` as a core; ``cast_bf16``: Q, K, V in bfloat16, output back."""
    def core(q, k, v):
        dt = q.dtype
        if cast_bf16:
            q, k, v = (a.astype(jnp.bfloat16) for a in (q, k, v))
        return jax.nn.dot_product_attention(q, k, v, implementation=implementation).astype(dt)
    return core


def make_variant(name: str, heads: int) -> Callable[[Params, jax.Array], jax.Array]:
    """The attention layer (p, x (B, G, D)) -> (B, G, D) with the core ``name`` (see VARIANTS)."""
    if name == "project":
        return lambda p, x: layers.attention(p, x, heads)
    cores = {"einsum": einsum_core, "jax_default": jax_core(None), "jax_xla": jax_core("xla"),
             "jax_cudnn": jax_core("cudnn", cast_bf16=True)}
    if name not in cores:
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    core = cores[name]
    return lambda p, x: _out(p, core(*_qkv(p, x, heads)))


def looped(fn, inner: int):
    """``inner`` dependent calls of ``fn`` in one program (x <- x + 1e-3 fn(p, x)); inner 1: fn itself."""
    if inner < 1:
        raise ValueError(f"inner must be >= 1, got {inner}")
    if inner == 1:
        return fn
    return lambda p, x: jax.lax.fori_loop(0, inner, lambda _, y: y + 1e-3 * fn(p, y), x)


def time_fn(fn, p, x, reps: int, warmup: int = 2):
    """Compile ``fn`` under jit, run ``warmup`` + ``reps`` dispatches -> (compile s, [dispatch s])."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(p, x).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(compiled(p, x))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(p, x))
        times.append(time.perf_counter() - t)
    return compile_s, times


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    return getattr(d, "device_kind", d.platform)


def run(grasps: list[int], shapes: Shapes, reps: int, inner: int, dtype: str = "float32",
        variants=VARIANTS, seed: int = 0, sink=lambda report: None) -> dict:
    """Time every variant at every batch size; ``sink(report)`` after each row. -> the report."""
    if not grasps or any(g < 1 for g in grasps):
        raise ValueError(f"grasps must be positive batch sizes, got {grasps}")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be float32 or bfloat16, got {dtype!r}")
    if "project" not in variants:
        raise ValueError("the variants must include 'project' (the ratios are to it)")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    variants = ["project"] + [v for v in variants if v != "project"]
    on_gpu = jax.devices()[0].platform == "gpu"
    dt = jnp.dtype(dtype)
    kp, kx = jax.random.split(jax.random.PRNGKey(seed))
    p = jax.tree_util.tree_map(lambda a: a.astype(dt), layers.attention_init(kp, shapes.width))
    report = {"device": device_name(), "jax": jax.__version__, "dtype": dtype, "reps": reps, "inner": inner,
              "shapes": {**shapes._asdict(), "head_dim": shapes.head_dim}, "rows": []}
    for b in grasps:
        x = jax.random.normal(jax.random.fold_in(kx, b), (b, shapes.tokens, shapes.width), jnp.float32).astype(dt)
        ref = None
        project_med = None
        for name in variants:
            row = {"grasps": b, "variant": name}
            if name in GPU_ONLY and not on_gpu:
                row["skipped"] = "GPU only"
            else:
                fn = make_variant(name, shapes.heads)
                try:
                    y = np.asarray(jax.jit(fn)(p, x), np.float32)
                    compile_s, times = time_fn(looped(fn, inner), p, x, reps)
                except Exception as e:  # a core this jaxlib / card cannot compile: record it, go on
                    row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
                else:
                    if name == "project":
                        ref = y
                    med = statistics.median(times) / inner
                    project_med = med if name == "project" else project_med
                    row.update(median_ms=1e3 * med, p10_ms=1e3 * float(np.percentile(times, 10)) / inner,
                               p90_ms=1e3 * float(np.percentile(times, 90)) / inner, compile_s=compile_s,
                               time_over_project=None if project_med is None else med / project_med,
                               max_abs_diff_vs_project=None if ref is None else float(np.max(np.abs(y - ref))),
                               max_abs_output=float(np.max(np.abs(y))))
            report["rows"].append(row)
            sink(report)
    return report


def format_table(report: dict) -> str:
    """Markdown table of a report."""
    lines = ["| grasps | variant | median ms | p10-p90 ms | time / project's | max abs diff vs project |",
             "|---|---|---|---|---|---|"]
    for r in report["rows"]:
        if "median_ms" not in r:
            lines.append(f"| {r['grasps']} | {r['variant']} | - | - | - | {r.get('skipped') or r.get('error', '')[:80]} |")
            continue
        ratio = "-" if r["time_over_project"] is None else f"{r['time_over_project']:.2f}"
        diff = "-" if r["max_abs_diff_vs_project"] is None else f"{r['max_abs_diff_vs_project']:.2e}"
        lines.append(f"| {r['grasps']} | {r['variant']} | {r['median_ms']:.4f} | {r['p10_ms']:.4f}-{r['p90_ms']:.4f} | "
                     f"{ratio} | {diff} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    on_cpu = jax.devices()[0].platform == "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=["paper", "small"], default="paper", help="whose attention sizes")
    ap.add_argument("--grasps", default="1,100" if on_cpu else "1,100,3200", help="comma-separated batch sizes")
    ap.add_argument("--reps", type=int, default=5 if on_cpu else 50, help="timed dispatches per row")
    ap.add_argument("--inner", type=int, default=1 if on_cpu else 50, help="layer calls per timed dispatch")
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, from: " + ", ".join(VARIANTS))
    ap.add_argument("--out", default=None, help="JSON path (default: none)")
    args = ap.parse_args(argv)
    grasps = [int(g) for g in args.grasps.split(",") if g]
    sink = (lambda rep: atomic.atomic_write_text(args.out, json.dumps(rep, indent=1))) if args.out else (lambda rep: None)
    report = run(grasps, dit_shapes(args.model), args.reps, args.inner, args.dtype,
                 [v for v in args.variants.split(",") if v], sink=sink)
    s = report["shapes"]
    print(f"Device: {report['device']}; jax {report['jax']}; {args.dtype}; width {s['width']}, {s['heads']} heads of "
          f"{s['head_dim']}, {s['tokens']} tokens; forward under jit, {args.inner} calls per dispatch, "
          f"median of {args.reps} dispatches")
    print(format_table(report))
    if args.out:
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
