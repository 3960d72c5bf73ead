"""The hexapod driver against hostile controllers: one that stops reading, floods, never ends a
line, answers in bytes that are not text, or answers at random; and the C-887 mock against a
client that never reads its answers.

Every bound asserted here is a bound on a safety property (the stop leaves in bounded time, a bad
controller costs bounded time and memory), not a benchmark: each is several times what the
driver needs and far below what the defect it guards against took.
"""

from __future__ import annotations

import os
import select
import socket
import sys
import threading
import time
import tracemalloc
import tty

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.hexapod import (
    GcsClient,
    Hexapod,
    HexapodConnectionLost,
    HexapodError,
    ProtocolError,
    StopNotDelivered,
    codec,
    transport,
)
from drivers.hexapod.transport import Transport
from mocks.hexapod import HexapodMock
from rig.safety import StopLatch
from tests._hexapod_helpers import wait_until

STOP_BOUND_S = 2.0  # stop_now() returns (or raises its clear error) within this
MOV = b"MOV X 1.25 Y -2.5 Z 3.125 U 0.5 V -0.25 W 1\n"


# ---------------------------------------------------------------- hostile controllers


class SilentController:
    """Accepts connections and reads nothing until read_all() is called.

    A small receive buffer (set before listen, so accepted sockets inherit it) makes the client's
    writes block after a few hundred kilobytes instead of several megabytes.
    """

    def __init__(self):
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(4)
        self.port = self.srv.getsockname()[1]
        self.url = f"tcp://127.0.0.1:{self.port}"
        self.conns: list[socket.socket] = []

    def accept(self, timeout_s: float = 5.0) -> socket.socket:
        self.srv.settimeout(timeout_s)
        conn, _ = self.srv.accept()
        self.conns.append(conn)
        return conn

    def read_all(self, conn: socket.socket, timeout_s: float = 10.0) -> bytes:
        """Everything the client sent, up to its end of stream (or the timeout)."""
        data = bytearray()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            conn.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                chunk = conn.recv(1 << 20)
            except TimeoutError:
                break
            except OSError:
                break
            if not chunk:
                return bytes(data)
            data += chunk
        raise AssertionError(f"no end of stream from the client within {timeout_s} s")

    def close(self) -> None:
        for c in self.conns:
            c.close()
        self.srv.close()


class ReplyController:
    """A plain socket server: each received command (a line, or a single byte < 0x20) is
    answered with reply(command); `greeting` is sent at once on accept (a controller that
    talks first). Stops with close()."""

    def __init__(self, reply=None, greeting=None):
        self.reply = reply or (lambda cmd: None)
        self.greeting = greeting  # callable(conn, stop_event) run in the connection's thread
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(8)
        self.port = self.srv.getsockname()[1]
        self.url = f"tcp://127.0.0.1:{self.port}"
        self.received: list[bytes] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        t = threading.Thread(target=self._accept_loop, name="hostile-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def _accept_loop(self) -> None:
        self.srv.settimeout(0.05)
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conns.append(conn)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, conn: socket.socket) -> None:
        try:
            if self.greeting is not None:
                self.greeting(conn, self._stop)
                return
            buf = b""
            conn.settimeout(0.05)
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(65536)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                buf += chunk
                commands, buf = codec.split_commands(buf)
                for cmd in commands:
                    self.received.append(cmd)
                    answer = self.reply(cmd)
                    if answer is not None:
                        if callable(answer):
                            answer(conn, self._stop)
                        else:
                            conn.sendall(answer)
        except OSError:
            return  # the client went away

    def close(self) -> None:
        self._stop.set()
        self.srv.close()
        for t in self._threads:
            t.join(5)
        for c in self._conns:
            c.close()


def _in_thread(fn, *args):
    """Run fn in a daemon thread; returns (thread, box) with box['result'|'error'], box['dt']."""
    box: dict = {}

    def run():
        t0 = time.monotonic()
        try:
            box["result"] = fn(*args)
        except BaseException as e:  # noqa: BLE001 - the test inspects whatever came out
            box["error"] = e
        box["dt"] = time.monotonic() - t0

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


def _stream_movs(hx: Hexapod, counter: list[int]) -> None:
    while True:
        hx.client.command(MOV)
        counter[0] += 1


def _wait_until_blocked(counter: list[int], quiet_s: float = 0.3, timeout_s: float = 20.0):
    """Until the streamer's command count has not moved for quiet_s: its write is blocked."""
    deadline = time.monotonic() + timeout_s
    last, since = counter[0], time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.02)
        if counter[0] != last:
            last, since = counter[0], time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
    raise AssertionError(f"the streamer never blocked ({counter[0]} commands written)")


# ---------------------------------------------------------------- (a) a controller that stops reading


@pytest.mark.parametrize(
    "unsent_bound",
    [transport.TCP_MAX_UNSENT, None],
    ids=["unsent-bounded", "os-buffer-full"],
)
def test_stop_now_is_bounded_while_a_write_is_blocked_on_a_controller_that_never_reads(
    unsent_bound,
):
    """The stop goes through the rig's StopLatch, as in a session. With the transport's bound
    on unsent bytes the OS buffer keeps room for #24, which is delivered; without it (an OS that
    does not report TIOCOUTQ) the writes fill the OS buffer, #24 cannot be handed over, and the
    latch records the clear error."""
    ctl = SilentController()
    hx = Hexapod(ctl.url, check_errors=False, write_timeout_s=30.0, stop_timeout_s=0.3)
    hx.client.open()
    hx.client._transport.max_unsent = unsent_bound
    conn = ctl.accept()
    try:
        counter = [0]
        streamer, sbox = _in_thread(_stream_movs, hx, counter)
        _wait_until_blocked(counter)
        assert streamer.is_alive(), f"the streamer ended early: {sbox.get('error')!r}"

        latch = StopLatch(hx.stop_now)
        stopper, box = _in_thread(latch.trip, "force limit", "hostile test")
        stopper.join(STOP_BOUND_S + 3)
        assert not stopper.is_alive(), "stop_now() still blocked behind the stuck write"
        assert box["dt"] < STOP_BOUND_S, f"stop_now() took {box['dt']:.2f} s"
        assert box["result"] is True and latch.is_set()

        # the stuck writer does not outlive the stop (its write timeout is 30 s)
        streamer.join(STOP_BOUND_S)
        assert not streamer.is_alive(), "the stuck writer still blocked after stop_now()"
        assert isinstance(sbox["error"], HexapodConnectionLost)
        assert not hx.safe_to_move
        with pytest.raises(HexapodConnectionLost, match="reconnect"):
            hx.move({"X": 1.0})

        data = ctl.read_all(conn)  # the controller reads at last
        if sys.platform == "linux" and unsent_bound is not None:  # TIOCOUTQ is known there:
            assert latch.stop_error is None, latch.stop_error  # the bound kept room for #24
        # without the bound, whether the full OS buffer has room for #24 is the kernel's (it
        # did once on CI in a slow spell): either outcome is checked below
        if latch.stop_error is not None:  # not handed over: the clear error, and no 0x18
            e = latch.stop_error
            assert isinstance(e, StopNotDelivered) and isinstance(e, HexapodError), repr(e)
            assert "127.0.0.1" in str(e) and "0x18" in str(e) and "0.3 s" in str(e)
            assert e.url == ctl.url and e.byte == b"\x18" and e.timeout_s == 0.3
            assert f"stop_now failed: {e}" in latch.tripped.detail
            assert b"\x18" not in data
        else:
            # #24 reached the controller, once, and not one byte of a command follows it
            assert data.count(b"\x18") == 1
            before, after = data.split(b"\x18")
            assert after == b"", f"{len(after)} bytes after #24: {after[:60]!r}"
            *lines, partial = before.split(b"\n")
            assert lines and all(line + b"\n" == MOV for line in lines)
            # at most the start of the cut command, never a whole one
            assert MOV.startswith(partial)
            # and what was queued ahead of the stop is bounded (the stale commands it stops)
            assert unsent_bound is None or len(before) < 1 << 20
    finally:
        ctl.close()  # unblocks today's sendall, if it is still stuck
        hx.close()


def test_a_write_that_cannot_leave_marks_the_link_lost_and_stop_now_still_returns_or_raises():
    ctl = SilentController()
    hx = Hexapod(ctl.url, check_errors=False, write_timeout_s=0.3, stop_timeout_s=0.2)
    hx.client.open()
    ctl.accept()
    try:
        counter = [0]
        streamer, sbox = _in_thread(_stream_movs, hx, counter)
        streamer.join(20)
        assert not streamer.is_alive(), "a write blocked forever: no write timeout"
        e = sbox["error"]
        assert isinstance(e, HexapodConnectionLost), repr(e)
        assert "timed out after 0.3 s" in str(e) and "not safe to move until reconnect" in str(e)
        assert not hx.safe_to_move
        sent_before = counter[0]
        with pytest.raises(HexapodConnectionLost):
            hx.move({"X": 1.0})
        assert counter[0] == sent_before
        # the stop still tries (a #24 never hurts) and tells the truth: the link is lost
        t0 = time.monotonic()
        with pytest.raises(HexapodConnectionLost) as se:
            hx.stop_now()
        assert time.monotonic() - t0 < STOP_BOUND_S
        assert "#24" in str(se.value)
        # reconnect() gives a fresh, healthy link
        hx.client.open()
        ctl.accept()
        assert hx.safe_to_move
        hx.client.command(MOV)
    finally:
        ctl.close()
        hx.close()


def test_stop_now_on_an_idle_link_never_waits_for_an_answer_from_a_controller_gone_silent():
    """The tripping thread (a receive thread, a watchdog) must not wait for ERR?: a controller
    that takes #24 but answers nothing holds it for no longer than the write."""
    ctl = SilentController()
    hx = Hexapod(ctl.url, check_errors=False, read_timeout_s=30.0, stop_timeout_s=0.2)
    hx.client.open()
    conn = ctl.accept()
    try:
        t0 = time.monotonic()
        hx.stop_now()  # idle link: the byte leaves; no ERR? is sent, none is awaited
        took = time.monotonic() - t0
        assert took < STOP_BOUND_S, f"stop_now() waited {took:.1f} s on a silent controller"
        conn.settimeout(5.0)
        assert conn.recv(64) == codec.SINGLE_CHAR["#24"]  # only the stop, no ERR? behind it
    finally:
        ctl.close()
        hx.close()


def test_close_is_bounded_while_a_write_is_blocked():
    ctl = SilentController()
    hx = Hexapod(ctl.url, check_errors=False, write_timeout_s=30.0)
    hx.client.open()
    ctl.accept()
    try:
        counter = [0]
        streamer, _ = _in_thread(_stream_movs, hx, counter)
        _wait_until_blocked(counter)
        closer, box = _in_thread(hx.close)
        closer.join(STOP_BOUND_S + 3)
        assert not closer.is_alive() and box["dt"] < STOP_BOUND_S, "close() waited on the write"
        streamer.join(STOP_BOUND_S)
        assert not streamer.is_alive()
    finally:
        ctl.close()
        hx.close()


@pytest.fixture
def silent_pty():
    """A pseudo-terminal whose controller end is never read (a serial controller that hangs)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def _read_pty(master: int, until: float) -> bytes:
    """What reaches the controller's end of the pty until `until` (monotonic)."""
    data = bytearray()
    while time.monotonic() < until:
        ready, _, _ = select.select([master], [], [], 0.02)
        if ready:
            try:
                data += os.read(master, 65536)
            except OSError:
                break
    return bytes(data)


def test_serial_stop_now_is_bounded_while_a_write_is_blocked(silent_pty):
    """The pty fills (a pty reports no TIOCOUTQ, so the OS buffer is the only bound): the writer
    waits with part of a command sent. The controller end resumes reading 0.1 s into the stop,
    so #24 gets in within the stop's 0.3 s: it must arrive once, last, with no byte of the cut
    command after it (or, if the machine is too loaded for that, the clear error)."""
    master, path = silent_pty
    hx = Hexapod(
        f"serial://{path}?baud=115200", check_errors=False, write_timeout_s=30.0, stop_timeout_s=0.3
    )
    hx.client.open()
    try:
        counter = [0]
        streamer, sbox = _in_thread(_stream_movs, hx, counter)
        _wait_until_blocked(counter)
        assert streamer.is_alive(), f"the streamer ended early: {sbox.get('error')!r}"
        stopper, box = _in_thread(hx.stop_now)
        time.sleep(0.1)
        data = _read_pty(master, time.monotonic() + STOP_BOUND_S + 1)
        stopper.join(STOP_BOUND_S + 5)
        assert not stopper.is_alive(), "stop_now() still blocked behind the stuck serial write"
        assert box["dt"] < STOP_BOUND_S, f"stop_now() took {box['dt']:.2f} s"
        streamer.join(STOP_BOUND_S)
        assert not streamer.is_alive() and isinstance(sbox["error"], HexapodConnectionLost)
        assert not hx.safe_to_move
        if "error" in box:
            e = box["error"]
            assert isinstance(e, StopNotDelivered) and "0x18" in str(e) and path in str(e), repr(e)
            assert b"\x18" not in data
        else:
            assert data.count(b"\x18") == 1 and data.endswith(b"\x18"), data[-80:]
            *lines, partial = data[:-1].split(b"\n")
            assert all(line + b"\n" == MOV for line in lines) and MOV.startswith(partial)
    finally:
        hx.close()


def test_serial_write_timeout_marks_the_link_lost(silent_pty):
    _, path = silent_pty
    hx = Hexapod(f"serial://{path}?baud=115200", check_errors=False, write_timeout_s=0.3)
    hx.client.open()
    try:
        counter = [0]
        streamer, sbox = _in_thread(_stream_movs, hx, counter)
        streamer.join(10)
        assert not streamer.is_alive(), "a serial write blocked for 10 s"
        e = sbox["error"]
        assert isinstance(e, HexapodConnectionLost) and "timed out after 0.3 s" in str(e), repr(e)
        assert not hx.safe_to_move
    finally:
        hx.close()


# ---------------------------------------------------------------- (b) a controller that floods


def _flood(pattern: bytes):
    chunk = pattern * (16384 // len(pattern))

    def greeting(conn: socket.socket, stop: threading.Event) -> None:
        conn.settimeout(1.0)
        while not stop.is_set():
            conn.sendall(chunk)
            # no pause: the flood keeps the socket full, held back only by the client

    return greeting


def _bounded(fn, bound_s: float):
    """fn() in a thread under tracemalloc: (box, peak bytes allocated while it ran)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        t, box = _in_thread(fn)
        t.join(bound_s + 3)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert not t.is_alive(), f"still running after {bound_s + 3} s"
    return box, peak


@pytest.mark.parametrize("pattern", [b"0\n", b"x", b"X=1 \n"], ids=["answers", "no-lf", "lines"])
def test_connect_to_a_flooding_controller_fails_fast_with_a_protocol_error(pattern):
    ctl = ReplyController(greeting=_flood(pattern))
    hx = Hexapod(ctl.url, read_timeout_s=1.0)
    try:
        box, peak = _bounded(hx.connect, 3.0)
        e = box.get("error")
        assert box["dt"] < 3.0, f"connect() took {box['dt']:.2f} s"
        assert peak < 8 << 20, f"{peak / 1e6:.1f} MB allocated against a flood"
        if pattern == b"0\n" and not isinstance(e, ProtocolError):
            # a flood of well-formed answers: where the drain found the socket empty for a
            # moment, the flood answered the queries, and identify() refuses what it said
            assert isinstance(e, HexapodError) and "SAI? = ['0']" in str(e), repr(e)
        else:
            assert isinstance(e, ProtocolError) and isinstance(e, HexapodError), repr(e)
            assert repr(pattern)[2:-1] in str(e)  # names what was seen
            assert not hx.safe_to_move
    finally:
        ctl.close()
        hx.close()


class EndlessTransport(Transport):
    """A link whose reads never run dry: every read returns more of `pattern`."""

    url = "endless://"

    def __init__(self, pattern: bytes):
        self.chunk = pattern * (65536 // len(pattern))
        self.written: list[bytes] = []

    def write(self, data: bytes, timeout_s: float | None = None) -> None:
        self.written.append(data)

    def read(self, timeout_s: float) -> bytes:
        return self.chunk

    def close(self) -> None:
        pass


def test_the_drain_of_bytes_nobody_asked_for_is_bounded():
    """Deterministic (no socket timing): a controller whose answers never stop before a query.
    Today's drain reads forever and keeps everything; it must stop past two answers' worth."""
    c = GcsClient(EndlessTransport(b"0\n"), read_timeout_s=1.0)
    c.open()
    box, peak = _bounded(lambda: c.query(b"CSV?\n"), 2.0)
    e = box.get("error")
    assert isinstance(e, ProtocolError), repr(e)
    assert box["dt"] < 2.0 and peak < 8 << 20
    assert "nobody asked for" in str(e) and "0\\n0\\n" in str(e) and "endless://" in str(e)
    assert c._transport.written == []  # the query was never sent into the flood
    assert not c.connected


# ---------------------------------------------------------------- (c) a line that never ends


def _endless(start: bytes, body: bytes):
    def answer(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(start)
        chunk = body * (8192 // len(body))
        t_end = time.monotonic() + 15
        while not stop.is_set() and time.monotonic() < t_end:
            conn.sendall(chunk)
            time.sleep(0.01)

    return answer


@pytest.mark.parametrize(
    "body, bound",
    [(b"0", codec.MAX_LINE_BYTES), (b"X=1.000000 \n", codec.MAX_ANSWER_BYTES)],
    ids=["endless-line", "endless-answer"],
)
def test_an_answer_that_never_ends_is_a_protocol_error_at_its_bound(body, bound):
    ctl = ReplyController(reply=lambda cmd: _endless(b"2", body) if cmd == b"CSV?" else None)
    hx = Hexapod(ctl.url, read_timeout_s=5.0)
    try:
        box, peak = _bounded(hx.connect, 2.0)
        e = box.get("error")
        assert isinstance(e, ProtocolError), repr(e)
        assert box["dt"] < 2.0, f"connect() took {box['dt']:.2f} s (read timeout 5 s)"
        assert str(bound) in str(e) and "CSV?" in str(e)
        assert peak < 8 << 20
        assert not hx.safe_to_move  # the framing is lost: nothing moves until reconnect()
    finally:
        ctl.close()
        hx.close()


def test_a_long_multi_line_answer_within_the_bound_is_read():
    lines = [f"line {i:05d} " + "x" * 40 for i in range(1000)]  # ~50 KiB, like a big HLP?
    answer = codec.format_answer(lines)
    assert len(answer) < codec.MAX_ANSWER_BYTES
    ctl = ReplyController(reply=lambda cmd: answer if cmd == b"HLP?" else b"0\n")
    c = GcsClient(ctl.url, read_timeout_s=2.0)
    c.open()
    try:
        assert codec.answer_lines(c.query(b"HLP?\n")) == lines
    finally:
        ctl.close()
        c.close()


# ---------------------------------------------------------------- (d) bytes that are not text


NON_TEXT = {  # bytes cp1252 (PIPython's code page) leaves undefined
    "CSV?": b"2.\x81\n",
    "*IDN?": b"Physik Instrumente, C-887\x8d\n",
    "POS? X Y Z U V W": b"X=1 \nY=\x90 \nZ=0 \nU=0 \nV=0 \nW=0\n",
    "ERR?": b"\x9d\n",
}


@pytest.mark.parametrize("query", list(NON_TEXT))
def test_a_non_text_answer_is_a_protocol_error_not_a_unicode_error(query):
    good = {
        b"CSV?": b"2.0\n",
        b"*IDN?": b"Physik Instrumente, C-887.52, 1, 1\n",
        b"ERR?": b"0\n",
    }

    def reply(cmd):
        if cmd.decode("latin-1") == query:
            return NON_TEXT[query]
        return good.get(cmd, b"X=0 \nY=0 \nZ=0 \nU=0 \nV=0 \nW=0\n")

    ctl = ReplyController(reply=reply)
    c = GcsClient(ctl.url, read_timeout_s=1.0)
    c.open()
    try:
        answer = c.query((query + "\n").encode()) if query != "ERR?" else None
        with pytest.raises(ProtocolError, match="cp1252|not text"):
            if query == "CSV?":
                codec.parse_float(answer)
            elif query == "*IDN?":
                codec.answer_lines(answer)
            elif query == "ERR?":
                c.error()
            else:
                codec.parse_axis_values(answer, codec.AXES)
        if query != "ERR?":  # a complete answer, only its text is bad: the framing is intact
            assert c.connected
            assert c.error() == 0
    finally:
        ctl.close()
        c.close()


# ---------------------------------------------------------------- (e) random answers


PIECES = [b"X=", b"Y=", b"1.5", b"-2", b"e999", b"0", b"1", b" \n", b"\n", b"\r", b" ", b"="]
PIECES += [b"\x81", b"\xb1", b"\xb0", b"\x00", b"\x18", b"ALL", b"2.0", b"0x3F", b"9" * 40]
PIECES += [b"\xe9", b"\t"]
ANSWERS = st.one_of(
    st.binary(max_size=300),
    st.lists(st.sampled_from(PIECES), max_size=40).map(b"".join),
)
CALLS = {
    "position": lambda hx: hx.position(),
    "target": lambda hx: hx.target(),
    "is_moving": lambda hx: hx.is_moving(),
    "is_ready": lambda hx: hx.is_ready(),
    "error": lambda hx: hx.error(),
    "velocity": lambda hx: hx.velocity(),
    "servo_state": lambda hx: hx.servo_state(),
    "on_target": lambda hx: hx.on_target(),
    "referenced": lambda hx: hx.referenced(),
    "identify": lambda hx: hx.identify(),
    "servo": lambda hx: hx.servo(True),
    "halt": lambda hx: hx.halt(),
    "stop_now": lambda hx: hx.stop_now(),
}


@pytest.fixture(scope="module")
def random_controller():
    box = {"answer": b"0\n"}
    ctl = ReplyController(reply=lambda cmd: box["answer"])
    yield ctl, box
    ctl.close()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(answer=ANSWERS, call=st.sampled_from(sorted(CALLS)))
def test_random_answers_parse_or_raise_the_drivers_error_and_never_hang(
    random_controller, answer, call
):
    ctl, box = random_controller
    box["answer"] = answer
    hx = Hexapod(ctl.url, read_timeout_s=0.05, write_timeout_s=0.5, stop_timeout_s=0.2)
    hx.client.open()
    t0 = time.monotonic()
    try:
        CALLS[call](hx)
    except HexapodError:
        pass  # the driver's own error: ProtocolError, GcsError, GcsTimeout, ...
    except Exception as e:  # noqa: BLE001 - anything else is the failure under test
        raise AssertionError(f"{call} on answer {answer!r} raised {type(e).__name__}: {e}") from e
    finally:
        hx.close()
    # identify() is up to 7 queries, each at most read timeout + ERR? read timeout
    assert time.monotonic() - t0 < 3.0


def test_numbers_that_are_not_finite_or_absurdly_long_are_protocol_errors():
    with pytest.raises(ProtocolError):
        codec.parse_float(b"1e999\n")
    with pytest.raises(ProtocolError):
        codec.parse_axis_values(b"X=-1e400\n", ["X"])
    with pytest.raises(ProtocolError):
        codec.parse_int(b"9" * 5000 + b"\n")  # int() alone raises a bare ValueError here
    assert codec.parse_int(b"-1024\n") == -1024


def test_a_controller_answering_pos_in_another_order_is_read_by_axis_name_over_tcp():
    """A controller that answers `POS? X Y Z U V W` in its own order: each value is the axis
    its row names (by row position, Z would be read as X), and an answer without Z is the
    driver's ProtocolError naming the answer; the link stays usable after it."""
    box = {"pos": b"Z=3.5 \nY=2 \nX=1 \nW=-6 \nV=5 \nU=-4\n"}
    ctl = ReplyController(reply=lambda cmd: box["pos"] if cmd == b"POS? X Y Z U V W" else b"0\n")
    hx = Hexapod(ctl.url, read_timeout_s=1.0)
    hx.client.open()
    try:
        assert tuple(hx.position()) == (1.0, 2.0, 3.5, -4.0, 5.0, -6.0)
        box["pos"] = b"X=1 \nY=2 \nU=-4 \nV=5 \nW=-6\n"
        with pytest.raises(ProtocolError, match=r"axis 'Z' missing from b'X=1 \\nY=2 "):
            hx.position()
        box["pos"] = b"W=0 \nV=0 \nU=0 \nZ=0 \nY=0 \nX=7\n"
        assert hx.position().x == 7.0 and hx.client.connected
    finally:
        ctl.close()
        hx.close()


# ---------------------------------------------------------------- the mock against a hostile client


def test_the_mock_bounds_what_it_buffers_for_a_client_that_never_reads():
    from mocks.hexapod import server as mock_server

    m = HexapodMock(serial=False, reference_time_s=0.0)
    m.start()
    try:
        n = 4000  # ~5 MB of HLP? answers
        with socket.create_connection(("127.0.0.1", m.port), timeout=5) as s:
            s.sendall(b"HLP?\n" * n)
            assert wait_until(lambda: m.counters["commands"] > 0, 5)
            time.sleep(0.5)  # let the mock do all it will do for a client that does not read
            links = [k for k in m._links.values() if k.kind == "tcp"]
            held = max(len(k.outbuf) for k in links)
            assert held <= mock_server.MAX_OUTBUF + 2048, f"{held} bytes of answers held"
            # another client is still served meanwhile
            with socket.create_connection(("127.0.0.1", m.port), timeout=5) as s2:
                s2.sendall(b"*IDN?\n")
                assert b"C-887.52" in s2.recv(4096)
            # and once the first client reads, every answer arrives, complete and in order
            data = bytearray()
            s.settimeout(5)
            while data.count(b"end of help\n") < n:
                chunk = s.recv(1 << 20)
                assert chunk, "the mock closed the link"
                data += chunk
            assert data.count(b"The following commands are valid:") == n
        assert m.counters["internal_errors"] == 0
    finally:
        m.close()
