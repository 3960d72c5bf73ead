"""The RDT client: streaming from a Net F/T box over UDP.

One receive thread owns the socket; it stamps each datagram with time.monotonic_ns() on arrival,
drops duplicates and late records (counted), de-jitters, runs the listeners at once and queues
the sample without ever waiting for a consumer. Commands are sent from the caller's thread on the
same socket, so the box replies to the address the stream is read from.
"""

from __future__ import annotations

import socket
import threading
import time

from . import codec
from .calibration import Calibration
from .stream import Delivery, FTSensorError, SequenceTracker


class RDTClient:
    """Net F/T RDT over UDP; `delivery` carries queue, listeners, clock fit and counters."""

    def __init__(
        self,
        host: str,
        port: int = codec.RDT_PORT,
        *,
        calibration: Calibration,
        rate_hz: float = 500.0,
        mode: str = "realtime",
        sample_count: int = 0,
        queue_size: int = 20000,
        rcvbuf_bytes: int = 4 << 20,
        start_retries: int = 10,
        start_retry_timeout_s: float = 0.1,
        stale_periods: int = 25,
    ):
        if mode not in ("realtime", "buffered"):
            raise ValueError(f"mode = {mode!r}: must be 'realtime' or 'buffered'")
        self.address = (host, int(port))
        self.calibration = calibration
        self.mode = mode
        self.sample_count = int(sample_count)
        self.start_retries = int(start_retries)
        self.start_retry_timeout_s = float(start_retry_timeout_s)
        self.delivery = Delivery(rate_hz, queue_size, stale_periods)
        self.seq = SequenceTracker()
        self._to_si = calibration.to_si
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
        self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else host, 0))
        self._sock.settimeout(min(0.05, max(0.002, self.delivery.stale_ns / 4e9)))
        self._first = threading.Event()
        self._closing = threading.Event()
        self._streaming = False
        self._epoch = 0  # bumped on each start, so the receive thread resets its accounting
        self._seen_epoch = 0
        self.send_errors = 0
        self._thread = threading.Thread(target=self._run, name="netft-rdt-rx", daemon=True)
        self._thread.start()

    # --- commands ------------------------------------------------------------------------

    def _send(self, command: int, count: int = 0) -> None:
        try:
            self._sock.sendto(codec.pack_request(command, count), self.address)
        except OSError as e:
            self.send_errors += 1
            raise FTSensorError(
                f"RDT command 0x{command:04x} to {self.address[0]}:{self.address[1]}: {e}"
            ) from None

    def start(self) -> None:
        """Start streaming; retried while no record arrives, then an error naming the box."""
        command = codec.CMD_REALTIME if self.mode == "realtime" else codec.CMD_BUFFERED
        self._first.clear()
        self._epoch += 1
        self._streaming = True
        for _ in range(self.start_retries):
            self._send(command, self.sample_count)
            if self._first.wait(self.start_retry_timeout_s):
                return
        self._streaming = False
        raise FTSensorError(
            f"no RDT data from {self.address[0]}:{self.address[1]} after "
            f"{self.start_retries} start requests ({self.start_retry_timeout_s} s each): "
            "check the address, that RDT is enabled (comrdte) and the firewall"
        )

    def stop(self) -> None:
        self._streaming = False
        self._send(codec.CMD_STOP)

    def bias(self) -> None:
        self._send(codec.CMD_BIAS)

    def clear_latch(self) -> None:
        self._send(codec.CMD_CLEAR_LATCH)

    def close(self) -> None:
        if self._closing.is_set():
            return
        try:
            if self._streaming:
                self.stop()
        except FTSensorError:
            pass
        self._closing.set()
        self._thread.join(2.0)
        self._sock.close()

    # --- receive thread ------------------------------------------------------------------

    def _run(self) -> None:
        sock = self._sock
        while not self._closing.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                if self._streaming:
                    self.delivery.check_stall()
                continue
            except OSError:
                if self._closing.is_set():
                    return
                continue
            self.handle_datagram(data, time.monotonic_ns())

    def handle_datagram(self, data: bytes, t_recv_ns: int) -> None:
        """The receive path for one datagram (public so the benchmark can time it alone)."""
        d = self.delivery
        if self._seen_epoch != self._epoch:
            self._seen_epoch = self._epoch
            self.seq.reset()
            d.reset_stream()
        n, rest = divmod(len(data), 36)
        if rest or n == 0 or n > codec.MAX_BUFFERED_RECORDS:
            d.n["malformed"] += 1
            return
        k = self._to_si
        accept = self.seq.accept
        for v in codec.RECORD.iter_unpack(data):
            d.n["received"] += 1
            if not accept(v[0]):
                continue
            counts = v[3:9]
            wrench = (
                counts[0] * k[0],
                counts[1] * k[1],
                counts[2] * k[2],
                counts[3] * k[3],
                counts[4] * k[4],
                counts[5] * k[5],
            )
            d.deliver(t_recv_ns, v[0], v[1], v[2], counts, wrench)
        if not self._first.is_set():
            self._first.set()

    def counters(self) -> dict:
        s = self.seq
        return {
            **self.delivery.n,
            "lost": s.lost,
            "duplicates": s.duplicates,
            "out_of_order": s.out_of_order,
            "send_errors": self.send_errors,
        }
