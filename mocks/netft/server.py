"""A wire-level mock ATI Net F/T with a Nano43 SI-36-0.5: UDP RDT, TCP 49151, HTTP, CAN.

The device keeps its own clock (mocks.clock.DeviceClock): its internal sample n is due at host
time t0 + n * period/(1 + drift), and `ft_sequence` counts those ticks from start-up whether or
not anything streams. The output is deadline-scheduled on those ticks; each datagram then waits
in a FIFO "link" for its transport delay (clock.delay_ns() plus any injected jitter), so the send
loop never sleeps a fixed period and jitter never changes the device's timing. The truth gets the
tick time (when the device sent the record), which is what a de-jitter should recover; it gets
every record the device sent, including those the link then loses or corrupts.

Faults (constructor keywords or set_faults(), thread-safe): loss, reorder, duplicate (rates per
datagram), jitter_ns (extra uniform delay in [0, 2*jitter_ns]), corrupt (rate: the datagram is
truncated so it is no longer a whole number of records), stall_ms (the box stops output for that
long from now; its ticks are not sent and take no rdt_sequence), hold_ms (the link holds every
datagram for that long from now and then delivers them in one burst, as a receiver that stalls
sees them: the box's timing is unchanged), rdt_jump (the box's rdt_sequence jumps by that many
from the next record on, as a box with a corrupted or restarted counter would).
`stats` counts what it did.

Hostile-network and broken-box knobs for the driver's tests: `inject(records)` sends extra records
from the box's own RDT socket to the streaming client (a datagram that is not the box's reading,
e.g. an implausible rdt_sequence), and `served_calibration` overrides what the box serves as its
calibration: XML tags of /netftapi2.xml (`{"cfgcpf": "nan"}`) and CalInfo fields of READCALINFO
(`{"counts_per_force": 0}`), so a broken calibration reaches the driver through the real wire.
"""

from __future__ import annotations

import heapq
import math
import random
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.ftsensor import codec
from mocks.clock import DeviceClock
from mocks.netft.services import HTTPHandler, HTTPServer, TCPHandler, TCPServer

FORCE_RANGE_N = 36.0  # Nano43 SI-36-0.5
TORQUE_RANGE_NM = 0.5
FAULTS = ("loss", "reorder", "duplicate", "jitter_ns", "corrupt", "stall_ms", "hold_ms", "rdt_jump")


def default_wrench(t_ns: int) -> np.ndarray:
    """A slow press along -z with a small lateral sway; stands in for the world in device tests."""
    t = t_ns * 1e-9
    fz = -0.5 * (1.0 - math.cos(2 * math.pi * 0.5 * t))
    fx = 0.05 * math.sin(2 * math.pi * 0.3 * t)
    return np.array([fx, 0.0, fz, 0.0, 0.04 * fx, 0.0])


class NetFTMock:
    def __init__(
        self,
        host: str = "127.0.0.1",
        udp_port: int = 0,
        tcp_port: int = 0,
        http_port: int = 0,
        rate_hz: float = 500.0,
        counts_per_force: float = 1e6,
        counts_per_torque: float = 1e6,
        noise_n: float = 0.003,
        wrench_provider: Callable[[int], np.ndarray] | None = None,
        clock: DeviceClock | None = None,
        truth=None,
        seed: int = 0,
        buffer_size: int = 10,
        ft_sequence_start: int = 0,
        device_bias: tuple | None = None,
        threshold_n: float | None = None,
        can_interface: str | None = None,
        can_channel: str | None = None,
        can_base_id: int = 1,
        served_calibration: dict | None = None,
        **faults,
    ):
        self.host = host
        self.ports = {"udp": udp_port, "tcp": tcp_port, "http": http_port}
        self.rate_hz = float(rate_hz)
        self.cpf = float(counts_per_force)
        self.cpt = float(counts_per_torque)
        self.noise_n = float(noise_n)
        self.provider = wrench_provider or default_wrench
        self.clock = clock or DeviceClock()
        self.truth = truth
        self.buffer_size = int(buffer_size)
        if not 1 <= self.buffer_size <= codec.MAX_BUFFERED_RECORDS:
            raise ValueError(f"buffer_size = {buffer_size}: must be 1..40")
        self.ft_sequence_start = int(ft_sequence_start)
        self.threshold_n = threshold_n
        self.can = (can_interface or "virtual", can_channel, can_base_id) if can_channel else None
        self._init_sensor_model(seed, device_bias)
        self.served_calibration = dict(served_calibration or {})
        self._lock = threading.Lock()
        self._init_faults(faults)
        self._init_stream_state()

    def _init_sensor_model(self, seed: int, device_bias: tuple | None) -> None:
        """The box's bias, noise and count conversion, drawn from `seed` so a run replays; the
        Python-float copies serve reading(), where numpy's per-call cost dominated."""
        rng = np.random.default_rng(seed)
        if device_bias is None:
            device_bias = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.5e-3, 3)])
        self.device_bias = np.asarray(device_bias, float)
        self._bias_f = tuple(self.device_bias.tolist())
        self._rng = rng
        self._frng = random.Random(seed + 1)
        self._noise: list[tuple] = []
        self._noise_i = 0
        self._to_counts = np.array([self.cpf] * 3 + [self.cpt] * 3)
        self._range = np.array([FORCE_RANGE_N] * 3 + [TORQUE_RANGE_NM] * 3)
        self._range_f = tuple(self._range.tolist())
        self._to_counts_f = tuple(self._to_counts.tolist())
        self.scale_factors = tuple(
            int(math.ceil(r * c * 1.5 / 32767))
            for r, c in zip(self._range, self._to_counts, strict=True)
        )

    def _init_faults(self, faults: dict) -> None:
        """The constructor's faults go through set_faults(): checked as later ones are."""
        self._faults = dict.fromkeys(FAULTS, 0)
        self._stall_until = 0
        self._hold_until = 0
        self._rdt_jump = 0
        self._inject: list[bytes] = []
        self.set_faults(**faults)

    def _init_stream_state(self) -> None:
        """As the box powers up: streaming, bias and the services change these from here on, and
        `stats` counts from zero."""
        self._tare = np.zeros(6, dtype=np.int64)
        self._tare_i = (0,) * 6  # the same, as Python ints for reading()
        self._latched = False
        self._stream: dict | None = None  # {"addr", "mode", "left", "rdt"}
        self._batch: list = []
        self._held: tuple | None = None  # a datagram held back to be sent after the next one
        self._link: list = []  # heap of (send_at, n, addr, payload)
        self._link_n = 0
        self._last_send_at = 0
        self.stats = dict.fromkeys(
            (
                "ticks",
                "sent_records",
                "sent_datagrams",
                "dropped_records",
                "dropped_datagrams",
                "reordered",
                "duplicated",
                "corrupted",
                "corrupted_records",
                "stalled_ticks",
                "late_ticks",
                "malformed_requests",
                "starts",
                "stops",
                "biases",
                "latch_clears",
                "tcp_requests",
                "http_requests",
                "can_requests",
                "injected_records",
            ),
            0,
        )
        self.dropped_sequences: list[int] = []  # this stream's records lost/corrupted
        self.commands: list[tuple[int, int, int]] = []  # (t_ns, command, sample_count)
        self.t0_ns = 0
        self._period_ns = 0.0
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._udp = self._tcp = self._http = None
        self._can_bus = self._can_responder = None

    # --- faults ---------------------------------------------------------------------------

    def set_faults(self, **faults) -> None:
        unknown = set(faults) - set(FAULTS)
        if unknown:
            raise ValueError(f"faults {sorted(unknown)}: not one of {FAULTS}")
        with self._lock:
            for k, v in faults.items():
                if k in ("stall_ms", "hold_ms"):
                    if v:
                        until = time.monotonic_ns() + int(v * 1e6)
                        if k == "stall_ms":
                            self._stall_until = until
                        else:
                            self._hold_until = until
                    continue
                if k == "rdt_jump":
                    self._rdt_jump += int(v)
                    continue
                if k in ("loss", "reorder", "duplicate", "corrupt") and not 0 <= v <= 1:
                    raise ValueError(f"fault {k} = {v}: must be 0..1")
                self._faults[k] = v

    def inject(self, records) -> None:
        """Send these (rdt_sequence, ft_sequence, status, counts) records, as one datagram, from
        the box's RDT socket to the streaming client, next to the real stream (no truth row: the
        device did not sample them)."""
        payload = codec.pack_records(records)
        with self._lock:
            self._inject.append(payload)
            self.stats["injected_records"] += len(records)

    # --- the device's readings --------------------------------------------------------------

    def tick_ns(self, k: int) -> int:
        """Host time of internal sample k (device clock ticks at rate_hz of its own time)."""
        return self.t0_ns + int(round(k * self._period_ns))

    def _noise_row(self) -> tuple:
        if self._noise_i >= len(self._noise):
            sigma = np.array([self.noise_n] * 3 + [self.noise_n * 0.01] * 3)
            self._noise = [
                tuple(r) for r in (self._rng.standard_normal((4096, 6)) * sigma).tolist()
            ]
            self._noise_i = 0
        row = self._noise[self._noise_i]
        self._noise_i += 1
        return row

    def reading(self, k: int):
        """(ft_sequence, status, counts tuple, true wrench) of internal sample k. In Python
        floats, 500 times a second (numpy's per-call cost on 6-vectors was most of it); Python's
        round() rounds half to even, as np.rint did."""
        t = self.tick_ns(k)
        true = np.asarray(self.provider(t), float)
        rng = self._range_f
        v = [
            a + b + c
            for a, b, c in zip(true.tolist(), self._bias_f, self._noise_row(), strict=True)
        ]
        status = 0
        if any(x > r or x < -r for x, r in zip(v, rng, strict=True)):
            status |= codec.STATUS_ERROR | codec.STATUS_SATURATION
            v = [min(max(x, -r), r) for x, r in zip(v, rng, strict=True)]
        raw = [round(x * c) for x, c in zip(v, self._to_counts_f, strict=True)]
        with self._lock:
            if (
                self.threshold_n is not None
                and max(abs(v[0]), abs(v[1]), abs(v[2])) > self.threshold_n
            ):
                self._latched = True
            if self._latched:
                status |= codec.STATUS_ERROR | codec.STATUS_LATCHED
            tare = self._tare_i
        counts = tuple(
            min(max(c - z, -(1 << 31)), (1 << 31) - 1) for c, z in zip(raw, tare, strict=True)
        )
        return (self.ft_sequence_start + k) & 0xFFFFFFFF, status, counts, true

    def current_k(self, now_ns: int | None = None) -> int:
        now = time.monotonic_ns() if now_ns is None else now_ns
        return max(0, int((now - self.t0_ns) / self._period_ns))

    def bias_now(self) -> None:
        """The box's bias: the current reading becomes zero (noise-free, as if averaged)."""
        k = self.current_k()
        t = self.tick_ns(k)
        v = np.asarray(self.provider(t), float) + self.device_bias
        v = np.clip(v, -self._range, self._range)
        with self._lock:
            self._tare = np.rint(v * self._to_counts).astype(np.int64)
            self._tare_i = tuple(int(c) for c in self._tare)
            self.stats["biases"] += 1

    def clear_latch(self) -> None:
        with self._lock:
            self._latched = False
            self.stats["latch_clears"] += 1

    # --- life cycle -------------------------------------------------------------------------

    def start(self) -> dict:
        self.t0_ns = time.monotonic_ns()
        self._period_ns = self.clock.device_period_ns(1e9 / self.rate_hz)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self._udp.bind((self.host, self.ports["udp"]))
        self._udp.setblocking(False)
        ready = {"udp": f"{self.host}:{self._udp.getsockname()[1]}"}
        self._tcp = TCPServer((self.host, self.ports["tcp"]), TCPHandler)
        self._tcp.mock = self
        ready["tcp"] = f"{self.host}:{self._tcp.server_address[1]}"
        self._http = HTTPServer((self.host, self.ports["http"]), HTTPHandler)
        self._http.mock = self
        ready["http"] = f"{self.host}:{self._http.server_address[1]}"
        self._spawn(self._udp_loop, "netft-mock-udp")
        self._spawn(self._tcp.serve_forever, "netft-mock-tcp", 0.05)
        self._spawn(self._http.serve_forever, "netft-mock-http", 0.05)
        ready["can"] = None
        if self.can:
            import can

            from .can_responder import CanResponder

            interface, channel, base = self.can
            self._can_bus = can.Bus(interface=interface, channel=channel)
            self._can_responder = CanResponder(self._can_bus, self, base_id=base)
            self._can_responder.start()
            ready["can"] = f"{interface}:{channel}"
        self.ready = ready
        return ready

    def _spawn(self, fn, name, *args) -> None:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        if self._can_responder:
            self._can_responder.close()
        if self._can_bus:
            self._can_bus.shutdown()
        for srv in (self._tcp, self._http):
            if srv:
                srv.shutdown()
                srv.server_close()
        for t in self._threads:
            t.join(2.0)
        if self._udp:
            self._udp.close()

    def __enter__(self) -> NetFTMock:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- UDP: commands and the deadline-scheduled output ---------------------------------------

    def _udp_loop(self) -> None:
        sock = self._udp
        next_k = None  # next internal sample to output while streaming
        while not self._closing.is_set():
            now = time.monotonic_ns()
            wake = now + 50_000_000
            if self._stream is not None and next_k is not None:
                wake = min(wake, self.tick_ns(next_k))
            if self._link:
                wake = min(wake, self._link[0][0])
            timeout = max(0.0, (wake - now) / 1e9)
            readable, _, _ = select.select([sock], [], [], timeout)
            if readable:
                self._read_commands(sock)
                if self._stream is not None and self._stream.get("fresh"):
                    self._stream["fresh"] = False
                    next_k = self.current_k() + 1
                    self._batch = []
            now = time.monotonic_ns()
            if self._stream is not None and next_k is not None:
                late = 0
                while self._stream is not None and self.tick_ns(next_k) <= now:
                    self._tick(next_k)
                    next_k += 1
                    late += 1
                if late > 1:
                    self.stats["late_ticks"] += late - 1
            if self._stream is None:
                next_k = None
            if self._inject:
                with self._lock:
                    injected, self._inject = self._inject, []
                if self._stream is not None:
                    for payload in injected:
                        self._queue(now, self._stream["addr"], payload)
            self._flush_link(now)

    def _read_commands(self, sock) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                req = codec.unpack_request(data)
            except codec.CodecError:
                self.stats["malformed_requests"] += 1
                continue
            self.commands.append((time.monotonic_ns(), req.command, req.sample_count))
            dest = req.address or addr
            if req.command in (codec.CMD_REALTIME, codec.CMD_BUFFERED, codec.CMD_MULTI_UNIT):
                self.stats["starts"] += 1
                self.dropped_sequences = []
                self._stream = {
                    "addr": dest,
                    "mode": "buffered" if req.command == codec.CMD_BUFFERED else "realtime",
                    "left": req.sample_count or None,
                    "rdt": 0,
                    "fresh": True,
                }
            elif req.command == codec.CMD_STOP:
                self.stats["stops"] += 1
                self._end_stream()
            elif req.command == codec.CMD_BIAS:
                self.bias_now()
            elif req.command == codec.CMD_CLEAR_LATCH:
                self.clear_latch()

    def _end_stream(self) -> None:
        if self._stream is not None and self._batch:
            self._emit(self._batch)
        self._batch = []
        if self._held is not None:
            self._queue(*self._held)
            self._held = None
        self._stream = None

    def _tick(self, k: int) -> None:
        s = self._stream
        t = self.tick_ns(k)
        self.stats["ticks"] += 1
        if t < self._stall_until:
            self.stats["stalled_ticks"] += 1
            return
        ft_seq, status, counts, true = self.reading(k)
        if self._rdt_jump:
            with self._lock:
                jump, self._rdt_jump = self._rdt_jump, 0
            s["rdt"] = (s["rdt"] + jump) & 0xFFFFFFFF
        s["rdt"] = (s["rdt"] + 1) & 0xFFFFFFFF
        rec = (s["rdt"], ft_seq, status, counts)
        if self.truth is not None:
            self.truth.netft_sent(t, s["rdt"], ft_seq, counts, true, t_emit_ns=time.monotonic_ns())
        self._batch.append((t, rec))
        if s["mode"] == "realtime" or len(self._batch) >= self.buffer_size:
            self._emit(self._batch)
            self._batch = []
        if s["left"] is not None:
            s["left"] -= 1
            if s["left"] <= 0:
                self._end_stream()

    def _emit(self, batch: list) -> None:
        """Apply the faults to one datagram and put it on the link."""
        t = batch[-1][0]
        recs = [r for _, r in batch]
        payload = codec.pack_records(recs)
        n = len(recs)
        addr = self._stream["addr"]
        with self._lock:
            f = dict(self._faults)
        rnd = self._frng.random
        self.stats["sent_records"] += n
        if f["loss"] and rnd() < f["loss"]:
            self.stats["dropped_records"] += n
            self.stats["dropped_datagrams"] += 1
            self.dropped_sequences.extend(r[0] for r in recs)
            return
        if f["corrupt"] and rnd() < f["corrupt"]:
            payload = payload[: -1 - self._frng.randrange(codec.RECORD_SIZE - 1)]
            self.stats["corrupted"] += 1
            self.stats["corrupted_records"] += n
            self.dropped_sequences.extend(r[0] for r in recs)
        delay = self.clock.delay_ns()
        if f["jitter_ns"]:
            delay += int(self._frng.uniform(0, 2 * f["jitter_ns"]))
        item = (t + delay, addr, payload)
        duplicated = bool(f["duplicate"]) and rnd() < f["duplicate"]
        if duplicated:
            self.stats["duplicated"] += 1
            self._queue(*item)
        if self._held is not None:
            self._queue(*item)
            self._queue(*self._held)
            self._held = None
            self.stats["reordered"] += 1  # counted once it really went out after a later one
            return
        # a duplicated datagram is not held back: its copy is already on the link
        if f["reorder"] and not duplicated and rnd() < f["reorder"]:
            self._held = item
            return
        self._queue(*item)

    def _queue(self, send_at: int, addr, payload: bytes) -> None:
        send_at = max(send_at, self._last_send_at, self._hold_until)  # the link is FIFO
        self._last_send_at = send_at
        self._link_n += 1
        heapq.heappush(self._link, (send_at, self._link_n, addr, payload))

    def _flush_link(self, now: int) -> None:
        link = self._link
        while link and link[0][0] <= now:
            _, _, addr, payload = heapq.heappop(link)
            try:
                self._udp.sendto(payload, addr)
                self.stats["sent_datagrams"] += 1
            except OSError:
                self.stats["dropped_datagrams"] += 1

    # --- calibration answers (the TCP and HTTP services: mocks.netft.services) --------------

    def calinfo(self) -> codec.CalInfo:
        info = codec.CalInfo(2, 3, int(self.cpf), int(self.cpt), self.scale_factors)
        served = {k: v for k, v in self.served_calibration.items() if k in codec.CalInfo._fields}
        return info._replace(**served)
