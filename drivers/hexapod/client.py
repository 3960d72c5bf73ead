"""A thread-safe GCS 2.0 client: commands, queries, ERR? checks, and an out-of-band stop.

Two locks: the query lock serialises command/answer/ERR? exchanges (one at a time per link, as
on the controller); the write lock only guards the bytes going out, so stop_now() can put #24 on
the wire while another thread sits in a query waiting for its answer.

Nothing here waits without a bound. Every write has the transport's write timeout; a write that
times out leaves the link in an unknown state (part of a command may have left), so the link is
marked lost. stop_now() waits for the write lock only while its holder is making progress, and
at most stop_timeout_s in all: a holder that waits for room (the controller is not taking what
it is sent) gets #24 put next to it and its link cut behind the byte (transport.py explains why
that is safe for the controller's parser), and a #24 the OS will not take in time is a
StopNotDelivered naming the link, the byte and the bound. An answer is bounded by bytes
(codec.MAX_ANSWER_BYTES, codec.MAX_LINE_BYTES), and so is the drain of bytes nobody asked for;
past a bound the framing is lost: ProtocolError, and the link is marked lost.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable

from . import codec
from .errors import HexapodError, MotionRefused, ProtocolError
from .transport import (
    DEFAULT_WRITE_TIMEOUT_S,
    ConnectionLost,
    Transport,
    check_seconds,
    open_transport,
)

DEFAULT_STOP_TIMEOUT_S = 0.2
STOP_LOCK_POLL_S = 0.005  # stop_now() looks this often whether the write lock's holder is stuck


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


class StopNotDelivered(HexapodConnectionLost):
    """stop_now() could not hand #24 to the OS within its bound; the link is cut and lost."""

    def __init__(self, url: str, byte: bytes, timeout_s: float, reason: object):
        self.url, self.byte, self.timeout_s = url, byte, timeout_s
        super().__init__(
            f"#24 (immediate stop, byte {byte[0]:#04x}) not delivered to {url} within "
            f"{timeout_s:g} s: {reason}; the link is cut, not safe to move until reconnect()"
        )


class GcsClient:
    def __init__(
        self,
        transport: Transport | Callable[[], Transport] | str,
        read_timeout_s: float = 2.0,
        check_errors: bool = True,
        connect_timeout_s: float = 3.0,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
        stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
        max_answer_bytes: int = codec.MAX_ANSWER_BYTES,
        max_line_bytes: int = codec.MAX_LINE_BYTES,
    ):
        # write_timeout_s goes to the transports this client opens from a URL; a Transport
        # passed in keeps its own
        write_timeout_s = check_seconds("write_timeout_s", write_timeout_s)
        self.stop_timeout_s = check_seconds("stop_timeout_s", stop_timeout_s)
        if isinstance(transport, str):
            url = transport
            self._factory: Callable[[], Transport] = lambda: open_transport(
                url, connect_timeout_s, write_timeout_s
            )
        elif isinstance(transport, Transport):
            t = transport
            self._factory = lambda: t
        else:
            self._factory = transport
        self.read_timeout_s = read_timeout_s
        self.check_errors = check_errors
        self.max_answer_bytes = int(max_answer_bytes)
        self.max_line_bytes = int(max_line_bytes)
        self._qlock = threading.RLock()
        self._wlock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._stops_pending = 0  # #24 written whose error 10 nobody has read yet
        self._buf = b""
        self._scan = 0  # how far _buf is known to hold no complete answer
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
            self._buf, self._scan = b"", 0
            self.lost = None
            with self._stop_lock:
                self._stops_pending = 0

    def close(self) -> None:
        link = self._transport
        if not self._wlock.acquire(timeout=0.1):
            if link is not None:
                link.cut()  # a write that cannot leave: end it now rather than at its timeout
            self._wlock.acquire()
        try:
            if self._transport is not None:
                self._transport.close()
            self._transport = None
        finally:
            self._wlock.release()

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

    def _write(self, data: bytes, gate: Callable[[], bool] | None = None) -> None:
        link = self._link()
        with self._wlock:
            if gate is not None and not gate():  # the lock stop_now() writes #24 under
                text = codec.command_text(data.rstrip(b"\n"))
                raise MotionRefused(
                    f"{text!r} not sent: the motion gate is closed (a stop was decided)"
                )
            try:
                link.write(data)
            except ConnectionLost as e:
                raise self._lose(e) from e

    def _garbled(self, what: str, seen: bytes) -> ProtocolError:
        """The controller is not speaking GCS framing: the link is lost until reconnect()."""
        url = self._transport.url if self._transport is not None else "the hexapod"
        shown = f"{seen[:64]!r}{'...' if len(seen) > 64 else ''}"
        self.lost = f"protocol error: {what} from {url}: {shown}"
        self._buf, self._scan = b"", 0
        return ProtocolError(
            f"{what} from {url}: {shown}; the framing is lost, not safe to move until reconnect()"
        )

    def _read_answer(self, timeout_s: float, text: str = "") -> bytes | None:
        """One complete answer, or None if none completes within timeout_s; ProtocolError (and
        the link lost) past max_answer_bytes or max_line_bytes."""
        link = self._link()
        deadline = time.monotonic() + timeout_s
        while True:
            answer, rest = codec.split_answer(self._buf, self._scan)
            if answer is not None:
                self._buf, self._scan = rest, 0
                if len(answer) > self.max_answer_bytes:
                    raise self._garbled(
                        f"answer to {text!r} longer than {self.max_answer_bytes} bytes", answer
                    )
                if max(map(len, answer.split(b"\n"))) > self.max_line_bytes:
                    raise self._garbled(
                        f"answer to {text!r} with a line longer than {self.max_line_bytes} bytes",
                        answer,
                    )
                return answer
            buf = self._buf
            self._scan = len(buf)
            if len(buf) > self.max_answer_bytes:
                raise self._garbled(
                    f"answer to {text!r} longer than {self.max_answer_bytes} bytes without its end",
                    buf,
                )
            if len(buf) - buf.rfind(b"\n") - 1 > self.max_line_bytes:
                raise self._garbled(
                    f"answer to {text!r} with a line longer than {self.max_line_bytes} bytes "
                    "without LF",
                    buf,
                )
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                self._buf += link.read(left)
            except ConnectionLost as e:
                raise self._lose(e) from e

    def _drain(self) -> None:
        """Drop bytes nobody asked for (a late answer after a timeout) before a new exchange.

        Bounded: more than two of the longest answers, or bytes still coming after the read
        timeout, is a controller that floods, not a late answer (ProtocolError, link lost).
        """
        link = self._link()
        stale, seen = len(self._buf), self._buf[:64]
        limit = 2 * self.max_answer_bytes
        deadline = time.monotonic() + self.read_timeout_s
        try:
            while True:
                if stale > limit or time.monotonic() > deadline:
                    self.counters["stale_bytes"] += stale
                    raise self._garbled(
                        f"{stale} bytes nobody asked for (more than {limit}, or still coming "
                        f"after {self.read_timeout_s:g} s)",
                        seen,
                    )
                data = link.read(0)
                if not data:
                    break
                if len(seen) < 64:
                    seen += data[: 64 - len(seen)]
                stale += len(data)
        except ConnectionLost as e:
            raise self._lose(e) from e
        if stale:
            self.counters["stale_bytes"] += stale
        self._buf, self._scan = b"", 0

    # ------------------------------------------------------------------ errors
    def _error_code(self) -> int:
        self._write(codec.encode_command("ERR?"))
        answer = self._read_answer(self.read_timeout_s, "ERR?")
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
    def command(
        self,
        data: bytes,
        check: bool | None = None,
        expect: int = 0,
        gate: Callable[[], bool] | None = None,
    ) -> None:
        """Send a command with no answer, then ERR? (unless check=False).

        `expect` is an error the command is known to set (10 for STP and HLT) and is not raised.
        `gate()` (a motion command's) is asked under the write lock, just before the bytes leave:
        False raises MotionRefused and nothing is written.
        """
        text = codec.command_text(data.rstrip(b"\n"))
        with self._qlock:
            self._drain()
            self._write(data, gate)
            self.counters["commands"] += 1
            if self.check_errors if check is None else check:
                code = self._error_code()
                if code != expect:
                    self._check(text, code)

    def probe(self, data: bytes, timeout_s: float) -> bytes | None:
        """The bytes exactly as given (a partial line, a lone single-character command), then
        the one answer that completes within timeout_s (none when 0), or None.

        For `rig doctor --confirm`, which asks the controller what the documentation does not
        settle: no line feed is added, no ERR? follows, and what comes back is not judged.
        """
        with self._qlock:
            self._drain()
            self._write(data)
            return self._read_answer(timeout_s, codec.command_text(data)) if timeout_s > 0 else None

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
            answer = self._read_answer(timeout, text)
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

    def _lock_for_stop(self, link: Transport, deadline: float) -> bool:
        """The write lock, while its holder makes progress and until the deadline; False when
        the holder waits for room the controller does not make (or time is up)."""
        while True:
            if self._wlock.acquire(timeout=STOP_LOCK_POLL_S):
                return True
            if link.congested or time.monotonic() >= deadline:
                return False

    def stop_now(self) -> None:
        """#24 handed to the OS within stop_timeout_s, never waiting on a pending query or on a
        write that cannot leave; StopNotDelivered (the link then cut and lost) when it cannot.

        Returning means the byte is on its way: queued behind at most the few commands the
        controller has not read yet (the transport's max_unsent). A writer found waiting for room
        is cut behind the byte, and the link is lost until reconnect(). On a link already lost
        #24 is still tried (it never hurts) and HexapodConnectionLost is raised all the same.

        Its error 10 is never read here: the next ERR? any thread sends absorbs it (not raised),
        so the thread that trips (a receive thread, a watchdog) never waits on an answer, even
        from a controller that has gone silent.
        """
        byte = codec.SINGLE_CHAR["#24"]
        link = self._transport
        if link is None:
            raise HexapodConnectionLost(
                "not connected to the hexapod (#24 not sent); connect() first"
            )
        lost_before = self.lost
        with self._stop_lock:
            self._stops_pending += 1
        deadline = time.monotonic() + self.stop_timeout_s
        locked = self._lock_for_stop(link, deadline)
        try:
            try:
                link.write_stop(byte, deadline - time.monotonic(), cut=not locked)
            except ConnectionLost as e:
                with contextlib.suppress(Exception):
                    link.cut()  # whatever is queued stays; nothing more follows it
                err = StopNotDelivered(link.url, byte, self.stop_timeout_s, e)
                self.lost = str(err)
                raise err from e
        finally:
            if locked:
                self._wlock.release()
        if lost_before is not None:
            raise HexapodConnectionLost(
                f"connection to the hexapod lost ({lost_before}); #24 was written to the lost "
                "link anyway, unconfirmed; not safe to move until reconnect()"
            )
        if not locked:
            self.lost = (
                f"stop_now() found a write to {link.url} that could not leave (the controller "
                "is not taking what it is sent) and cut the link behind #24"
            )
            return
