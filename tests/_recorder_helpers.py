"""Sample types and a stand-alone writer process for the recorder tests.

Run as a script (`python tests/_recorder_helpers.py OUT.h5`) it records a paced 60 Hz volume and
500 Hz wrench stream through a Recorder and prints `put <frame_index> <monotonic_ns>` for every
volume handed over, so a test can SIGKILL it and check what the file kept.
"""

from __future__ import annotations

import sys
import time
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
