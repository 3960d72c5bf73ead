"""A stand-in for the OCT computer's acquisition code: what `rig oct-adapter --source` calls.

    rig oct-adapter --source docs/examples/oct_source.py:next_volume --listen tcp://0.0.0.0:50100

Replace the body of `next_volume` with the vendor software's call that waits for the next
finished volume. Keep its contract: no argument; block until a volume has been acquired; return
`(volume, t_start_ns)` (or `(volume, t_start_ns, frame_index)` where the device counts its own
frames), the volume a numpy array of the adapter's `--shape` and `--dtype`, `t_start_ns` the
acquisition start on this computer's clock in integer nanoseconds.

This stand-in paces itself at 60 volumes a second and draws a bright surface line that moves
with time over a fixed speckle pattern, so a grabber on the other end sees a changing picture.
"""

from __future__ import annotations

import time

import numpy as np

SHAPE = (32, 32, 430)  # the adapter's default --shape (x, y, depth)
RATE_HZ = 60.0

_period_ns = int(1e9 / RATE_HZ)
_speckle = np.random.default_rng(0).integers(200, 2000, size=SHAPE, dtype=np.uint16)
_next_start_ns = time.monotonic_ns()


def next_volume() -> tuple[np.ndarray, int]:
    global _next_start_ns
    t_start = _next_start_ns
    _next_start_ns += _period_ns
    wait_ns = _next_start_ns - time.monotonic_ns()  # "acquiring": the scan ends one period later
    if wait_ns > 0:
        time.sleep(wait_ns / 1e9)
    else:  # fell behind (a loaded computer): restart the pacing instead of a burst
        _next_start_ns = time.monotonic_ns()
    volume = _speckle.copy()
    depth = 150 + int(40 * np.sin(t_start / 1e9))  # the surface, 150 +- 40 samples deep
    volume[:, :, depth : depth + 3] = 60000
    return volume, t_start
