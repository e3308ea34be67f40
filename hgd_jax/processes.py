"""Child processes started in their own process group (``start_new_session=True``), stopped as one."""
from __future__ import annotations

import os
import signal
import subprocess


def stop_group(proc: subprocess.Popen, term_wait_s: float = 10.0, kill_wait_s: float | None = None) -> None:
    """SIGTERM to the process group of ``proc`` (it and every helper it started), then SIGKILL
    when ``proc`` has not ended after ``term_wait_s`` seconds; waits ``kill_wait_s`` seconds for
    it after that (None: until it ends).  A group already gone is left alone."""
    for sig, wait_s in ((signal.SIGTERM, term_wait_s), (signal.SIGKILL, kill_wait_s)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue
