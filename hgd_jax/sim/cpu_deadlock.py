"""The jaxlib CPU deadlock that large MJX chunks can hit, and the chunk size that avoids it.

jaxlib 0.10 (seen on 0.10.2, the newest this project's CPU machines install) runs a batched
LAPACK Cholesky factorisation (``lapack_spotrf_ffi``: MJX factors the mass matrix and the
Newton solver's Hessian, nv x nv = 14 x 14 per grasp, batched over a chunk's grasps) by
splitting a large enough batch over XLA's intra-op thread pool and waiting for the pieces
(``jax::ParallelBatchMap``).  When such calls hold every worker of the pool at once, the
pieces have no thread to run on: every XLA thread sleeps and the computation never returns.
A 2-core machine has a 2-thread pool.  Native stacks of the hang and a standalone
reproducer (``python -m benchmarks.lapack_deadlock``): ``docs/sim.md``, Known limitations.
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`` does not prevent it (tried: it hung later).
jaxlib 0.11.2 runs the reproducer's batch of 1024 on two pinned cores (on the GPU machine's
CPU), hence :data:`FIXED_IN`; earlier 0.11 releases were not tried.

MJX chunks of ``CPU_SAFE_CHUNK`` grasps have never hung on a 2-core CPU under jaxlib 0.10.2;
256 hung on the 32-object test split's union layout four times out of four, and on the
throughput benchmark's random boxes.  The command lines
that run MJX checks default to ``CPU_SAFE_CHUNK`` there (:func:`with_safe_chunk`);
:class:`hgd_jax.sim.GraspChecker` warns when asked for longer chunks.
"""
from __future__ import annotations

import functools
import importlib.metadata
import re
import warnings

import jax

CPU_SAFE_CHUNK = 128  # grasps per MJX call on an affected CPU backend
FIXED_IN = (0, 11)  # below: splits LAPACK batches over the pool (0.10.2 deadlocks; 0.11.2 does not)


def version_tuple(text: str) -> tuple[int, ...]:
    """``"0.10.2"`` -> ``(0, 10, 2)``: the leading digits of each field, up to the first field
    without any (``"0.11.0.dev1"`` -> (0, 11, 0), ``"0.12.0rc1"`` -> (0, 12, 0))."""
    out = []
    for part in text.split("."):
        m = re.match(r"\d+", part)
        if not m:
            break
        out.append(int(m.group()))
    return tuple(out)


@functools.cache
def jaxlib_version() -> tuple[int, ...]:
    try:
        return version_tuple(importlib.metadata.version("jaxlib"))
    except importlib.metadata.PackageNotFoundError:  # a source build: trust jax's own number
        return version_tuple(jax.__version__)


def may_deadlock(backend: str | None = None, version: tuple[int, ...] | None = None) -> bool:
    """Whether batched MJX checks on ``backend`` (default: JAX's) can hit the LAPACK deadlock."""
    backend = backend or jax.default_backend()
    return backend == "cpu" and (version or jaxlib_version()) < FIXED_IN


def safe_chunk(chunk: int, backend: str | None = None) -> int:
    """``chunk`` capped at ``CPU_SAFE_CHUNK`` where :func:`may_deadlock`, else unchanged."""
    return min(chunk, CPU_SAFE_CHUNK) if may_deadlock(backend) else chunk


def with_safe_chunk(overrides, backend: str | None = None) -> dict:
    """SimConfig ``overrides`` (a dict or ``(field, value)`` pairs) with ``chunk_size`` set to
    ``CPU_SAFE_CHUNK`` where :func:`may_deadlock` and the overrides do not set it: the default
    of every command line that runs MJX checks."""
    over = dict(overrides or {})
    if may_deadlock(backend):
        over.setdefault("chunk_size", CPU_SAFE_CHUNK)
    return over


def warn_if_unsafe(chunk: int) -> None:
    """A RuntimeWarning when a chunk of ``chunk`` grasps can deadlock this backend."""
    if chunk > CPU_SAFE_CHUNK and may_deadlock():
        v = ".".join(map(str, jaxlib_version()))
        warnings.warn(f"MJX chunks of {chunk} grasps on a CPU backend can deadlock jaxlib {v}'s thread pool "
                      f"(batched LAPACK Cholesky, docs/sim.md); chunks of <= {CPU_SAFE_CHUNK} have not: pass "
                      f"chunk_size={CPU_SAFE_CHUNK} (SimConfig or check())", RuntimeWarning, stacklevel=4)
