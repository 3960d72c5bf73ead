"""The RDT client: streaming from a Net F/T box over UDP.

One receive thread owns the socket; it stamps each datagram with time.monotonic_ns() on arrival,
drops duplicates and late records (counted), de-jitters, runs the listeners at once and queues
the sample without ever waiting for a consumer. Commands are sent from the caller's thread on the
same socket, so the box replies to the address the stream is read from.

Only the box is listened to: the configured host is resolved once to an IPv4 address, the socket
is bound to the local interface that routes to the box (never 0.0.0.0) and connect()ed to (that
address, the box's RDT port). The kernel then drops a datagram from any other source before it is
queued: a flood from elsewhere costs the receive thread nothing (read and dropped in Python, 200k
datagrams took the receive latency from 0.9 ms to 46 ms) and cannot fill the receive buffer that
the box's records need. What recvfrom still returns from another source is counted `foreign` and
dropped unparsed; only datagrams queued between bind() and connect() can be such, so the count is
0 in practice: what else talks to the rig is no longer seen here (a capture on the interface
shows it). Nothing from elsewhere reaches the sequence tracker, the clock fit, the listeners or the
stall check.

A connected UDP socket also reports an ICMP port-unreachable for something it sent as
ConnectionRefusedError on its next recv or send (a box that went away, or a forged ICMP). Each one
is counted `refused`; the receive thread goes on and runs the stall check as it does on a timeout,
so a stream of them never hides a stall; a send that finds one pending is sent again once (the
error belonged to an earlier datagram, and this one did not leave). An implausible rdt_sequence
is a fault (stream.SequenceTracker), reported to the fault listeners, and the stall check runs on
every pass of the loop on the time since the last *accepted* record.
"""

from __future__ import annotations

import socket
import threading
import time

from . import codec
from .calibration import Calibration
from .stream import Delivery, FTSensorError, SequenceTracker


def resolve(host: str, port: int) -> str:
    """The box's IPv4 address, resolved once (a name that resolves elsewhere later is ignored)."""
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as e:
        raise FTSensorError(
            f"ftsensor.host = {host!r}: cannot resolve it to an IPv4 address: {e}"
        ) from None
    if not infos:
        raise FTSensorError(f"ftsensor.host = {host!r}: no IPv4 address")
    return infos[0][4][0]


def local_interface(ip: str, port: int) -> str:
    """The local address the kernel routes to ip from (a connected UDP socket sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect((ip, port))
        except OSError as e:
            raise FTSensorError(f"Net F/T at {ip}:{port}: no route to it ({e})") from None
        return probe.getsockname()[0]


class RDTClient(Delivery):
    """Net F/T RDT over UDP: a StreamSource (via Delivery) whose producer is the receive thread.

    Constructing it opens it (resolves the box, binds the socket, starts the receive thread);
    start() asks the box to stream, stop() to stop, close() releases the socket."""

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
        max_sequence_jump_s: float = 1.0,
        sequence_faults_stop: int = 3,
    ):
        if mode not in ("realtime", "buffered"):
            raise ValueError(f"mode = {mode!r}: must be 'realtime' or 'buffered'")
        calibration.check(f"the calibration of the Net F/T at {host}")
        self.address = (host, int(port))
        self.peer = (resolve(host, int(port)), int(port))  # the only source records come from
        self.calibration = calibration
        self.mode = mode
        self.sample_count = int(sample_count)
        self.start_retries = int(start_retries)
        self.start_retry_timeout_s = float(start_retry_timeout_s)
        super().__init__(
            rate_hz,
            queue_size,
            stale_periods,
            sequence_faults_stop,
            name=f"Net F/T {host}:{int(port)}",
        )
        # a forward jump of more than max_sequence_jump_s of records (beyond what the time since
        # the last accepted record could have lost) is no loss burst: a fault
        self.seq = SequenceTracker(
            max_jump=max(int(rate_hz * max_sequence_jump_s), codec.MAX_BUFFERED_RECORDS),
            period_ns=self.period_ns,
        )
        self.foreign = 0
        self._to_si = calibration.to_si
        local = local_interface(*self.peer)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
        self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._sock.bind((local, 0))
        try:
            self._sock.connect(self.peer)
        except OSError as e:
            self._sock.close()
            raise FTSensorError(
                f"Net F/T at {host}:{int(port)}: cannot connect to it ({e})"
            ) from None
        self.local_address: tuple[str, int] = self._sock.getsockname()
        self._sock.settimeout(min(0.05, max(0.002, self.stale_ns / 4e9)))
        self._first = threading.Event()
        self._first_pending = True  # the next accepted record sets _first (a flag: no call)
        self._closing = threading.Event()
        self._streaming = False
        self._epoch = 0  # bumped on each start, so the receive thread resets its accounting
        self._seen_epoch = 0
        self.send_errors = 0
        self._refused_rx = 0  # ICMP port unreachable, as seen by the receive thread
        self._refused_tx = 0  # the same, found pending by a send (the caller's thread)
        self._thread = threading.Thread(target=self._run, name="netft-rdt-rx", daemon=True)
        self._thread.start()

    # --- commands ------------------------------------------------------------------------

    def _send(self, command: int, count: int = 0) -> None:
        request = codec.pack_request(command, count)
        try:
            try:
                self._sock.send(request)
            except ConnectionRefusedError:  # pending from an earlier datagram; this one is unsent
                self._refused_tx += 1
                self._sock.send(request)
        except OSError as e:
            self.send_errors += 1
            raise FTSensorError(
                f"RDT command 0x{command:04x} to {self.address[0]}:{self.address[1]}: {e}"
            ) from None

    @property
    def running(self) -> bool:
        return self._streaming and not self._closed

    def _start_source(self) -> None:
        """Start streaming; retried while no record arrives, then an error naming the box."""
        command = codec.CMD_REALTIME if self.mode == "realtime" else codec.CMD_BUFFERED
        self._first.clear()
        self._first_pending = True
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

    def _stop_source(self) -> None:
        self._streaming = False
        self._send(codec.CMD_STOP)

    def bias(self) -> None:
        self._send(codec.CMD_BIAS)

    def clear_latch(self) -> None:
        self._send(codec.CMD_CLEAR_LATCH)

    def _close_source(self) -> None:
        self._streaming = False
        self._closing.set()
        self._thread.join(2.0)
        self._sock.close()

    # --- receive thread ------------------------------------------------------------------

    def _run(self) -> None:
        sock = self._sock
        peer = self.peer
        check_stall = self.check_stall
        while not self._closing.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except (TimeoutError, ConnectionRefusedError) as e:
                if isinstance(e, ConnectionRefusedError):
                    self._refused_rx += 1
                if self._streaming and self._seen_epoch == self._epoch:
                    check_stall()
                continue
            except OSError:
                if self._closing.is_set():
                    return
                continue
            t = time.monotonic_ns()
            if addr == peer:
                self.handle_datagram(data, t)
            else:
                self.foreign += 1  # queued before connect(): never parsed, never a sign of life
            if self._streaming and self._seen_epoch == self._epoch:  # this stream has begun
                check_stall(t)  # on the time since the last accepted record, whatever came

    def handle_datagram(self, data: bytes, t_recv_ns: int) -> None:
        """The receive path for one datagram from the box (public so the benchmark can time it
        alone); the source check is the receive loop's."""
        d = self
        if self._seen_epoch != self._epoch:
            self._seen_epoch = self._epoch
            self.seq.reset()
            d.reset_stream()
        counts_n = d.n
        records, rest = divmod(len(data), 36)
        if rest or records == 0 or records > codec.MAX_BUFFERED_RECORDS:
            counts_n["malformed"] += 1
            return
        k = self._to_si
        tracker = self.seq
        accept = tracker.accept
        for v in codec.RECORD.iter_unpack(data):
            counts_n["received"] += 1
            ok = accept(v[0], t_recv_ns)
            if tracker.fault is not None:
                d.report_fault("rdt_sequence", tracker.fault, t_recv_ns)
                tracker.fault = None
            if not ok:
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
            if self._first_pending:  # start() returns on the first *accepted* record
                self._first_pending = False
                self._first.set()

    def _extra_counters(self) -> dict:
        s = self.seq
        return {
            "dropped": s.lost,
            "lost": s.lost,
            "duplicates": s.duplicates,
            "out_of_order": s.out_of_order,
            "foreign": self.foreign,
            "send_errors": self.send_errors,
            "refused": self._refused_rx + self._refused_tx,
        }
