"""The one stream-source contract: every streaming device of drivers/ behaves the same.

python-can's BusABC is the model: this base writes the behaviour once, and each source implements
only its producer (the thread that reads the device) and its open/start/stop/close steps. The
Net F/T clients (drivers.ftsensor: RDT over UDP, CAN) and every OCT grabber (drivers.oct:
stream, replay, a vendor grabber) are StreamSources; `drivers.ftsensor.ForceSensor` is the face
of its client's.

- Lifecycle, a context manager: `open()` (on enter; connect, bind, open the file: a wrong
  address fails here), `start()` (the stream flows; opens first when needed), `stop()` (queued
  items stay readable), `close()` (on exit; stops first). `running` says whether it flows.
- Listeners run in the producer thread, at once, before the item is queued (the safety check,
  watchdogs, the recorder): `add_listener(fn)` (fn(item)), `add_stall_listener(fn)` (fn(info),
  kind "stall" when no item was accepted for the stale period, "resumed" when one is),
  `add_fault_listener(fn)` (fn(info): the stream cannot be trusted). A listener's exception is
  counted in `listener_errors` (the latest few in `listener_exceptions`) and never stops the
  producer.
- A bounded queue (`queue_size`) with a declared overflow policy: `drop_newest` (a full queue
  refuses the new item: what is queued is never rewritten, e.g. the force record stream) or
  `drop_oldest` (the oldest goes, the newest is queued: live consumers want the newest, e.g.
  volumes); either way counted in `overflow`, and the producer never waits for a consumer.
  `get(timeout)` (the oldest item, or None), `drain()` (all queued items), and iteration: items
  until the source is stopped (or ends) and its queue is empty. Iterating a source that was never
  started starts it; iterating a closed one raises SourceError: never an empty iteration.
- `counters`: one dict with the same names everywhere (COMMON_COUNTERS; each source adds its
  own): `received` (items that came from the device, accepted or not), `delivered` (items
  queued), `overflow` (items the queue's policy dropped), `dropped` (items the device produced
  that never arrived: gaps in its counter), `malformed` (items that could not be decoded),
  `listener_errors`, `stalls` (stalls opened).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

COMMON_COUNTERS = (
    "received",
    "delivered",
    "overflow",
    "dropped",
    "malformed",
    "listener_errors",
    "stalls",
)
OVERFLOW_POLICIES = ("drop_newest", "drop_oldest")

Listener = Callable[[Any], None]
InfoListener = Callable[[dict], None]


class SourceError(RuntimeError):
    """A stream source that cannot deliver (the message names the source and why)."""


class StreamSource:
    """Base of every stream source; subclasses implement their producer and lifecycle steps.

    Subclass hooks (all optional): `_open_source()` (idempotent: called by every open()),
    `_start_source()`, `_stop_source()`, `_close_source()`, `running` (a property), and
    `_extra_counters()` (counts kept elsewhere, merged into `counters`). The producer calls
    `_deliver(item)` for each accepted item, `_alive(t_recv_ns)` before it when stall detection is
    on (stale_ns), `check_stall(now_ns)` on every pass of its loop, and `_fault(info)`.
    """

    # slots: the producer's hot attributes are read on every item, and an instance with more
    # than 30 attributes in its __dict__ loses CPython's fast attribute access; subclasses keep
    # a __dict__ for their own
    __slots__ = (
        "name",
        "queue_size",
        "overflow_policy",
        "_drop_newest",
        "n",
        "listeners",
        "stall_listeners",
        "fault_listeners",
        "listener_exceptions",
        "faults",
        "stalls",
        "stale_ns",
        "period_ns",
        "stalled",
        "last_t_recv_ns",
        "_queue",
        "_cond",
        "_lock",
        "_waiters",
        "_room_waiters",
        "_started",
        "_closed",
        "__dict__",
        "__weakref__",
    )

    def __init__(
        self,
        *,
        name: str,
        queue_size: int,
        overflow: str,
        counters: Iterable[str] = (),
        stale_ns: int | None = None,
        period_ns: float | None = None,
    ):
        if queue_size < 1:
            raise ValueError(f"queue_size = {queue_size}: must be >= 1")
        if overflow not in OVERFLOW_POLICIES:
            raise ValueError(f"overflow = {overflow!r}: must be one of {OVERFLOW_POLICIES}")
        self.name = name
        self.queue_size = int(queue_size)
        self.overflow_policy = overflow
        self._drop_newest = overflow == "drop_newest"
        self.n: dict[str, int] = dict.fromkeys((*COMMON_COUNTERS, *counters), 0)
        self.listeners: list[Listener] = []
        self.stall_listeners: list[InfoListener] = []
        self.fault_listeners: list[InfoListener] = []
        self.listener_exceptions: deque[BaseException] = deque(maxlen=8)
        self.faults: deque[dict] = deque(maxlen=256)
        self.stalls: deque[dict] = deque(maxlen=256)
        self.stale_ns = stale_ns
        self.period_ns = period_ns
        self.stalled = False
        self.last_t_recv_ns: int | None = None  # of the latest accepted item
        self._queue: deque = deque()
        self._cond = threading.Condition()
        self._lock = threading.Lock()
        self._waiters = 0  # consumers waiting in get(): only then does the producer notify
        self._room_waiters = 0  # producers waiting for room (offline sources that never drop)
        self._started = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self):
        if self._closed:
            raise SourceError(f"{self.name}: open() after close()")
        self._open_source()
        return self

    def start(self) -> None:
        self.open()
        self._start_source()
        self._started = True

    def stop(self) -> None:
        self._stop_source()
        self._wake_consumers()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self.running:
                self.stop()
        except SourceError:
            pass  # closing anyway: the device is released below
        finally:
            self._close_source()
            self._wake_consumers()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def running(self) -> bool:
        return self._started and not self._closed

    @property
    def closed(self) -> bool:
        return self._closed

    def _open_source(self) -> None:
        pass

    def _start_source(self) -> None:
        pass

    def _stop_source(self) -> None:
        pass

    def _close_source(self) -> None:
        pass

    # -- consumers ---------------------------------------------------------------------------
    def add_listener(self, fn: Listener) -> None:
        """fn(item) runs in the producer thread for every item, at once, before it is queued."""
        self.listeners.append(fn)

    def add_stall_listener(self, fn: InfoListener) -> None:
        """fn(info) in the producer thread when a stall opens ("stall") and ends ("resumed")."""
        self.stall_listeners.append(fn)

    def add_fault_listener(self, fn: InfoListener) -> None:
        """fn(info) in the producer thread for each stream fault."""
        self.fault_listeners.append(fn)

    @property
    def counters(self) -> dict:
        """A snapshot: the common names (COMMON_COUNTERS) and the source's own."""
        return {**self.n, **self._extra_counters()}

    def _extra_counters(self) -> dict:
        return {}

    def get(self, timeout: float | None = None):
        """The oldest queued item, waiting up to timeout s (None: while the source runs); None
        when there is none."""
        q = self._queue
        try:
            item = q.popleft()
        except IndexError:
            if timeout is not None and timeout <= 0:
                return None
        else:
            if self._room_waiters:
                self._wake_producer()
            return item
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiters += 1
            try:
                while not q:
                    if not self.running:
                        return None
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    self._cond.wait(0.5 if left is None else min(left, 0.5))
                item = q.popleft()
            finally:
                self._waiters -= 1
        if self._room_waiters:
            self._wake_producer()
        return item

    def drain(self) -> list:
        q = self._queue
        out = []
        try:
            while True:
                out.append(q.popleft())
        except IndexError:
            pass
        if self._room_waiters:
            self._wake_producer()
        return out

    def __iter__(self) -> Iterator:
        if self._closed:
            raise SourceError(f"{self.name}: iterated after close(): nothing can arrive")
        if not self._started:
            self.start()  # an unstarted source would yield nothing: start it
        while True:
            item = self.get(timeout=0.5)
            if item is not None:
                yield item
            elif not self.running and not self._queue:
                return

    # -- producer side -----------------------------------------------------------------------
    def _deliver(self, item):
        """Hand on one accepted item (producer thread): listeners at once, then the queue."""
        n = self.n
        for fn in self.listeners:
            try:
                fn(item)
            except Exception as e:  # a listener bug must not stop acquisition; it is counted
                n["listener_errors"] += 1
                self.listener_exceptions.append(e)
                self._on_listener_error(e)
        q = self._queue
        if len(q) >= self.queue_size:
            n["overflow"] += 1
            if self._drop_newest:
                return item
            try:
                q.popleft()
            except IndexError:  # a consumer took it meanwhile
                pass
        q.append(item)  # deque.append is atomic; the lock is only for waiters
        n["delivered"] += 1
        if self._waiters:
            with self._cond:
                self._cond.notify()
        return item

    def _on_listener_error(self, e: BaseException) -> None:
        """A listener raised (already counted); subclasses may log it."""

    def _notify(self, listeners: list, info) -> None:
        for fn in listeners:
            try:
                fn(info)
            except Exception as e:
                self.n["listener_errors"] += 1
                self.listener_exceptions.append(e)
                self._on_listener_error(e)

    def _fault(self, info: dict) -> None:
        """A stream fault (producer thread): kept in `faults`, handed to the fault listeners."""
        self.faults.append(info)
        self._notify(self.fault_listeners, info)

    def _wait_room(self, stop: threading.Event) -> bool:
        """Block until the queue has room (offline sources lose nothing); False when stopped."""
        with self._cond:
            self._room_waiters += 1
            try:
                while len(self._queue) >= self.queue_size:
                    if stop.is_set():
                        return False
                    self._cond.wait(0.1)
            finally:
                self._room_waiters -= 1
        return not stop.is_set()

    def _wake_producer(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _wake_consumers(self) -> None:
        with self._cond:
            self._cond.notify_all()

    # -- stalls: judged on the time since the latest *accepted* item --------------------------
    def _stall_detail(self) -> dict:
        """What a source adds to a stall's info (e.g. the last sequence number)."""
        return {}

    def _alive(self, t_recv_ns: int) -> None:
        """An item was accepted at t_recv_ns: ends an open stall."""
        if self.stalled:
            self._end_stall(t_recv_ns)
        self.last_t_recv_ns = t_recv_ns

    def check_stall(self, now_ns: int | None = None) -> bool:
        """Opens a stall once no item was *accepted* for stale_ns; the producer calls it on every
        pass of its loop, whatever arrived: items that are rejected never keep it quiet."""
        if self.stalled or self.last_t_recv_ns is None or self.stale_ns is None:
            return self.stalled
        now = time.monotonic_ns() if now_ns is None else now_ns
        if now - self.last_t_recv_ns >= self.stale_ns:
            self.stalled = True
            self.n["stalls"] += 1
            info = {
                "kind": "stall",
                "t_ns": now,
                "last_t_recv_ns": self.last_t_recv_ns,
                **self._stall_detail(),
                "periods": (now - self.last_t_recv_ns) / self.period_ns if self.period_ns else None,
                "duration_ns": None,
            }
            with self._lock:
                self.stalls.append(info)
            self._notify(self.stall_listeners, info)
        return self.stalled

    def _end_stall(self, t_recv_ns: int) -> None:
        self.stalled = False
        with self._lock:
            info = self.stalls[-1]
            info["duration_ns"] = t_recv_ns - info["last_t_recv_ns"]
        self._notify(self.stall_listeners, {**info, "kind": "resumed"})

    def _reset_stall(self) -> None:
        """A new stream (after start): no stall open across the restart."""
        self.stalled = False
        self.last_t_recv_ns = None


__all__ = ["COMMON_COUNTERS", "OVERFLOW_POLICIES", "SourceError", "StreamSource"]
