"""Atomic file writes: write to a temp file in the target's folder, fsync, ``os.replace``.

A crash or interrupt never leaves a half-written file under the final name; the temp file
is removed on failure.  The file gets the permissions a plain ``open(path, "w")`` would give
(0666 minus the umask), not the temp file's private 0600.  One mechanism for checkpoints, dataset shards, manifests, demo
sets, results and pictures.
"""
from __future__ import annotations

import os
import tempfile
from typing import BinaryIO, Callable


def atomic_write(path, write: Callable[[BinaryIO], object]) -> str:
    """Call ``write(f)`` on a binary temp file, then move it to ``path``. Returns ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes) -> str:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path, text: str) -> str:
    return atomic_write(path, lambda f: f.write(text.encode()))
