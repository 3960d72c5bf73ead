"""When the disk fails: the writer's write error, the free-space check before an experiment, and
the reserve and sidecar files that let a file be finished after ENOSPC.
"""

from __future__ import annotations

import errno as _errno
import json
import os
import re
import time
from pathlib import Path

import numpy as np

from recorder.layout import LAYOUT, STREAMS


class WriteError(OSError):
    """Writing the file failed (a full disk, an I/O error); `reason` is the system's word for
    it ("No space left on device"). Nothing more is written to the file; close() finishes it."""

    def __init__(self, path: Path, reason: str, during: str, code: int | None = None):
        super().__init__(code or _errno.EIO, f"{path}: write error while {during}: {reason}")
        self.path, self.reason, self.during = Path(path), reason, during
        self.t_ns = time.monotonic_ns()

    def __str__(self) -> str:
        return str(self.strerror)


class DiskSpaceError(OSError):
    """Not enough free space for an experiment; the message names the folder, free and needed."""


RESERVE_BYTES = 1 << 20  # kept free beside each file being written: room to close it after ENOSPC


def os_reason(e: BaseException) -> tuple[str, int | None]:
    """The OS error behind an h5py exception ("No space left on device", 28) when it names one."""
    text = str(e)
    code = getattr(e, "errno", None)
    m = re.search(r"errno = (\d+)", text)
    if m:
        code = int(m.group(1))
    if isinstance(code, int) and code > 0:
        return os.strerror(code), code
    first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
    return first[:200], None


def reserve_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.reserve")


def sidecar_path(path: Path) -> Path:
    """Where the final status goes when the file itself could not take it."""
    return path.with_name(f"{path.name}.status.json")


def read_sidecar(path: str | os.PathLike) -> dict | None:
    """The final status the writer could not put into the file (after a write error), if any."""
    side = sidecar_path(Path(path))
    try:
        data = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("status"), str):
        return None
    return data


def expected_bytes(
    duration_s: float,
    volume_shape: tuple[int, ...],
    volume_rate_hz: float,
    wrench_rate_hz: float = 500.0,
    pose_rate_hz: float = 25.0,
) -> int:
    """About how many bytes an experiment of `duration_s` writes, uncompressed: every stream's
    rows (2 s more than the trajectory: the stop and the drain), 5 % more, the chunk rounding
    and metadata (8 MiB) and the reserve."""
    row = {name: np.dtype(dt).itemsize * int(np.prod(shape or ())) for name, (dt, shape, _) in
           LAYOUT.items() if shape is not None}  # fmt: skip
    per_volume = 2 * int(np.prod(volume_shape))
    per_volume += sum(row[n] for n in STREAMS["volume"] if n != "oct/volume")
    per_volume += sum(row[n] for n in STREAMS["label"]) + sum(row[n] for n in STREAMS["estimate"])
    per_wrench = sum(row[n] for n in STREAMS["wrench"])
    per_pose = sum(row[n] for n in STREAMS["pose"])
    t = max(0.0, float(duration_s)) + 2.0
    body = t * (volume_rate_hz * per_volume + wrench_rate_hz * per_wrench + pose_rate_hz * per_pose)
    return int(body * 1.05) + (8 << 20) + RESERVE_BYTES


def free_bytes(folder: str | os.PathLike) -> int:
    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def check_free_space(folder: str | os.PathLike, needed: int, what: str = "the experiment") -> int:
    """Free bytes in `folder`'s file system; DiskSpaceError when fewer than `needed`."""
    free = free_bytes(folder)
    if free < needed:
        raise DiskSpaceError(
            _errno.ENOSPC,
            f"not enough free space in {folder}: {free} bytes free ({free / 1e6:.1f} MB), "
            f"{what} needs about {needed} bytes ({needed / 1e6:.1f} MB); free some space or "
            "record to another folder (--out)",
        )
    return free
