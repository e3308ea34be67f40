"""Plain MuJoCo's warnings sent to Python's :mod:`logging` and counted, instead of printed and
appended to ``MUJOCO_LOG.TXT`` in the current directory.

MuJoCo reports a warning (``mju_warning``: a non-finite or huge state, a full buffer, ...) by
printing it and appending it to ``MUJOCO_LOG.TXT`` in the working directory, unless a user
warning handler is set (``mujoco.set_mju_user_warning``; with one set, MuJoCo neither prints nor
writes the file).  Within a :func:`routed` block this module's handler is set: each warning
goes to the logger :data:`LOGGER` (``"hgd_jax.sim.mujoco"``) at WARNING level and is counted
in the block's :class:`WarningCount`.  :data:`LOGGER` has a ``NullHandler``, so the messages
are not printed unless the program configures logging (``logging.basicConfig()`` shows
them); the checks report the counts in their results instead (``GraspResult.warnings``:
a grasp whose simulation raised one is ``UNSTABLE`` when the state went bad).  The handler is process-wide (MuJoCo has one); counts are
per thread (MuJoCo calls the handler in the thread that raised the warning), nested blocks
all count, and the handler in place before the outermost block is restored after it.
MJX (JAX) raises no MuJoCo warnings: only plain-MuJoCo calls (model compilation, ``mj_step``)
go through here.
"""
from __future__ import annotations

import contextlib
import logging
import threading

import mujoco

LOGGER = logging.getLogger("hgd_jax.sim.mujoco")
LOGGER.addHandler(logging.NullHandler())  # a library's logger: silent unless the program configures logging

_lock = threading.Lock()
_local = threading.local()
_depth = 0
_previous = None


class WarningCount:
    """Number of MuJoCo warning messages (``n``) raised in this thread during a :func:`routed` block."""

    def __init__(self):
        self.n = 0

    def __repr__(self):
        return f"WarningCount(n={self.n})"


def _handler(msg: str) -> None:
    for c in getattr(_local, "counters", ()):
        c.n += 1
    LOGGER.warning("MuJoCo warning: %s", str(msg).strip())


@contextlib.contextmanager
def routed():
    """Within the block, MuJoCo warnings go to :data:`LOGGER` (no console print, no
    ``MUJOCO_LOG.TXT``); yields a :class:`WarningCount` of this thread's warnings in the block."""
    global _depth, _previous
    counter = WarningCount()
    with _lock:
        if _depth == 0:
            _previous = mujoco.get_mju_user_warning()
            mujoco.set_mju_user_warning(_handler)
        _depth += 1
    stack = _local.__dict__.setdefault("counters", [])
    stack.append(counter)
    try:
        yield counter
    finally:
        stack.remove(counter)
        with _lock:
            _depth -= 1
            if _depth == 0:
                mujoco.set_mju_user_warning(_previous)
                _previous = None
