"""Sample types and a stand-alone writer process for the recorder tests.

Run as a script (`python tests/_recorder_helpers.py OUT.h5`) it records a paced 60 Hz volume and
500 Hz wrench stream through a Recorder and prints `put <frame_index> <monotonic_ns>` for every
volume handed over, so a test can SIGKILL it and check what the file kept.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

SHAPE = (8, 8, 64)


class Vol(NamedTuple):
    frame_index: int
    t_ns: int
    t_recv_ns: int
    data: np.ndarray


class Wr(NamedTuple):
    t_ns: int
    t_recv_ns: int
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple
    wrench: tuple


def vol(i: int, t_ns: int, shape=SHAPE) -> Vol:
    data = np.full(shape, i % 65536, np.uint16)
    return Vol(i, t_ns, t_ns + 3_000_000, data)


def wr(k: int, t_ns: int) -> Wr:
    return Wr(t_ns, t_ns + 500_000, k, 1000 + k, 0, (k, -k, 2 * k, 0, 0, 0), (0.0,) * 6)


def make_writer(path, **kw):
    from recorder.writer import ExperimentWriter

    args = dict(
        session_id="s1",
        experiment_index=3,
        rig_config_text="[tool]\nmass_kg = 0.012\n",
        trajectory_json={"kind": "sine", "amplitude_mm": 1.5},
        software_version="0.1.0",
        volume_shape=SHAPE,
    )
    args.update(kw)
    return ExperimentWriter(path, **args)


def record(path, n_volumes: int, flush_every: int = 8, shape=SHAPE, **kw) -> None:
    """A closed file as a session writes it: volume i full of i + 1, 8 wrench rows per volume,
    flushed every `flush_every` volumes (so early chunks and index blocks land early in it)."""
    w = make_writer(path, volume_shape=shape, **kw)
    t0 = 10**12
    for i in range(n_volumes):
        t = t0 + i * 16_666_667
        w.append_volume(i, t, t + 3_000_000, np.full(shape, i + 1, np.uint16))
        w.append_label(0.01 * i, [0.0, 0.0, 0.01 * i], True)
        k = 8 * i + np.arange(8)
        w.append_wrenches(t0 + k * 2_000_000, t0 + k * 2_000_000 + 500_000, k, k, [0] * 8,
                          np.zeros((8, 6), int), np.zeros((8, 6)), np.zeros((8, 3)))  # fmt: skip
        if (i + 1) % flush_every == 0:
            w.flush()
    w.close("complete")


@contextlib.contextmanager
def small_filesystem(folder: Path, size_mb: int):
    """A real file system of `size_mb` at `folder` (tmpfs; root only): yields True when it is
    mounted, False when this machine cannot mount (the caller then limits file sizes with
    RLIMIT_FSIZE instead, a real limit of the kernel's too)."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        yield False
        return
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(folder)],
                       capture_output=True, text=True)  # fmt: skip
    if r.returncode != 0:
        yield False
        return
    try:
        yield True
    finally:
        if subprocess.run(["umount", str(folder)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def main(path: str) -> None:
    from recorder.recorder import Recorder

    rec = Recorder(make_writer(path, flush_interval_s=0.25)).start()
    t0 = time.monotonic_ns()
    k = 0
    i = 0
    while True:
        now = time.monotonic_ns()
        while t0 + k * 2_000_000 <= now:
            t = t0 + k * 2_000_000
            rec.put_wrench(wr(k, t), tip=(0.0, 0.0, 1e-9 * (t - t0)))
            k += 1
        if t0 + i * 16_666_667 <= now - 4_000_000:
            t = t0 + i * 16_666_667
            rec.put_volume(vol(i, t))
            print(f"put {i} {time.monotonic_ns()}", flush=True)
            i += 1
        time.sleep(0.001)


if __name__ == "__main__":
    main(sys.argv[1])
