"""What both transports share: the sample type, sequence accounting and delivery.

Delivery runs in the transport's receive thread and never blocks on a consumer: listeners run at
once (the safety check), the queue is bounded and an overflow is counted, never waited for.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

from drivers.clockfit import ClockFit

from .codec import STATUS_ERROR, STATUS_LATCHED, STATUS_SATURATION


class FTSensorError(RuntimeError):
    """The force sensor cannot deliver: no data, a bad answer, a closed transport."""


class WrenchSample(NamedTuple):
    t_ns: int  # de-jittered host time (ClockFit of t_recv_ns against ft_sequence)
    t_recv_ns: int  # host receive time, time.monotonic_ns()
    rdt_sequence: int
    ft_sequence: int
    status: int  # uint32 status word
    counts: tuple  # 6 ints Fx..Tz
    wrench: tuple  # 6 floats, SI (N, N·m), sensor frame, no software processing


class SequenceTracker:
    """rdt_sequence accounting with the 2^32 wrap.

    A gap adds to `lost`; a record from inside a recent gap arrives late and is counted
    `out_of_order` (and leaves `lost`, since it was not lost); any other repeat is a duplicate.
    Late and repeated records are dropped: the stream handed on is strictly increasing.
    """

    def __init__(self, history: int = 4096):
        self.history = history
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None
        self.missing: deque[int] = deque()
        self._missing_set: set[int] = set()
        self.lost = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.accepted = 0

    def accept(self, seq: int) -> bool:
        """True when seq is the next new record (to be handed on)."""
        last = self.last
        if last is None:
            self.last = seq
            self.accepted += 1
            return True
        diff = (seq - last) & 0xFFFFFFFF
        if diff >= 1 << 31:
            diff -= 1 << 32
        if diff == 1:
            self.last = seq
            self.accepted += 1
            return True
        if diff > 1:
            self.lost += diff - 1
            if diff - 1 <= self.history:
                for k in range(1, diff):
                    m = (last + k) & 0xFFFFFFFF
                    self.missing.append(m)
                    self._missing_set.add(m)
                while len(self.missing) > self.history:
                    self._missing_set.discard(self.missing.popleft())
            self.last = seq
            self.accepted += 1
            return True
        if diff < 0 and seq in self._missing_set:
            self._missing_set.discard(seq)
            self.lost -= 1
            self.out_of_order += 1
        else:
            self.duplicates += 1
        return False


class Delivery:
    """Time-stamps, queues and fans out samples; owns the counters and the stall monitor."""

    def __init__(self, rate_hz: float, queue_size: int, stale_periods: int):
        self.period_ns = 1e9 / rate_hz
        self.stale_ns = int(stale_periods * self.period_ns)
        # refit about every 100 ms of stream: the fit cost per record stays flat at any rate
        self.clock = ClockFit(self.period_ns, wrap_bits=32, refit_every=max(16, int(rate_hz / 10)))
        self.queue_size = int(queue_size)
        self._queue: deque[WrenchSample] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._waiters = 0
        self.listeners: list[Callable[[WrenchSample], None]] = []
        self.stall_listeners: list[Callable[[dict], None]] = []
        self.stalls: list[dict] = []
        self.last_t_recv_ns: int | None = None
        self.last_ft_sequence: int | None = None
        self.stalled = False
        self._lock = threading.Lock()
        self.n = {
            "received": 0,
            "delivered": 0,
            "overflow": 0,
            "malformed": 0,
            "saturated": 0,
            "latched": 0,
            "errors": 0,
            "listener_errors": 0,
            "stalls": 0,
        }
        self.last_status = 0
        self.listener_exceptions: deque[BaseException] = deque(maxlen=8)

    def deliver(self, t_recv_ns: int, rdt_seq: int, ft_seq: int, status: int, counts, wrench):
        """Hand on one accepted record (receive thread)."""
        n = self.n
        if self.stalled:
            self._end_stall(t_recv_ns)
        t_ns = self.clock.update(ft_seq, t_recv_ns)
        s = WrenchSample(t_ns, t_recv_ns, rdt_seq, ft_seq, status, counts, wrench)
        self.last_t_recv_ns = t_recv_ns
        self.last_ft_sequence = ft_seq
        if status:
            self.last_status = status
            if status & STATUS_SATURATION:
                n["saturated"] += 1
            if status & STATUS_LATCHED:
                n["latched"] += 1
            if status & ~(STATUS_ERROR | STATUS_LATCHED) & 0xFFFFFFFF:
                n["errors"] += 1
        else:
            self.last_status = 0
        for fn in self.listeners:
            try:
                fn(s)
            except Exception as e:  # a listener bug must not stop acquisition; it is counted
                n["listener_errors"] += 1
                self.listener_exceptions.append(e)
        if len(self._queue) >= self.queue_size:
            n["overflow"] += 1
        else:
            self._queue.append(s)  # deque.append is atomic; the lock is only for waiters
            n["delivered"] += 1
            if self._waiters:
                with self._cond:
                    self._cond.notify()
        return s

    def check_stall(self, now_ns: int | None = None) -> bool:
        """Called when no record came for a while; opens a stall after stale_periods periods."""
        if self.stalled or self.last_t_recv_ns is None:
            return self.stalled
        now = time.monotonic_ns() if now_ns is None else now_ns
        if now - self.last_t_recv_ns >= self.stale_ns:
            self.stalled = True
            self.n["stalls"] += 1
            info = {
                "kind": "stall",
                "t_ns": now,
                "last_t_recv_ns": self.last_t_recv_ns,
                "last_ft_sequence": self.last_ft_sequence,
                "periods": (now - self.last_t_recv_ns) / self.period_ns,
                "duration_ns": None,
            }
            with self._lock:
                self.stalls.append(info)
            self._notify_stall(info)
        return self.stalled

    def _end_stall(self, t_recv_ns: int) -> None:
        self.stalled = False
        with self._lock:
            info = self.stalls[-1]
            info["duration_ns"] = t_recv_ns - info["last_t_recv_ns"]
        self._notify_stall({**info, "kind": "resumed"})

    def _notify_stall(self, info: dict) -> None:
        for fn in self.stall_listeners:
            try:
                fn(info)
            except Exception as e:
                self.n["listener_errors"] += 1
                self.listener_exceptions.append(e)

    def get(self, timeout: float | None = None) -> WrenchSample | None:
        """The oldest queued sample, waiting up to timeout s (None: forever); None if none."""
        q = self._queue
        try:
            return q.popleft()
        except IndexError:
            if timeout is not None and timeout <= 0:
                return None
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiters += 1
            try:
                while not q:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    self._cond.wait(left)
                return q.popleft()
            finally:
                self._waiters -= 1

    def drain(self) -> list[WrenchSample]:
        q = self._queue
        out = []
        try:
            while True:
                out.append(q.popleft())
        except IndexError:
            return out

    def reset_stream(self) -> None:
        """A new stream (after start): no stall open across the restart."""
        self.stalled = False
        self.last_t_recv_ns = None
