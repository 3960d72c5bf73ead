"""The FrameGrabber contract every OCT volume source follows (stream, replay, a vendor SDK adapter).

A FrameGrabber is a drivers.source.StreamSource whose producer is one thread running `_produce`.
It puts each Volume into a bounded queue with the drop_oldest policy (the oldest volume is dropped
and counted in `overflow` when nobody keeps up: live estimation wants the newest) and hands it to
the listeners first, in the producer thread, at once (where a stale-stream watchdog or the
recorder hooks in). Gaps in the device's frame_index are counted as dropped frames, so a lost
frame is always visible, whoever lost it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from drivers.source import SourceError, StreamSource

log = logging.getLogger("drivers.oct")
LOG_INTERVAL_S = 1.0  # at most one log line per event kind per second (with the count since)

# the grabbers' own counters, beside the common ones (drivers.source.COMMON_COUNTERS)
OCT_COUNTERS = ("corrupted", "reconnects", "disconnects", "resets")


class Volume(NamedTuple):
    frame_index: int
    t_device_ns: int  # acquisition start, device clock
    t_recv_ns: int  # host monotonic_ns when the frame arrived (a stream: its header's arrival)
    t_ns: int  # de-jittered host time of the middle of the acquisition window + latency offset
    data: np.ndarray  # uint16 (32, 32, 430) or as configured; read-only


class OCTError(SourceError):
    """An OCT source that cannot deliver (the message names the source and why)."""


class OCTConnectionError(OCTError):
    """The stream could not be opened or was lost."""


Listener = Callable[[Volume], None]
EventListener = Callable[[str, str], None]


class FrameGrabber(StreamSource):
    """Base of all grabbers: a StreamSource whose producer thread runs `_produce`.

    Lifecycle: `open()` (context-manager enter) connects or opens the source, `start()` starts the
    producer thread, `stop()` stops it (queued volumes stay readable), `close()` (exit) releases
    everything. `get(timeout)` returns the next Volume or None; iteration yields volumes until the
    grabber is stopped (or its source ends) and its queue is empty, and starts an unstarted one.
    """

    def __init__(self, queue_size: int = 240, counters: tuple[str, ...] = ()):
        super().__init__(
            name=type(self).__name__,
            queue_size=queue_size,
            overflow="drop_oldest",
            counters=(*OCT_COUNTERS, *counters),
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_index: int | None = None
        self._event_listeners: list[EventListener] = []
        self.events: deque[tuple[int, str, str]] = deque(maxlen=1000)
        self._logged: dict[str, list] = {}  # kind -> [monotonic time of its last line, not logged]

    # -- lifecycle ---------------------------------------------------------------------------
    def _start_source(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()

    def _stop_source(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)
        self._thread = None
        self._flush_log()

    def _close_source(self) -> None:
        self._stop_source()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- consumers ---------------------------------------------------------------------------
    def add_event_listener(self, fn: EventListener) -> None:
        """fn(kind, detail) for disconnects, reconnects, corrupted frames and gaps."""
        self._event_listeners.append(fn)

    # -- producer side -----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._produce()
        except Exception as e:  # a producer bug must be visible, not a silent dead thread
            self._event("error", f"{type(e).__name__}: {e}")
            log.exception("%s producer failed", type(self).__name__)
        finally:
            self._wake_consumers()  # a get() waiting on a source that ended returns at once

    def _produce(self) -> None:
        """The producer: loop until self._stop is set, _track_index and _deliver each volume."""
        raise NotImplementedError

    def _wake(self) -> None:
        """Unblock the producer (subclasses close a socket, set an event, ...)."""

    def _event(self, kind: str, detail: str) -> None:
        self.events.append((time.monotonic_ns(), kind, detail))
        self._log_event(kind, detail)
        for fn in list(self._event_listeners):
            try:
                fn(kind, detail)
            except Exception as e:
                self.n["listener_errors"] += 1
                self.listener_exceptions.append(e)

    def _log_event(self, kind: str, detail: str) -> None:
        """One line per kind per LOG_INTERVAL_S: a stream of bad frames must not flood stderr.
        The next line says how many were not logged; stop() logs what is left."""
        now = time.monotonic()
        state = self._logged.setdefault(kind, [-float("inf"), 0])
        if now - state[0] < LOG_INTERVAL_S:
            state[1] += 1
            return
        more = f" (and {state[1]} more {kind} not logged since)" if state[1] else ""
        state[0], state[1] = now, 0
        level = logging.INFO if kind in ("connected", "reconnected") else logging.WARNING
        log.log(level, "%s: %s: %s%s", type(self).__name__, kind, detail, more)

    def _flush_log(self) -> None:
        for kind, state in self._logged.items():
            if state[1]:
                log.warning(
                    "%s: %s: %d more not logged (see counters)", type(self).__name__, kind, state[1]
                )
                state[1] = 0

    def _track_index(self, frame_index: int) -> bool:
        """Count gaps; a frame_index that goes backwards is a device restart (returns True)."""
        last = self._last_index
        self._last_index = frame_index
        if last is None:
            return False
        if frame_index <= last:
            self.n["resets"] += 1
            self._event("reset", f"frame_index {frame_index} after {last}: device restarted")
            return True
        gap = frame_index - last - 1
        if gap:
            self.n["dropped"] += gap
            self._event("gap", f"{gap} frames lost between frame_index {last} and {frame_index}")
        return False

    def _wait_room(self) -> bool:
        """Block until the queue has room (offline sources lose nothing); False when stopped."""
        return super()._wait_room(self._stop)

    def _deliver(self, vol: Volume) -> Volume:
        self.n["received"] += 1
        return super()._deliver(vol)

    def _on_listener_error(self, e: BaseException) -> None:
        log.error("%s: listener failed: %s: %s", type(self).__name__, type(e).__name__, e)
