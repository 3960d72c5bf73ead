"""Byte transports to a C-887, chosen by URL: tcp://host:port or serial:///dev/ttyX?baud=115200.

A transport only moves bytes; framing lives in the codec and the query logic in the client.
write() may be called from one thread while another blocks in read() (that is how stop_now()
gets #24 on the wire while a query waits).

Every write is bounded in time (`write_timeout_s`): the file descriptor is written without
blocking, and the writer waits for room with poll(), so a controller that stops reading costs
a WriteTimeout, never a thread stuck in sendall(). A write also waits while more than
`max_unsent` bytes it wrote earlier have not left the host yet (TIOCOUTQ, where the OS reports
it): the controller is not taking what it was sent, and the OS buffer (megabytes on a TCP
socket) must not fill with stale commands. That keeps room for write_stop(), the one write that
ignores the bound: the single byte of #24 can be queued at once behind the few commands the
controller has yet to read, even while another write waits for room.

write_stop(byte, timeout_s, cut=True) is the stop path for a link whose write lock is held by a
writer that cannot get its command out. It does not wait for that writer: the byte goes out
between two of its system calls. Where #24 lands in the byte stream then:
- With the unsent bound in force (TCP on Linux, serial ports that report TIOCOUTQ), a waiting
  writer has sent no byte of its command yet (it waits for room for the whole rest), so #24
  lands between two commands, behind at most `max_unsent` bytes of whole commands.
- Only where the OS buffer itself filled (no TIOCOUTQ: other systems, a pty) can a writer wait
  with part of its command sent; #24 then follows a partial line. PI documents single-character
  commands as executed as soon as they arrive, and the rig relies on a C-887 acting on #24 even
  inside an unfinished line (UNCONFIRMED: no public source covers a byte inside a line). That case is also the one where the byte usually cannot be handed over at all (the
  buffer is full), which stop_now() reports instead of claiming a stop.
- In every case the rest of the writer's line must not follow the stop: it would complete a
  command (a MOV) that runs after #24. So with cut=True no byte of any other write leaves after
  the stop byte: the writer's next system call finds the link cut, and a TCP link's write side is
  shut down behind the byte (what is queued, #24 last, is still delivered; the controller then
  sees the end of the stream and an unfinished line dies with it).
Serial output is not discarded (TCOFLUSH) to let #24 jump the queue: the UART may be halfway
through a queued command, and discarding its tail would put #24 inside a line; the unsent bound
keeps that queue to 0.1 s of line time instead.
"""

from __future__ import annotations

import fcntl
import math
import os
import select
import socket
import struct
import termios
import threading
import time
from urllib.parse import parse_qs, urlparse

DEFAULT_WRITE_TIMEOUT_S = 1.0
TCP_MAX_UNSENT = 8192  # bytes written, not yet taken by the controller (~180 MOV lines)
WAIT_STEP_S = 0.02  # a waiting writer looks again (room, cut) at least this often
_SEND_FLAGS = getattr(socket, "MSG_DONTWAIT", 0) | getattr(socket, "MSG_NOSIGNAL", 0)


class ConnectionLost(ConnectionError):
    """The link to the controller is gone (peer closed, cable pulled, port vanished)."""


class WriteTimeout(ConnectionLost):
    """A write did not get all its bytes to the OS in time; how much of it left is unknown to
    the controller's parser (a partly sent line), so the link's state is unknown."""


def check_seconds(name: str, value: float) -> float:
    value = float(value)
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{name} = {value!r}: must be a finite number of seconds > 0")
    return value


class Transport:
    url: str
    write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S

    def write(self, data: bytes, timeout_s: float | None = None) -> None:
        """All of data within timeout_s (default write_timeout_s), else WriteTimeout."""
        raise NotImplementedError

    def write_stop(self, data: bytes, timeout_s: float, cut: bool = False) -> None:
        """The stop byte within timeout_s, next to whatever write is in progress; with cut, no
        byte of any other write leaves after it (see the module docstring). This fallback, for
        a transport that only has write(data), is as bounded as that write."""
        self.write(data)
        if cut:
            self.cut()

    @property
    def congested(self) -> bool:
        """True while a write waits for room: the controller is not taking what it is sent."""
        return False

    def cut(self) -> None:
        """No further byte of any write leaves; a write waiting for room fails at once."""

    def read(self, timeout_s: float) -> bytes:
        """Whatever bytes arrive within timeout_s (b'' if none); ConnectionLost on EOF/error."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _FdWriter(Transport):
    """Bounded, non-blocking writes on one file descriptor (a socket or a tty), shared by the
    TCP and serial transports. `_io` serialises single non-blocking system calls only, never a
    wait, so the stop byte can go out between two calls of a writer that waits for room."""

    max_unsent: int | None = None

    def _init_writer(self, write_timeout_s: float) -> None:
        self.write_timeout_s = check_seconds("write_timeout_s", write_timeout_s)
        self._io = threading.Lock()
        self._cut = False
        self._waiting = 0  # writers now waiting for room
        self._closed = False
        # bytes that may still be written before TIOCOUTQ must be asked again: only our own
        # writes make the unsent count grow, so one answer of it covers the writes that follow
        self._budget = 0

    # the two OS-specific pieces
    def _fd(self) -> int:
        raise NotImplementedError

    def _send(self, data: memoryview) -> int:
        """One non-blocking system call; bytes taken (0 when full); OSError when broken."""
        raise NotImplementedError

    def _unsent(self) -> int | None:
        """Bytes written that have not left the host yet; None where the OS does not say."""
        try:
            raw = fcntl.ioctl(self._fd(), termios.TIOCOUTQ, b"\0\0\0\0")
        except (OSError, ValueError):
            return None
        return struct.unpack("i", raw)[0]

    def _shut_writes(self) -> None:
        """Make a cut final at the OS level (TCP: shut the write side down)."""

    @property
    def congested(self) -> bool:
        return self._waiting > 0

    def _room(self, n: int) -> bool:
        """May n more bytes be queued now without exceeding max_unsent? (Always, on an idle
        link, so one command longer than the bound still goes.) Called under _io."""
        if self.max_unsent is None or n <= self._budget:
            return True
        unsent = self._unsent()
        if unsent is None:
            return True
        self._budget = self.max_unsent - unsent
        return unsent == 0 or n <= self._budget

    def _wait_writable(self, timeout_s: float) -> None:
        p = select.poll()
        p.register(self._fd(), select.POLLOUT)
        p.poll(max(0, math.ceil(timeout_s * 1000)))

    def write(self, data: bytes, timeout_s: float | None = None) -> None:
        timeout = self.write_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        view = memoryview(data)
        sent = 0
        while sent < len(view):
            blocked_on_unsent = False
            with self._io:
                if self._closed or self._cut:
                    why = "closed" if self._closed else "cut by stop_now() after #24"
                    raise ConnectionLost(
                        f"write to {self.url} refused: the link was {why} "
                        f"({sent} of {len(view)} bytes of this write sent)"
                    )
                n = 0
                if self._room(len(view) - sent):
                    try:
                        n = self._send(view[sent:])
                    except (BlockingIOError, InterruptedError):
                        n = 0
                    except (OSError, ValueError) as e:
                        raise ConnectionLost(f"write to {self.url} failed: {e}") from e
                    self._budget -= n
                else:
                    blocked_on_unsent = True
            if n:
                sent += n
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                unsent = self._unsent()
                raise WriteTimeout(
                    f"write to {self.url} timed out after {timeout:g} s with {sent} of "
                    f"{len(view)} bytes sent"
                    + (f" and {unsent} earlier bytes not taken by the controller" if unsent else "")
                    + "; the link is in an unknown state"
                )
            with self._io:
                self._waiting += 1
            try:
                if blocked_on_unsent:
                    time.sleep(min(left, 0.002))  # the OS cannot wake us when the queue drains
                else:
                    self._wait_writable(min(left, WAIT_STEP_S))
            except (OSError, ValueError) as e:
                raise ConnectionLost(f"write to {self.url} failed: {e}") from e
            finally:
                with self._io:
                    self._waiting -= 1

    def write_stop(self, data: bytes, timeout_s: float, cut: bool = False) -> None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        try:
            while True:
                with self._io:
                    if self._closed:
                        raise ConnectionLost(f"{self.url} is closed")
                    if cut:
                        self._cut = True  # from here on no other write's byte leaves
                    try:
                        n = self._send(memoryview(data))
                    except (BlockingIOError, InterruptedError):
                        n = 0
                    except (OSError, ValueError) as e:
                        raise ConnectionLost(f"write to {self.url} failed: {e}") from e
                    if n == len(data):
                        return
                    if n:  # the stop path writes single bytes: a part of one cannot happen
                        raise ConnectionLost(f"write to {self.url}: {n} of {len(data)} bytes")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise WriteTimeout(
                        f"the OS took no byte within {timeout_s:g} s "
                        f"({self._unsent() or 'unknown'} bytes queued, not taken by the controller)"
                    )
                try:
                    self._wait_writable(min(left, WAIT_STEP_S))
                except (OSError, ValueError) as e:
                    raise ConnectionLost(f"write to {self.url} failed: {e}") from e
        finally:
            if cut:
                self._shut_writes()

    def cut(self) -> None:
        with self._io:
            self._cut = True
        self._shut_writes()


class TcpTransport(_FdWriter):
    max_unsent = TCP_MAX_UNSENT

    def __init__(
        self,
        host: str,
        port: int,
        connect_timeout_s: float = 3.0,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
    ):
        self.url = f"tcp://{host}:{port}"
        self._init_writer(write_timeout_s)
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as e:
            raise ConnectionLost(f"cannot connect to {self.url}: {e}") from e
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # blocking mode for recv() after poll(); every send is non-blocking (MSG_DONTWAIT)
        self._sock.settimeout(None)
        self._fileno = self._sock.fileno()
        # well inside the OS send buffer (Linux reports the doubled, bookkeeping size), so the
        # OS never refuses a write before the bound does, and #24 always finds room
        sndbuf = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
        self.max_unsent = min(TCP_MAX_UNSENT, max(1024, sndbuf // 4))

    def _fd(self) -> int:
        return self._fileno

    def _send(self, data: memoryview) -> int:
        return self._sock.send(data, _SEND_FLAGS)

    def _shut_writes(self) -> None:
        try:
            self._sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    def read(self, timeout_s: float) -> bytes:
        try:
            p = select.poll()
            p.register(self._fileno, select.POLLIN)
            if not p.poll(max(0, math.ceil(timeout_s * 1000))):
                return b""
            data = self._sock.recv(65536, getattr(socket, "MSG_DONTWAIT", 0))
        except (BlockingIOError, InterruptedError):
            return b""
        except (OSError, ValueError) as e:
            raise ConnectionLost(f"read from {self.url} failed: {e}") from e
        if not data:
            raise ConnectionLost(f"{self.url} closed the connection")
        return data

    def close(self) -> None:
        with self._io:
            if self._closed:
                return
            self._closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()


class SerialTransport(_FdWriter):
    """RS-232 via pyserial, 8N1. Writes go to the non-blocking descriptor pyserial opened (the
    same bounded loop as TCP); reads go through pyserial."""

    def __init__(
        self,
        port: str,
        baud: int = 115200,
        connect_timeout_s: float = 3.0,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
    ):
        import serial  # only serial users pay for the import

        self.url = f"serial://{port}?baud={baud}"
        self._init_writer(write_timeout_s)
        # at most 0.1 s of line time queued ahead of a stop (1152 bytes at 115200 baud)
        self.max_unsent = max(256, baud // 100)
        try:
            self._port = serial.Serial(
                port,
                baudrate=baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=self.write_timeout_s,
            )
            self._fileno = self._port.fileno()
            os.set_blocking(self._fileno, False)
        except (serial.SerialException, OSError, ValueError) as e:
            raise ConnectionLost(f"cannot open {self.url}: {e}") from e
        self._serial_exc = serial.SerialException

    def _fd(self) -> int:
        return self._fileno

    def _send(self, data: memoryview) -> int:
        return os.write(self._fileno, data)

    def read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + max(0.0, timeout_s)
        try:
            while True:
                left = deadline - time.monotonic()
                p = select.poll()
                p.register(self._fileno, select.POLLIN)
                if p.poll(max(0, math.ceil(left * 1000))):
                    data = self._port.read(self._port.in_waiting or 1)
                    if data:
                        return data
                if time.monotonic() >= deadline:
                    return b""
        except (self._serial_exc, OSError, ValueError, TypeError) as e:
            raise ConnectionLost(f"read from {self.url} failed: {e}") from e

    def close(self) -> None:
        with self._io:
            if self._closed:
                return
            self._closed = True
        try:
            self._port.close()
        except (self._serial_exc, OSError):
            pass


def open_transport(
    url: str, connect_timeout_s: float = 3.0, write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S
) -> Transport:
    """tcp://host:port (TCP_NODELAY) or serial:///dev/ttyUSB0?baud=115200 (8N1)."""
    u = urlparse(url)
    if u.scheme == "tcp":
        if not u.hostname or u.port is None:
            raise ValueError(f"hexapod url {url!r}: expected tcp://host:port")
        return TcpTransport(u.hostname, u.port, connect_timeout_s, write_timeout_s)
    if u.scheme == "serial":
        if not u.path:
            raise ValueError(f"hexapod url {url!r}: expected serial:///dev/ttyX?baud=115200")
        q = parse_qs(u.query)
        try:
            baud = int(q.get("baud", ["115200"])[0])
        except ValueError:
            raise ValueError(f"hexapod url {url!r}: baud must be an integer") from None
        return SerialTransport(u.path, baud, connect_timeout_s, write_timeout_s)
    raise ValueError(f"hexapod url {url!r}: scheme must be tcp:// or serial://")
