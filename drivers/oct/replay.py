"""ReplayGrabber: the volumes of a recorded experiment file, at their recorded rate.

So the live pipeline (estimator, display, safety watchdog) runs offline on real data. Reads the
schema-1 datasets /oct/volume, /oct/frame_index, /oct/t_ns (and /oct/t_recv_ns when present)
with h5py directly, one volume at a time (a file being written in SWMR mode works too: it replays
what was flushed when it was opened). realtime=False replays as fast as the consumer reads and
never drops (the producer waits for room in the queue); realtime=True behaves like a live source.

Times: a recording has no device clock, so t_device_ns is the recorded t_ns. With rebase=True
(the default when realtime) t_ns and t_device_ns are shifted onto the host clock of this run (the
first volume at the moment replay starts), so staleness checks against time.monotonic_ns() work;
t_recv_ns is always the moment the volume is emitted.
"""

from __future__ import annotations

import time

import h5py
import numpy as np

from drivers.oct.grabber import FrameGrabber, OCTError, Volume


class ReplayGrabber(FrameGrabber):
    def __init__(
        self,
        path,
        realtime: bool = True,
        speed: float = 1.0,
        rebase: bool | None = None,
        queue_size: int = 240,
    ):
        super().__init__(queue_size)
        if speed <= 0:
            raise ValueError(f"speed = {speed}: must be > 0")
        self.path = str(path)
        self.realtime = realtime
        self.speed = float(speed)
        self.rebase = realtime if rebase is None else rebase
        self._file: h5py.File | None = None
        self.n_volumes = 0
        self.done = False

    def _open_source(self) -> None:
        if self._file is not None:
            return
        try:
            f = h5py.File(self.path, "r", swmr=True, locking=False)
        except OSError as e:
            raise OCTError(f"replay {self.path}: cannot open ({e})") from e
        for name in ("oct/volume", "oct/frame_index", "oct/t_ns"):
            if name not in f:
                f.close()
                raise OCTError(f"replay {self.path}: dataset /{name} missing (schema 1 needs it)")
        n = [f[name].shape[0] for name in ("oct/volume", "oct/frame_index", "oct/t_ns")]
        if len(set(n)) != 1:
            f.close()
            raise OCTError(f"replay {self.path}: /oct datasets differ in length {n}")
        self._file = f
        self.n_volumes = n[0]

    def _close_source(self) -> None:
        super()._close_source()
        if self._file is not None:
            self._file.close()
            self._file = None

    def _produce(self) -> None:
        f = self._file
        if f is None:
            raise OCTError(f"replay {self.path}: start() before open()")
        vols = f["oct/volume"]
        index = np.asarray(f["oct/frame_index"][:], dtype=np.int64)
        t_rec = np.asarray(f["oct/t_ns"][:], dtype=np.int64)
        if self.n_volumes == 0:
            self.done = True
            return
        t0_host = time.monotonic_ns()
        shift = t0_host - int(t_rec[0]) if self.rebase else 0
        for i in range(self.n_volumes):
            if self._stop.is_set():
                return
            if self.realtime:
                due = t0_host + int((int(t_rec[i]) - int(t_rec[0])) / self.speed)
                wait = (due - time.monotonic_ns()) / 1e9
                if wait > 0 and self._stop.wait(wait):
                    return
            elif not self._wait_room():  # as fast as the consumer reads, nothing dropped
                return
            data = vols[i]
            data.flags.writeable = False
            self._track_index(int(index[i]))
            t = int(t_rec[i]) + shift
            self._deliver(Volume(int(index[i]), t, time.monotonic_ns(), t, data))
        self.done = True
        self._event("end", f"replay {self.path}: {self.n_volumes} volumes")
