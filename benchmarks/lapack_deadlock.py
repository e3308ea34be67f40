"""Does this jaxlib deadlock on concurrent batched Cholesky factorisations on the CPU?

    python -m benchmarks.lapack_deadlock [--batches 64,256,512,1024] [--n 14] [--calls 2] \\
        [--cpus 0,1] [--timeout 30] [--json F]

The hang behind ``hgd_jax.sim.cpu_deadlock`` (docs/sim.md, Known limitations), without MJX.
For each batch size a child process (CPU backend) jits one function holding ``--calls``
independent batched Cholesky factorisations (batch x n x n float32; MJX factors nv x nv =
14 x 14 per grasp) and runs it ``--repeats`` times.  A child still running after
``--timeout`` s is killed and reported as deadlocked.  ``--cpus`` pins the children to those
cores (XLA sizes its thread pool by them), so a many-core machine can stand in for the
2-core one.  Exit status 1 when any batch deadlocked.  A diagnostic, not a benchmark: the
children's run times are not reported.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import subprocess
import sys

from hgd_jax.atomic import atomic_write_text


def child(batch: int, n: int, calls: int, repeats: int) -> None:
    """Run the factorisations (imports JAX only here, after the parent pinned the cores)."""
    import jax
    import jax.numpy as jnp

    def factor(x):  # (batch, n, n) -> (batch, n, n), one LAPACK call
        return jax.scipy.linalg.cho_factor(x @ jnp.swapaxes(x, -1, -2) + n * jnp.eye(n))[0]

    @jax.jit
    def f(xs):  # xs (calls, batch, n, n): independent chains, which XLA may run at once
        return sum(factor(xs[k]).sum() for k in range(calls))

    xs = jax.random.normal(jax.random.key(0), (calls, batch, n, n))
    for i in range(repeats):
        f(xs + i).block_until_ready()
    print("ok", flush=True)


def probe(batch: int, args) -> str:
    """'ok', 'deadlock' (still running after ``args.timeout`` s) or 'error: ...' for one batch size."""
    cmd = [sys.executable, "-m", "benchmarks.lapack_deadlock", "--child", str(batch), "--n", str(args.n),
           "--calls", str(args.calls), "--repeats", str(args.repeats)]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cpus = parse_cpus(args.cpus)
    try:
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout,
                           preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None)
    except subprocess.TimeoutExpired:
        return "deadlock"
    if r.returncode != 0 or "ok" not in r.stdout.split():
        tail = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        return f"error: {tail}"
    return "ok"


def parse_cpus(text: str | None) -> set[int] | None:
    if not text:
        return None
    cpus = {int(c) for c in text.split(",") if c.strip()}
    if not cpus:
        raise ValueError(f"--cpus: no core numbers in {text!r}")
    return cpus


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", default="64,256,512,1024", help="comma-separated batch sizes")
    ap.add_argument("--n", type=int, default=14, help="matrix order (MJX: nv of the hand + object scene)")
    ap.add_argument("--calls", type=int, default=2, help="independent factorisations in the jitted function")
    ap.add_argument("--repeats", type=int, default=200, help="calls of the jitted function per child")
    ap.add_argument("--cpus", default=None, help="pin the children to these cores, e.g. 0,1")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds before a child counts as deadlocked")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        child(args.child, args.n, args.calls, args.repeats)
        return 0
    batches = [int(b) for b in args.batches.split(",") if b.strip()]
    if not batches or min(batches) < 1 or args.n < 1 or args.calls < 1 or args.repeats < 1 or args.timeout <= 0:
        ap.error("--batches, --n, --calls and --repeats must be positive, --timeout > 0")
    cpus = parse_cpus(args.cpus)
    info = dict(jaxlib=_version("jaxlib"), jax=_version("jax"), cpu_count=os.cpu_count(),
                cores=len(cpus) if cpus else len(os.sched_getaffinity(0)), n=args.n, calls=args.calls,
                repeats=args.repeats, timeout_s=args.timeout)
    print(f"jaxlib {info['jaxlib']}, {info['cores']} cores, {args.calls} concurrent {args.n}x{args.n} "
          f"Cholesky batches, {args.repeats} calls, timeout {args.timeout:g} s", flush=True)
    results = {}
    for b in batches:
        results[b] = probe(b, args)
        print(f"  batch {b:6d}: {results[b]}", flush=True)
    out = dict(info, results={str(b): r for b, r in results.items()})
    if args.json:
        atomic_write_text(args.json, json.dumps(out, indent=1))
    return 1 if "deadlock" in results.values() else 0


def _version(pkg: str) -> str:
    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
