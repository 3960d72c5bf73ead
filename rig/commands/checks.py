"""What a command refuses before anything connects, binds or is written: its paths and sizes.

Each refusal is one line naming the flag, the value and the limit (rig.cli turns a UsageError
into exit 2 and an OSError into exit 3); none creates a folder or a file.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from pathlib import Path

from rig.cli import UsageError


def writable_folder(path: Path, flag: str) -> None:
    """Refuses (OSError naming the path) a folder that cannot be created or written; creates none."""
    probe = Path(path)
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"not a directory ({flag} {path})", str(probe))
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, f"cannot write here ({flag} {path})", str(probe))
    try:  # access() says yes to root everywhere, /proc and read-only mounts included: try it
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as e:
        raise PermissionError(
            e.errno or errno.EACCES, f"cannot write here ({flag} {path}: {e.strerror})", str(probe)
        ) from e


MAX_EXPERIMENTS = 10_000  # a session's plans are drawn up front: bounded
EXPERIMENT_FILE = re.compile(r"exp-(\d{3,5})\.h5")  # rig.procedure names them exp-NNN.h5
MAX_DURATION_S = 3600.0  # one experiment's trajectory (one hour of 100 Hz targets)


def check_run_size(experiments: int, duration_s: float) -> None:
    """--experiments and --duration within their bounds (UsageError naming the value)."""
    if not 1 <= experiments <= MAX_EXPERIMENTS:
        raise UsageError(f"--experiments {experiments}: must be between 1 and {MAX_EXPERIMENTS}")
    if not 0 < duration_s <= MAX_DURATION_S:  # (inf and nan fail this too)
        raise UsageError(f"--duration {duration_s:g}: must be > 0 and <= {MAX_DURATION_S:g} s")


def check_session_folder(out: Path, session_id: str | None, overwrite: bool,
                         resume: bool = False, experiments: int = 1) -> int:  # fmt: skip
    """The first experiment's number. A --session-id whose folder already holds experiment files
    is refused (exit 2): a second run would replace the first run's files. --overwrite says that
    is meant (numbering from 0 again); --resume numbers the new ones after the last."""
    if overwrite and resume:
        raise UsageError("--overwrite and --resume: choose one (replace the files, or add to them)")
    if resume and session_id is None:
        raise UsageError("--resume needs --session-id (the session to add experiments to)")
    if session_id is None or overwrite:
        return 0
    folder = Path(out) / session_id
    found = sorted(p.name for p in folder.glob("exp-*.h5")) if folder.is_dir() else []
    if found and not resume:
        raise UsageError(
            f"--session-id {session_id}: {folder} already holds {len(found)} experiment "
            f"file(s) ({', '.join(found[:3])}{', ...' if len(found) > 3 else ''}); choose "
            "another --session-id, --resume to add experiments after them, or --overwrite to "
            "replace them"
        )
    numbers = [int(m.group(1)) for n in found if (m := EXPERIMENT_FILE.fullmatch(n))]
    first = max(numbers) + 1 if numbers else 0
    if first + experiments > MAX_EXPERIMENTS:
        raise UsageError(
            f"--resume: {folder} holds experiments up to {first - 1}; {experiments} more would "
            f"pass the {MAX_EXPERIMENTS} a session may hold"
        )
    return first


def writable_file(path: Path, flag: str) -> None:
    """Refuses (OSError naming the path) a file that is a folder or whose folder cannot be made."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"is a directory ({flag} names a file)", str(p))
    writable_folder(p.parent, flag)
