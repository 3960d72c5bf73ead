"""A thread-safe GCS 2.0 client: commands, queries, ERR? checks, and an out-of-band stop.

Two locks: the query lock serialises command/answer/ERR? exchanges (one at a time per link, as
on the controller); the write lock only guards the bytes going out, so stop_now() can put #24 on
the wire while another thread sits in a query waiting for its answer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from . import codec
from .transport import ConnectionLost, Transport, open_transport


class HexapodError(RuntimeError):
    """Base of every hexapod driver error."""


class GcsError(HexapodError):
    """The controller reported an error (ERR? != 0) after `command`."""

    def __init__(self, code: int, command: str):
        self.code = code
        self.name, self.text = codec.error_info(code)
        self.command = command
        super().__init__(f"GCS error {code} ({self.name}: {self.text}) after {command!r}")

    def __eq__(self, other: object) -> bool:  # GcsError == 10, like PIPython's GCSError
        if isinstance(other, int):
            return self.code == other
        return NotImplemented

    __hash__ = RuntimeError.__hash__


class GcsTimeout(HexapodError):
    """No answer in time and ERR? reports no error: the link or the controller is stuck."""


class HexapodConnectionLost(HexapodError, ConnectionLost):
    """The connection is gone; nothing moves until reconnect()."""


class GcsClient:
    def __init__(
        self,
        transport: Transport | Callable[[], Transport] | str,
        read_timeout_s: float = 2.0,
        check_errors: bool = True,
        connect_timeout_s: float = 3.0,
    ):
        if isinstance(transport, str):
            url = transport
            self._factory: Callable[[], Transport] = lambda: open_transport(url, connect_timeout_s)
        elif isinstance(transport, Transport):
            t = transport
            self._factory = lambda: t
        else:
            self._factory = transport
        self.read_timeout_s = read_timeout_s
        self.check_errors = check_errors
        self._qlock = threading.RLock()
        self._wlock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._stops_pending = 0  # #24 written whose error 10 nobody has read yet
        self._buf = b""
        self._transport: Transport | None = None
        self.lost: str | None = None  # why the link was lost, None while healthy
        self.counters = {"commands": 0, "queries": 0, "failed_queries": 0, "stale_bytes": 0}

    # ------------------------------------------------------------------ link
    def open(self) -> None:
        with self._qlock, self._wlock:
            if self._transport is not None:
                self._transport.close()
            self._transport = None
            try:
                self._transport = self._factory()
            except ConnectionLost as e:
                self.lost = str(e)
                raise HexapodConnectionLost(str(e)) from e
            self._buf = b""
            self.lost = None
            with self._stop_lock:
                self._stops_pending = 0

    def close(self) -> None:
        with self._wlock:
            if self._transport is not None:
                self._transport.close()
            self._transport = None

    @property
    def connected(self) -> bool:
        return self._transport is not None and self.lost is None

    def _lose(self, err: Exception) -> HexapodConnectionLost:
        self.lost = str(err)
        return HexapodConnectionLost(
            f"connection to the hexapod lost ({err}); not safe to move until reconnect()"
        )

    def _link(self) -> Transport:
        if self.lost is not None:
            raise HexapodConnectionLost(
                f"connection to the hexapod lost ({self.lost}); not safe to move until reconnect()"
            )
        if self._transport is None:
            raise HexapodConnectionLost("not connected to the hexapod; call connect() first")
        return self._transport

    def _write(self, data: bytes) -> None:
        link = self._link()
        with self._wlock:
            try:
                link.write(data)
            except ConnectionLost as e:
                raise self._lose(e) from e

    def _read_answer(self, timeout_s: float) -> bytes | None:
        """One complete answer, or None if none completes within timeout_s."""
        link = self._link()
        deadline = time.monotonic() + timeout_s
        while True:
            answer, rest = codec.split_answer(self._buf)
            if answer is not None:
                self._buf = rest
                return answer
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                self._buf += link.read(left)
            except ConnectionLost as e:
                raise self._lose(e) from e

    def _drain(self) -> None:
        """Drop bytes nobody asked for (a late answer after a timeout) before a new exchange."""
        link = self._link()
        try:
            while data := link.read(0):
                self._buf += data
        except ConnectionLost as e:
            raise self._lose(e) from e
        if self._buf:
            self.counters["stale_bytes"] += len(self._buf)
            self._buf = b""

    # ------------------------------------------------------------------ errors
    def _error_code(self) -> int:
        self._write(codec.encode_command("ERR?"))
        answer = self._read_answer(self.read_timeout_s)
        if answer is None:
            raise GcsTimeout(f"no answer to ERR? within {self.read_timeout_s} s")
        return codec.parse_int(answer)

    def _check(self, command: str, code: int | None = None) -> None:
        """Raise the controller's error after `command`; error 10 of our own #24 is absorbed."""
        if code is None:
            code = self._error_code()
        if code == 10:
            with self._stop_lock:
                if self._stops_pending:
                    self._stops_pending = 0
                    return
        if code != 0:
            raise GcsError(code, command)

    def error(self) -> int:
        """ERR?: read and clear the controller's error code."""
        with self._qlock:
            self._drain()
            code = self._error_code()
            if code == 10:
                with self._stop_lock:
                    self._stops_pending = 0
            return code

    # ------------------------------------------------------------------ exchanges
    def command(self, data: bytes, check: bool | None = None, expect: int = 0) -> None:
        """Send a command with no answer, then ERR? (unless check=False).

        `expect` is an error the command is known to set (10 for STP and HLT) and is not raised.
        """
        text = codec.command_text(data.rstrip(b"\n"))
        with self._qlock:
            self._drain()
            self._write(data)
            self.counters["commands"] += 1
            if self.check_errors if check is None else check:
                code = self._error_code()
                if code != expect:
                    self._check(text, code)

    def query(
        self, data: bytes, check: bool | None = None, timeout_s: float | None = None
    ) -> bytes:
        """Send a query and return its complete answer.

        A failed query gets no answer (the controller only sets its error): on timeout we ask
        ERR? and raise the real error, or GcsTimeout when there is none.
        """
        text = codec.command_text(data.rstrip(b"\n"))
        timeout = self.read_timeout_s if timeout_s is None else timeout_s
        with self._qlock:
            self._drain()
            self._write(data)
            self.counters["queries"] += 1
            answer = self._read_answer(timeout)
            if answer is None:
                self.counters["failed_queries"] += 1
                code = self._error_code()
                self._check(text, code)
                if code == 10:  # our own #24 overwrote whatever made the query fail
                    raise HexapodError(f"no answer to {text!r}: stop_now() intervened (error 10)")
                raise GcsTimeout(f"no answer to {text!r} within {timeout} s and ERR? = {code}")
            if self.check_errors if check is None else check:
                self._check(text)
            return answer

    def stop_now(self) -> None:
        """#24 on the wire at once (write lock only), never waiting on a pending query.

        Its error 10 is cleared in wire order: here when the link is idle, otherwise by the
        next ERR? any thread reads (absorbed, not raised), so a safety thread calling this is
        never held up by another thread's query.
        """
        with self._stop_lock:
            self._stops_pending += 1
        self._write(codec.SINGLE_CHAR["#24"])
        if not self._qlock.acquire(blocking=False):
            return
        try:
            with self._stop_lock:
                if not self._stops_pending:
                    return  # a query's ERR? already read the 10
            code = self._error_code()
            if code == 10:
                with self._stop_lock:
                    self._stops_pending = 0
            elif code != 0:
                raise GcsError(code, "#24")
        finally:
            self._qlock.release()
