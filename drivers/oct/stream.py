"""StreamGrabber: reads the framed TCP stream of docs/oct-stream.md (the OCT computer's adapter).

Timing: each frame carries t_device_ns, the acquisition start on the OCT's own clock. The receive
time of a frame is stamped when its first bytes (the header) arrive, as a frame grabber stamps a
frame at its start: the ~1 MB transfer behind the header, and however long this process takes to
read it, add nothing. A line fitted under those receive times against t_device_ns (the lower
envelope) is the *send* time of a frame as a function of its acquisition start. The adapter
sends a frame when its acquisition ends, so the fitted value is the host time of the end of the
window, and

    t_ns = fit(t_device_ns) - period / 2 + latency_offset_ns

is the host time of the middle of the window (period in host ns = fitted rate * 1e9 / rate_hz).
latency_offset_ns absorbs what the envelope cannot see: a constant delay between acquisition end
and send on the adapter (and a link's fixed latency).

A lost connection is reported (event "disconnected", counter `disconnects`), the partial frame is
discarded (it is not data yet) and the grabber reconnects with exponential backoff from
reconnect_backoff_s up to reconnect_max_s between tries, until stopped; frames sent meanwhile show
up as a gap in frame_index (counter `dropped`). The clock fit survives reconnects (same device).

The line (drivers.timing.SendTimeFit) is the lower convex hull of the on-time frames of the last
10 s: it lies under every receive time and touches the earliest, so frames that arrive late
because a process was busy do not pull it up, however many they are. Late bursts (a stalled adapter, a starved
sender, the first frames after connecting) would still bend it: a backlog draining over a few
frames looks like a slope. So SendTimeFit gates the samples first: with host and device clocks
within 1000 ppm, t_recv - t_device over the last two seconds has a lower envelope that moves by
well under a millisecond; a frame more than `gate_ns` above it was sent late and is not fitted
(its time comes from the line), and a frame far *below* it shows that the earlier samples were
late, so the fit restarts from the recent on-time samples.

A frozen picture: an adapter (or a vendor buffer) that keeps sending one volume under fresh
headers passes every check above and looks like a healthy stream, while the estimates made from
it, the only protection of a session without the force sensor, see a needle that does not move.
A frame whose payload CRC (checked by the decoder anyway) equals the previous frame's, and whose
payload is then byte for byte the same (compared only on a CRC match, so a healthy stream pays
one integer comparison per frame), is a repeat: counted in `repeated`, reported as an event when
a run starts and when it ends, and delivered as a StreamVolume whose `repeated` is its place in
the run (0 for a fresh payload). Detector noise makes two real volumes never equal.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Mapping
from urllib.parse import urlparse

import numpy as np

from drivers.oct.grabber import FrameGrabber, OCTConnectionError, OCTError, Volume
from drivers.oct.protocol import Decoder
from drivers.timing import DeviceTimeCheck, SendTimeFit

RECV_BYTES = 1 << 20


# the stream's own counters, beside the grabbers' (drivers.oct.grabber)
STREAM_COUNTERS = ("bytes", "wrong_shape", "late", "clock_faults", "clock_resyncs", "repeated")


class StreamVolume(Volume):
    """A Volume that says whether its payload repeats the previous frame's: `repeated` is the
    number of frames in a row, this one included, that repeated the payload before them (0: a
    fresh payload). The Volume contract (drivers.oct.grabber) has no such field, so consumers
    read it as `getattr(volume, "repeated", 0)`: other sources' volumes are never repeats."""

    repeated = 0  # a fresh payload; a repeat's own run length is set on the instance

    def __new__(cls, *fields, repeated: int = 0):
        self = super().__new__(cls, *fields)
        if repeated:
            self.repeated = int(repeated)
        return self

    def _replace(self, **changes) -> StreamVolume:
        """Keeps `repeated` (the tuple's own _replace would build a fresh payload's volume)."""
        return type(self)(*Volume._replace(self, **changes), repeated=self.repeated)


def parse_tcp_url(url: str) -> tuple[str, int]:
    u = urlparse(url)
    if u.scheme != "tcp" or not u.hostname or u.port is None:
        raise ValueError(f"url = {url!r}: must be tcp://host:port")
    return u.hostname, u.port


class StreamGrabber(FrameGrabber):
    def __init__(
        self,
        url: str,
        shape: tuple[int, ...] = (32, 32, 430),
        rate_hz: float = 60.0,
        latency_offset_ns: int = 0,
        connect_timeout_s: float = 3.0,
        reconnect_backoff_s: float = 0.2,
        reconnect_max_s: float = 5.0,
        queue_size: int = 240,
        dtype: str = "uint16",
    ):
        super().__init__(queue_size, counters=STREAM_COUNTERS)
        self.url = url
        self.host, self.port = parse_tcp_url(url)
        if rate_hz <= 0:
            raise ValueError(f"rate_hz = {rate_hz}: must be > 0")
        self.shape = tuple(int(n) for n in shape)
        self.dtype = dtype
        self.rate_hz = float(rate_hz)
        self.latency_offset_ns = int(latency_offset_ns)
        self.connect_timeout_s = float(connect_timeout_s)
        self.reconnect_backoff_s = float(reconnect_backoff_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.clock = SendTimeFit(self._gate_ns())
        self.device_time = DeviceTimeCheck(1e9 / self.rate_hz)  # before the fit (_frame)
        # bounded by the configured volume: a header of another shape (or a larger claimed
        # payload) is rejected before its payload is read, never buffered
        self._decoder = Decoder(shape=self.shape, dtype=self.dtype)
        self._sock: socket.socket | None = None
        self._sock_lock = threading.Lock()
        self.connected = False
        self.last_error: str | None = None
        self._last_payload: tuple[int | None, np.ndarray | None, int] = (None, None, -1)
        self._repeat_run = 0  # repeats in a row of the payload in _last_payload

    def _gate_ns(self) -> int:
        return int(0.5e9 / self.rate_hz)  # half a period above the envelope is late

    @classmethod
    def from_config(cls, section: Mapping) -> StreamGrabber:
        return cls(
            section["url"],
            shape=tuple(section["shape"]),
            rate_hz=section["rate_hz"],
            latency_offset_ns=section["latency_offset_ns"],
            connect_timeout_s=section["connect_timeout_s"],
            reconnect_backoff_s=section["reconnect_backoff_s"],
            reconnect_max_s=section["reconnect_max_s"],
            queue_size=section["queue_size"],
        )

    # -- connection --------------------------------------------------------------------------
    def _connect(self) -> socket.socket:
        try:
            s = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as e:
            raise OCTConnectionError(
                f"OCT stream {self.url}: cannot connect within {self.connect_timeout_s} s ({e})"
            ) from e
        s.settimeout(0.2)  # lets the receive loop see stop() promptly
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        return s

    def _open_source(self) -> None:
        """Connect now, so a wrong address fails here with a clear error, not in a thread."""
        if self._sock is None and not self.running:
            self._sock = self._connect()
            self.connected = True
            self._event("connected", self.url)

    def _close_source(self) -> None:
        super()._close_source()
        self._close_sock()

    def _close_sock(self) -> None:
        with self._sock_lock:
            s, self._sock = self._sock, None
        self.connected = False
        if s is not None:
            try:
                s.close()
            except OSError:
                pass

    # -- receive thread ----------------------------------------------------------------------
    def _produce(self) -> None:
        buf = bytearray(RECV_BYTES)
        view = memoryview(buf)
        while not self._stop.is_set():
            s = self._sock
            if s is None:
                if not self._reconnect():
                    return
                continue
            try:
                n = s.recv_into(view)
            except TimeoutError:
                continue
            except OSError as e:
                self._lost(f"receive failed: {e}")
                continue
            if n == 0:
                self._lost("closed by the sender")
                continue
            t_recv = time.monotonic_ns()
            c = self.n
            c["bytes"] += n
            dec = self._decoder
            corrupted, wrong = dec.corrupted, dec.wrong_shape
            frames = dec.feed(view[:n], t_recv)
            if dec.corrupted != corrupted or dec.wrong_shape != wrong:
                c["corrupted"] += dec.corrupted - corrupted
                c["wrong_shape"] += dec.wrong_shape - wrong
                c["malformed"] += dec.corrupted - corrupted + dec.wrong_shape - wrong
            told, untold = dec.take_rejects()
            for reason, n in untold.items():  # a flood of bad frames: one event for the oldest
                kind = "wrong_shape" if reason == "wrong_shape" else "corrupted"
                self._event(kind, f"{n} more frames rejected ({reason}) in one receive")
            for reason, why in told:
                kind = "wrong_shape" if reason == "wrong_shape" else "corrupted"
                if kind == "wrong_shape":
                    self.last_error = why
                self._event(kind, why)
            for f in frames:
                self._frame(f, t_recv if f.t_start_ns is None else f.t_start_ns)

    def _frame(self, f, t_recv: int) -> None:
        if f.data.shape != self.shape or f.data.dtype != self.dtype:  # the decoder rejects these
            self.n["wrong_shape"] += 1
            self.n["malformed"] += 1
            self.last_error = (
                f"frame_index {f.frame_index}: shape {f.data.shape} {f.data.dtype}, "
                f"configured {self.shape} {self.dtype}"
            )
            self._event("wrong_shape", self.last_error)
            return
        if self._track_index(f.frame_index):
            self.clock.reset()  # a restarted device: its clock starts over
            self.device_time.reset()
        t_device, fault, resync = self.device_time.check(f.frame_index, f.t_device_ns)
        if fault:
            self.n["clock_faults"] += 1
            self._event("clock", self._clock_fault(f, t_device, resync))
        if not fault or resync:
            if resync:
                self.n["clock_resyncs"] += 1
                self.clock.reset()
            t_end = self.clock.update(t_device, t_recv)
        else:  # not fitted: a device time no clock gives would bend the line for every frame
            t_end = min(self.clock.predict(t_device), t_recv) if t_device is not None else t_recv
        self.n["late"] = self.clock.late
        half = self.clock.rate * 0.5e9 / self.rate_hz
        t_mid = int(t_end - half) + self.latency_offset_ns
        repeated = self._repeats(f)
        self._deliver(
            StreamVolume(f.frame_index, f.t_device_ns, t_recv, t_mid, f.data, repeated=repeated)
        )

    def _repeats(self, f) -> int:
        """The frame's place in a run of repeated payloads (0: fresh). The CRC the decoder
        checked decides first; only a match costs one pass over the payloads to compare them."""
        crc, prev, first = self._last_payload
        run = self._repeat_run
        if (
            f.payload_crc is None
            or f.payload_crc != crc
            or prev is None
            or not np.array_equal(prev, f.data)
        ):
            if run:
                self._event(
                    "repeated",
                    f"frame_index {f.frame_index}: a fresh payload after {run} repeats of "
                    f"frame_index {first}'s",
                )
            self._repeat_run = 0
            self._last_payload = (f.payload_crc, f.data, f.frame_index)
            return 0
        run = self._repeat_run = run + 1
        self.n["repeated"] += 1
        if run == 1:
            self._event(
                "repeated",
                f"frame_index {f.frame_index} repeats the payload of frame_index {first} "
                f"(CRC32 {crc:#010x}) under a fresh header: a frozen picture",
            )
        return run

    def _clock_fault(self, f, t_device: int | None, resync: bool) -> str:
        head = f"frame_index {f.frame_index}: t_device_ns {f.t_device_ns}"
        if resync:
            return f"{head}: the device's clock was set, followed (the fit restarted)"
        if t_device is None:
            return f"{head} after a frame_index jump: timed by its receive time"
        off = (f.t_device_ns - t_device) / 1e9
        return f"{head} is {off:+.3g} s off the stream's clock: timed by the stream's clock"

    def _lost(self, why: str) -> None:
        partial = self._decoder.buffered
        self._decoder.reset()
        self._close_sock()
        self.n["disconnects"] += 1
        self.last_error = f"OCT stream {self.url}: connection lost ({why})"
        detail = self.last_error + (
            f"; {partial} bytes of a partial frame discarded" if partial else ""
        )
        self._event("disconnected", detail)

    def _reconnect(self) -> bool:
        delay = self.reconnect_backoff_s
        tries = 0
        while not self._stop.wait(delay):
            tries += 1
            try:
                s = self._connect()
            except OCTError as e:
                self.last_error = str(e)
                delay = min(delay * 2, self.reconnect_max_s)
                continue
            with self._sock_lock:
                self._sock = s
            self.connected = True
            self.n["reconnects"] += 1
            self._event("reconnected", f"{self.url} after {tries} tries")
            return True
        return False
