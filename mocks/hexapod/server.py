"""A GCS 2.0 C-887 controller on TCP and on a pseudo-terminal (RS-232), PIPython-compatible.

One I/O thread serves every link with a selector (non-blocking sockets, per-link output
buffers), so a client that stops reading never stalls the others. What a link buffers is bounded:
an unfinished line past MAX_LINE is dropped (error 3), and once MAX_OUTBUF bytes of answers wait
for a client that does not read them, the mock stops reading that link (as a controller whose
send buffer is full would) until they drain, so a client pipelining queries it never reads costs
bounded memory and loses no answer. Framing per docs/protocols.md
§1-2: commands end at LF or are single bytes < 0x20; a failed query stays silent and only sets
the link's error; ERR? reads and clears it. Each link (TCP client, pty) has its own error
register, so a second client never reads another's error; motion is shared by all. Nothing a client sends can crash the server: every
command is handled inside a guard that turns surprises into error 1.
"""

from __future__ import annotations

import os
import selectors
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers.hexapod import codec

from .motion import AXES, MotionModel

MAX_LINE = 4096  # bytes without LF before the controller reports a buffer overrun (error 3)
MAX_OUTBUF = 262144  # answers waiting for a client that does not read them: stop reading it

HELP: list[tuple[str, str]] = [
    ("*IDN?", "Get Device Identification"),
    ("CSV?", "Get Current Syntax Version"),
    ("ERR?", "Get Error Number"),
    ("FRF", "[{<AxisID>}] Fast Reference Move To Reference Switch"),
    ("FRF?", "[{<AxisID>}] Get Referencing Result"),
    ("HLP?", "Get List Of Available Commands"),
    ("HLT", "[{<AxisID>}] Halt Motion Smoothly"),
    ("MOV", "{<AxisID> <Position>} Set Target Position (start absolute motion)"),
    ("MOV?", "[{<AxisID>}] Get Target Position"),
    ("MVR", "{<AxisID> <Distance>} Set Target Relative To Current Target"),
    ("ONT?", "[{<AxisID>}] Get On Target State"),
    ("POS?", "[{<AxisID>}] Get Real Position"),
    ("SAI?", "[ALL] Get List Of Current Axis Identifiers"),
    ("SPI", "{<PivotCoordinate> <Position>} Set Pivot Point"),
    ("SPI?", "[{<PivotCoordinate>}] Get Pivot Point"),
    ("STP", "Stop All Axes"),
    ("SVO", "{<AxisID> <ServoState>} Set Servo Mode"),
    ("SVO?", "[{<AxisID>}] Get Servo Mode"),
    ("TMN?", "[{<AxisID>}] Get Minimum Commandable Position"),
    ("TMX?", "[{<AxisID>}] Get Maximum Commandable Position"),
    ("VER?", "Get Versions Of Firmware And Drivers"),
    ("VLS", "<SystemVelocity> Set System Velocity"),
    ("VLS?", "Get System Velocity"),
    ("#3", "Get Real Position"),
    ("#5", "Request Motion Status"),
    ("#7", "Request Controller Ready Status"),
    ("#24", "Stop All Motion"),
]


class Fault(Exception):
    """A GCS error the command sets (no answer is sent)."""

    def __init__(self, code: int):
        self.code = code
        super().__init__(code)


class _Link:
    def __init__(self, kind: str, fileobj: Any):
        self.kind = kind
        self.fileobj = fileobj
        self.inbuf = b""
        self.outbuf = b""
        self.pending: deque[tuple[int, bytes]] = deque()  # (t_recv_ns, command) not yet served
        self.error = 0


def _number(token: str) -> float:
    try:
        return codec.parse_number(token)
    except codec.ProtocolError:
        raise Fault(25) from None


def _axis(token: str, names: Sequence[str] = AXES) -> int:
    if token not in names:
        raise Fault(15)
    return names.index(token)


def _axes(args: list[str], names: Sequence[str] = AXES) -> list[int]:
    return [_axis(a, names) for a in args] if args else list(range(len(names)))


def _pairs(args: list[str], names: Sequence[str] = AXES) -> list[tuple[int, str]]:
    if not args or len(args) % 2:
        raise Fault(24)
    return [(_axis(args[i], names), args[i + 1]) for i in range(0, len(args), 2)]


class HexapodMock:
    def __init__(
        self,
        host: str = "127.0.0.1",
        tcp_port: int = 0,
        serial: bool = True,
        velocity: float = 10.0,
        reference_time_s: float = 0.5,
        travel_min: Sequence[float] = (-50.0, -50.0, -25.0, -15.0, -15.0, -30.0),
        travel_max: Sequence[float] = (50.0, 50.0, 25.0, 15.0, 15.0, 30.0),
        truth: Any = None,
        serial_number: str = "118012345",
        firmware: str = "2.5.1.46",
        max_velocity: float = 50.0,
    ):
        self.host, self.tcp_port, self.serial = host, tcp_port, serial
        self.motion = MotionModel(velocity, reference_time_s, travel_min, travel_max, max_velocity)
        self.truth = truth
        self.idn = f"Physik Instrumente, C-887.52, {serial_number}, {firmware}"
        self.firmware = firmware
        self.command_log: list[tuple[int, str]] = []
        self.counters = {"commands": 0, "errors": 0, "links": 0, "internal_errors": 0}
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._listen: socket.socket | None = None
        self._wake_r = self._wake_w = -1
        self._master = self._slave = -1
        self.serial_path: str | None = None
        self._links: dict[int, _Link] = {}
        self._pending: list[
            tuple[str, threading.Event]
        ] = []  # requests from other threads, run by the I/O thread
        self._handlers: dict[str, Callable[[list[str], int, _Link], bytes | None]] = {
            "*IDN?": lambda a, t, k: self._noargs(a, self.idn),
            "CSV?": lambda a, t, k: self._noargs(a, "2.0"),
            "VER?": lambda a, t, k: self._noargs(
                a, f"FW_ARM: V{self.firmware} \nPI_GCS2_mock: V0.1"
            ),
            "HLP?": self._hlp,
            "ERR?": self._err,
            "SAI?": self._sai,
            "POS?": self._pos,
            "#3": lambda a, t, k: self._pos([], t, k),
            "MOV?": self._mov_q,
            "MOV": self._mov,
            "MVR": self._mvr,
            "ONT?": self._ont,
            "#5": self._moving,
            "#7": self._ready,
            "#24": self._stop_all,
            "STP": self._stop_all,
            "HLT": self._hlt,
            "FRF": self._frf,
            "FRF?": self._frf_q,
            "SVO": self._svo,
            "SVO?": self._svo_q,
            "VLS": self._vls,
            "VLS?": lambda a, t, k: self._noargs(a, format(self.motion.velocity, ".6f")),
            "SPI": self._spi,
            "SPI?": self._spi_q,
            "TMN?": lambda a, t, k: self._axis_answer(a, self.motion.travel_min),
            "TMX?": lambda a, t, k: self._axis_answer(a, self.motion.travel_max),
        }

    # ------------------------------------------------------------------ public face
    def start(self) -> dict[str, str | None]:
        """Listen on TCP (and open the pty); returns {"tcp": "host:port", "serial": path|None}."""
        self._sel = selectors.DefaultSelector()
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind((self.host, self.tcp_port))
        self._listen.listen(8)
        self._listen.setblocking(False)
        self._sel.register(self._listen, selectors.EVENT_READ, "listen")
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        if self.serial:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.serial_path = os.ttyname(self._slave)
            link = _Link("serial", self._master)
            self._links[self._master] = link
            self._sel.register(self._master, selectors.EVENT_READ, link)
        self._thread = threading.Thread(target=self._loop, name="hexapod-mock", daemon=True)
        self._thread.start()
        port = self._listen.getsockname()[1]
        return {"tcp": f"{self.host}:{port}", "serial": self.serial_path}

    @property
    def port(self) -> int:
        assert self._listen is not None
        return self._listen.getsockname()[1]

    def pose_at(self, t_ns: int) -> np.ndarray:
        return self.motion.pose_at(t_ns)

    def drop_clients(self) -> None:
        """Close every TCP client link (fault injection: a pulled cable); returns once done."""
        self._call_in_loop("drop").wait(5)

    def close(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._wake()
        self._thread.join(timeout=5)
        self._thread = None
        for link in list(self._links.values()):
            if link.kind == "tcp":
                link.fileobj.close()
        self._links.clear()
        if self._listen is not None:
            self._listen.close()
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = self._wake_r = self._wake_w = -1
        if self._sel is not None:
            self._sel.close()

    def __enter__(self) -> HexapodMock:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ I/O loop
    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _call_in_loop(self, what: str) -> threading.Event:
        done = threading.Event()
        self._pending.append((what, done))
        self._wake()
        return done

    def _loop(self) -> None:
        assert self._sel is not None
        while not self._stop.is_set():
            for key, events in self._sel.select(timeout=0.5):
                data = key.data
                try:
                    if data == "listen":
                        self._accept()
                    elif data == "wake":
                        os.read(self._wake_r, 4096)
                        while self._pending:
                            what, done = self._pending.pop(0)
                            if what == "drop":
                                for link in [k for k in self._links.values() if k.kind == "tcp"]:
                                    self._drop(link)
                            done.set()
                    elif data.fileobj is not None:  # None: dropped earlier in this batch
                        if events & selectors.EVENT_READ:
                            self._read(data)
                        if events & selectors.EVENT_WRITE and data.fileobj is not None:
                            self._flush(data)
                except Exception:  # noqa: BLE001 - the server must outlive any one link
                    self.counters["internal_errors"] += 1
                    if isinstance(data, _Link) and data.kind == "tcp":
                        self._drop(data)

    def _accept(self) -> None:
        assert self._listen is not None and self._sel is not None
        try:
            conn, _ = self._listen.accept()
        except BlockingIOError:
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = _Link("tcp", conn)
        self._links[conn.fileno()] = link
        self.counters["links"] += 1
        self._sel.register(conn, selectors.EVENT_READ, link)

    def _drop(self, link: _Link) -> None:
        assert self._sel is not None
        if link.kind != "tcp" or link.fileobj is None:
            return
        sock = link.fileobj
        self._links.pop(sock.fileno(), None)
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
        link.fileobj = None

    def _read(self, link: _Link) -> None:
        try:
            if link.kind == "tcp":
                data = link.fileobj.recv(65536)
            else:
                data = os.read(link.fileobj, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        t_recv = time.monotonic_ns()
        if not data:
            if link.kind == "tcp":
                self._drop(link)
            return
        link.inbuf += data
        commands, link.inbuf = codec.split_commands(link.inbuf)
        if len(link.inbuf) > MAX_LINE:
            link.inbuf = b""
            link.error = 3
        link.pending.extend((t_recv, raw) for raw in commands)
        self._serve(link)

    def _serve(self, link: _Link) -> None:
        """Answer pending commands while the link's unread answers stay under MAX_OUTBUF, and
        send them; stops when everything is served or the client's socket is full."""
        while True:
            while link.pending and len(link.outbuf) < MAX_OUTBUF:
                t_recv, raw = link.pending.popleft()
                answer = self.handle(raw, t_recv, link)
                if answer:
                    link.outbuf += answer
            if not link.outbuf:
                break
            try:
                if link.kind == "tcp":
                    n = link.fileobj.send(link.outbuf)
                else:
                    n = os.write(link.fileobj, link.outbuf)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self._drop(link)
                return
            link.outbuf = link.outbuf[n:]
            if not n or not link.pending:
                break
        self._watch(link)

    def _watch(self, link: _Link) -> None:
        """Read while no command is held back; write while answers wait."""
        assert self._sel is not None
        want = (0 if link.pending else selectors.EVENT_READ) | (
            selectors.EVENT_WRITE if link.outbuf else 0
        )
        self._sel.modify(link.fileobj, want or selectors.EVENT_READ, link)

    def _flush(self, link: _Link) -> None:
        """The client's socket has room again: send, and answer what was held back."""
        self._serve(link)

    # ------------------------------------------------------------------ commands
    def handle(self, raw: bytes, t_ns: int, link: _Link) -> bytes | None:
        """One command -> its answer bytes (None when it has none or it failed)."""
        text = codec.command_text(raw)
        if not text.strip():
            return None
        self.command_log.append((t_ns, text))
        if self.truth is not None:
            self.truth.hexapod_command(t_ns, text)
        self.counters["commands"] += 1
        name, args = codec.tokenize(text)
        handler = self._handlers.get(name)
        try:
            if handler is None:
                raise Fault(2)
            return handler(args, t_ns, link)
        except Fault as f:
            link.error = f.code
            self.counters["errors"] += 1
            return None
        except Exception:  # noqa: BLE001 - garbage must never crash the controller
            link.error = 1
            self.counters["internal_errors"] += 1
            return None

    @staticmethod
    def _noargs(args: list[str], answer: str) -> bytes:
        if args:
            raise Fault(24)
        return (answer + "\n").encode(codec.ENCODING)

    def _axis_answer(self, args: list[str], values: Sequence, names=AXES) -> bytes:
        idx = _axes(args, names)
        return codec.format_axis_answer((names[i], values[i]) for i in idx)

    def _hlp(self, args, t, link) -> bytes:
        if args:
            raise Fault(24)
        lines = ["The following commands are valid: "]
        lines += [f"{name} {text}" for name, text in HELP]
        lines.append("end of help")
        return codec.format_answer(lines)

    def _err(self, args, t, link) -> bytes:
        if args:
            raise Fault(24)
        code, link.error = link.error, 0
        return f"{code}\n".encode()

    def _sai(self, args, t, link) -> bytes:
        if args and args != ["ALL"]:
            raise Fault(24)
        return codec.format_answer(AXES)

    def _pos(self, args, t, link) -> bytes:
        return self._axis_answer(args, [float(v) for v in self.motion.pose_at(t)])

    def _mov_q(self, args, t, link) -> bytes:
        return self._axis_answer(args, [float(v) for v in self.motion.target()])

    def _check_targets(self, t: int, targets: dict[int, float]) -> None:
        m = self.motion
        if not m.is_referenced(t) or not all(m.servo[i] for i in targets):
            raise Fault(5)
        for i, v in targets.items():
            if not m.travel_min[i] <= v <= m.travel_max[i]:
                raise Fault(7)

    def _mov(self, args, t, link) -> None:
        targets = {i: _number(v) for i, v in _pairs(args)}
        self._check_targets(t, targets)
        self.motion.move(t, targets)
        return None

    def _mvr(self, args, t, link) -> None:
        deltas = {i: _number(v) for i, v in _pairs(args)}
        current = self.motion.target()
        targets = {i: float(current[i]) + d for i, d in deltas.items()}
        self._check_targets(t, targets)
        self.motion.move(t, targets)
        return None

    def _ont(self, args, t, link) -> bytes:
        moving = self.motion.moving(t)
        return self._axis_answer(args, [not bool(m) for m in moving])

    def _moving(self, args, t, link) -> bytes:
        mask = sum(1 << i for i, m in enumerate(self.motion.moving(t)) if m)
        return f"{mask:X}\n".encode()

    def _ready(self, args, t, link) -> bytes:
        return bytes([codec.BUSY if self.motion.busy(t) else codec.READY]) + b"\n"

    def _stop_all(self, args, t, link) -> None:
        if args:
            raise Fault(24)
        self.motion.stop(t)
        raise Fault(10)

    def _hlt(self, args, t, link) -> None:
        _axes(args)
        self.motion.stop(t)
        raise Fault(10)

    def _frf(self, args, t, link) -> None:
        _axes(args)  # a hexapod references all six struts together, whichever axis is named
        self.motion.start_reference(t)
        return None

    def _frf_q(self, args, t, link) -> bytes:
        ref = self.motion.is_referenced(t)
        return self._axis_answer(args, [ref] * 6)

    def _svo(self, args, t, link) -> None:
        states = {}
        for i, v in _pairs(args):
            if v not in ("0", "1"):
                raise Fault(17) if codec._NUMBER.fullmatch(v) else Fault(1)
            states[i] = v == "1"
        for i, on in states.items():
            self.motion.set_servo(i, on)
        return None

    def _svo_q(self, args, t, link) -> bytes:
        return self._axis_answer(args, [bool(s) for s in self.motion.servo])

    def _vls(self, args, t, link) -> None:
        if len(args) != 1:
            raise Fault(24)
        v = _number(args[0])
        if not 0 < v <= self.motion.max_velocity:
            raise Fault(8)
        if self.motion.moving(t).any():
            raise Fault(93)
        self.motion.set_velocity(v)
        return None

    def _spi(self, args, t, link) -> None:
        names = ("R", "S", "T")
        alias = {"X": "R", "Y": "S", "Z": "T"}
        pairs = _pairs([alias.get(a, a) if i % 2 == 0 else a for i, a in enumerate(args)], names)
        values = {i: _number(v) for i, v in pairs}
        pose, target = self.motion.pose_at(t), self.motion.target()
        if np.any(np.abs(pose[3:]) > 1e-9) or np.any(np.abs(target[3:]) > 1e-9):
            raise Fault(9)
        for i, v in values.items():
            self.motion.pivot[i] = v
        return None

    def _spi_q(self, args, t, link) -> bytes:
        return self._axis_answer(args, [float(v) for v in self.motion.pivot], ("R", "S", "T"))
