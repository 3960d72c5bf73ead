"""Every catchable signal stops the hexapod first, then ends the session in order.

A signal to `rig session` (Ctrl-C, `kill`, systemd or a container stop, the terminal closing)
must never leave the hexapod finishing its last MOV. Two things could delay the stop if the
Python-level handler sent it: the handler runs only in the main thread, between bytecodes (not
while the main thread is inside a long C call), and it would have to take locks the interrupted
main thread may hold. So the stop is sent from a watcher thread woken by the C-level handler
through `signal.set_wakeup_fd`: the byte is written the instant the signal arrives, whatever the
main thread is doing, and the watcher needs nothing the main thread holds.

The Python-level handler then waits (bounded) until the watcher has handed the stop to the OS,
and raises `SessionSignal` (a KeyboardInterrupt, so every path that ends a session on Ctrl-C ends
it on any signal) to unwind: the open file is closed with its status, the children are stopped,
and the process exits with 128 + the signal's number. A second signal while that runs is counted
and sent as another stop, never raised into the cleanup that keeps the recorded data.

    with SignalStop() as guard:
        guard.stop = lambda name: session.stop_for_signal(name)   # once there is a hexapod
        ...
    guard.signum   # the first signal received, or None

Closing a file is never cut short by a signal: inside `deferred()` (the recorder's close, the
session's close) the first signal is held, and `raise_pending()` raises it at the procedure's
next safe point (before any move, before the operator is asked).
"""

from __future__ import annotations

import contextlib
import signal
import socket
import threading
from collections.abc import Callable
from typing import Any

CAUGHT = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
STOP_WAIT_S = 1.0  # the handler waits this long for the watcher's stop before unwinding anyway

_active: SignalStop | None = None  # the guard installed in this process, if any


class SessionSignal(KeyboardInterrupt):
    """A caught signal, unwinding the session once the hexapod has been told to stop."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        self.name = signal.Signals(self.signum).name
        super().__init__(self.name)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class SignalStop:
    """The session's handler of SIGINT, SIGTERM, SIGHUP and SIGQUIT (main thread only).

    `stop(name)` is called from the watcher thread for every signal received; it must be safe
    from any thread (the stop latch's trip, or the hexapod driver's stop_now()). Until it is
    set, a signal only unwinds: nothing has connected, so nothing moves."""

    def __init__(self, stop: Callable[[str], Any] | None = None, say: Callable[[str], Any] = print):
        self.stop = stop
        self.say = say
        self.signum: int | None = None
        self.received: list[int] = []  # every signal, in order
        self.stop_errors: list[str] = []
        self._sent = threading.Event()  # the watcher has run stop() for the first signal
        self._old_handlers: dict[int, Any] = {}
        self._old_wakeup = -1
        self._reader: socket.socket | None = None
        self._writer: socket.socket | None = None
        self._watcher: threading.Thread | None = None
        self._depth = 0  # nesting of deferred() blocks
        self._pending: int | None = None  # a signal held by deferred(), for raise_pending()
        self._outer: SignalStop | None = None

    # ------------------------------------------------------------------ install and remove
    def __enter__(self) -> SignalStop:
        global _active
        self._outer = _active
        if threading.current_thread() is not threading.main_thread():
            return self  # only the main thread may set handlers: a session run from a thread
            # (a test, a notebook's worker) leaves signals to its process, and stop() is unused
        self._reader, self._writer = socket.socketpair()
        self._writer.setblocking(False)  # the C handler must never block on a full buffer
        self._old_wakeup = signal.set_wakeup_fd(self._writer.fileno(), warn_on_full_buffer=False)
        self._watcher = threading.Thread(target=self._watch, name="signal-stop", daemon=True)
        self._watcher.start()
        for s in CAUGHT:
            self._old_handlers[s] = signal.signal(s, self._handle)
        _active = self
        return self

    def __exit__(self, *exc) -> None:
        global _active
        if self._watcher is None:
            return
        _active = self._outer
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(self._old_wakeup)
        with contextlib.suppress(OSError):
            self._writer.send(b"\0")  # wakes the watcher, which ends on the zero byte
        if self._watcher is not None:
            self._watcher.join(2.0)
        for sock in (self._reader, self._writer):
            if sock is not None:
                sock.close()

    # ------------------------------------------------------------------ the two halves
    def _watch(self) -> None:
        """Runs stop() for each signal byte the C-level handler writes; ends on a zero byte."""
        while True:
            try:
                data = self._reader.recv(64)
            except OSError:
                return
            for signum in data:
                if signum == 0:
                    return
                self._stop(signum)

    def _stop(self, signum: int) -> None:
        stop, name = self.stop, signal.Signals(signum).name
        try:
            if stop is not None:
                stop(name)
        except Exception as e:  # recorded; the unwinding goes on and closes everything
            self.stop_errors.append(f"{name}: stop failed: {type(e).__name__}: {e}")
        finally:
            self._sent.set()

    def _handle(self, signum: int, frame: Any) -> None:
        """Main thread: the first signal unwinds (once its stop is out); later ones do not."""
        self.received.append(signum)
        if self.signum is not None:
            self.say(f"{signal.Signals(signum).name}: the hexapod is stopped; closing the files")
            return
        self.signum = signum
        self._sent.wait(STOP_WAIT_S)
        if self._depth > 0:
            self._pending = signum
            return
        raise SessionSignal(signum)

    @property
    def exit_status(self) -> int | None:
        return None if self.signum is None else 128 + self.signum


@contextlib.contextmanager
def deferred():
    """A block the first signal does not interrupt (closing a file): the signal is held, its
    stop already sent, and `raise_pending()` raises it at the procedure's next safe point."""
    guard = _active
    if guard is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    guard._depth += 1
    try:
        yield
    finally:
        guard._depth -= 1


def raise_pending() -> None:
    """SessionSignal for a signal held by `deferred()`, in the main thread; else nothing."""
    guard = _active
    if guard is None or guard._pending is None:
        return
    if threading.current_thread() is threading.main_thread():
        signum, guard._pending = guard._pending, None
        raise SessionSignal(signum)
