"""Shared pieces of the hexapod tests: a scripted transport and a started mock."""

from __future__ import annotations

import threading
import time

from drivers.hexapod.transport import ConnectionLost, Transport


class ScriptedTransport(Transport):
    """Asserts the exact bytes written, in order, and replies with scripted answers.

    `script` is a list of (expected_write, reply); reply None means the device stays silent.
    """

    url = "scripted://"

    def __init__(self, script: list[tuple[bytes, bytes | None]]):
        self.script = list(script)
        self.written: list[bytes] = []
        self._pending = b""
        self._cv = threading.Condition()
        self.closed = False

    def write(self, data: bytes) -> None:
        with self._cv:
            self.written.append(data)
            assert self.script, f"unexpected write {data!r}: script is finished"
            expected, reply = self.script.pop(0)
            assert data == expected, f"wrote {data!r}, expected {expected!r}"
            if reply:
                self._pending += reply
            self._cv.notify_all()

    def read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not self._pending:
                if self.closed:
                    raise ConnectionLost("scripted transport closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    return b""
                self._cv.wait(left)
            data, self._pending = self._pending, b""
            return data

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def done(self) -> bool:
        return not self.script


def wait_until(pred, timeout_s: float = 5.0, interval_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval_s)
    return pred()
