"""Byte transports to a C-887, chosen by URL: tcp://host:port or serial:///dev/ttyX?baud=115200.

A transport only moves bytes; framing lives in the codec and the query logic in the client.
write() may be called from one thread while another blocks in read() (that is how stop_now()
gets #24 on the wire while a query waits).
"""

from __future__ import annotations

import select
import socket
import time
from urllib.parse import parse_qs, urlparse


class ConnectionLost(ConnectionError):
    """The link to the controller is gone (peer closed, cable pulled, port vanished)."""


class Transport:
    url: str

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def read(self, timeout_s: float) -> bytes:
        """Whatever bytes arrive within timeout_s (b'' if none); ConnectionLost on EOF/error."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class TcpTransport(Transport):
    def __init__(self, host: str, port: int, connect_timeout_s: float = 3.0):
        self.url = f"tcp://{host}:{port}"
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as e:
            raise ConnectionLost(f"cannot connect to {self.url}: {e}") from e
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.settimeout(None)
        self._closed = False

    def write(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError as e:
            raise ConnectionLost(f"write to {self.url} failed: {e}") from e

    def read(self, timeout_s: float) -> bytes:
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            data = self._sock.recv(65536)
        except (OSError, ValueError) as e:
            raise ConnectionLost(f"read from {self.url} failed: {e}") from e
        if not data:
            raise ConnectionLost(f"{self.url} closed the connection")
        return data

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()


class SerialTransport(Transport):
    """RS-232 via pyserial, 8N1."""

    def __init__(self, port: str, baud: int = 115200, connect_timeout_s: float = 3.0):
        import serial  # only serial users pay for the import

        self.url = f"serial://{port}?baud={baud}"
        try:
            self._port = serial.Serial(
                port,
                baudrate=baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=connect_timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as e:
            raise ConnectionLost(f"cannot open {self.url}: {e}") from e
        self._serial_exc = serial.SerialException

    def write(self, data: bytes) -> None:
        try:
            self._port.write(data)
            self._port.flush()
        except (self._serial_exc, OSError) as e:
            raise ConnectionLost(f"write to {self.url} failed: {e}") from e

    def read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + max(0.0, timeout_s)
        try:
            fd = self._port.fileno()
            while True:
                left = deadline - time.monotonic()
                ready, _, _ = select.select([fd], [], [], max(0.0, left))
                if ready:
                    data = self._port.read(self._port.in_waiting or 1)
                    if data:
                        return data
                if time.monotonic() >= deadline:
                    return b""
        except (self._serial_exc, OSError, ValueError, TypeError) as e:
            raise ConnectionLost(f"read from {self.url} failed: {e}") from e

    def close(self) -> None:
        try:
            self._port.close()
        except (self._serial_exc, OSError):
            pass


def open_transport(url: str, connect_timeout_s: float = 3.0) -> Transport:
    """tcp://host:port (TCP_NODELAY) or serial:///dev/ttyUSB0?baud=115200 (8N1)."""
    u = urlparse(url)
    if u.scheme == "tcp":
        if not u.hostname or u.port is None:
            raise ValueError(f"hexapod url {url!r}: expected tcp://host:port")
        return TcpTransport(u.hostname, u.port, connect_timeout_s)
    if u.scheme == "serial":
        if not u.path:
            raise ValueError(f"hexapod url {url!r}: expected serial:///dev/ttyX?baud=115200")
        q = parse_qs(u.query)
        try:
            baud = int(q.get("baud", ["115200"])[0])
        except ValueError:
            raise ValueError(f"hexapod url {url!r}: baud must be an integer") from None
        return SerialTransport(u.path, baud, connect_timeout_s)
    raise ValueError(f"hexapod url {url!r}: scheme must be tcp:// or serial://")
