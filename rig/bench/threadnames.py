"""OS-level names for Python threads (Linux), so that /proc/<pid>/task/<tid>/comm says which
thread used the CPU: `rig bench session` measures per-thread CPU of the session, the mock rig
and the estimator from outside them.

Python 3.11 gives its threads a name only inside the interpreter; `install()` makes every thread
started afterwards set its kernel name (prctl PR_SET_NAME, 15 bytes) to `Thread.name` as it
starts. `sitecustomize_dir()` writes a sitecustomize.py that installs it, for a process tree
started with that folder first on PYTHONPATH (the benchmark's sessions and their children).
Nothing else changes: the thread runs as before.
"""

from __future__ import annotations

import ctypes
import sys
import tempfile
import threading
from pathlib import Path

PR_SET_NAME = 15
_installed = False


def _prctl():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def set_current_name(name: str) -> None:
    """The calling thread's kernel name (at most 15 bytes kept); nothing off Linux."""
    prctl = _prctl()
    if prctl is not None:
        prctl(PR_SET_NAME, name.encode(errors="replace")[:15], 0, 0, 0)


def install() -> None:
    """Every thread started from now on names itself after its Thread.name."""
    global _installed
    prctl = _prctl()
    if prctl is None or _installed:
        return
    _installed = True
    original = threading.Thread._bootstrap_inner

    def named(self) -> None:
        try:
            prctl(PR_SET_NAME, self.name.encode(errors="replace")[:15], 0, 0, 0)
        except Exception:  # a name is a convenience: the thread runs regardless
            pass
        original(self)

    threading.Thread._bootstrap_inner = named


def sitecustomize_dir() -> Path:
    """A fresh folder holding a sitecustomize.py that calls install() (put it first on
    PYTHONPATH of the processes to measure)."""
    d = Path(tempfile.mkdtemp(prefix="rig-bench-names-"))
    (d / "sitecustomize.py").write_text("from rig.bench.threadnames import install\n\ninstall()\n")
    return d
