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

The line is the lower convex hull of the on-time frames of the last 10 s (SendTimeFit): it lies
under every receive time and touches the earliest, so frames that arrive late because a process
was busy do not pull it up, however many they are. Late bursts (a stalled adapter, a starved
sender, the first frames after connecting) would still bend it: a backlog draining over a few
frames looks like a slope. So SendTimeFit gates the samples first: with host and device clocks
within 1000 ppm, t_recv - t_device over the last two seconds has a lower envelope that moves by
well under a millisecond; a frame more than `gate_ns` above it was sent late and is not fitted
(its time comes from the line), and a frame far *below* it shows that the earlier samples were
late, so the fit restarts from the recent on-time samples.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Mapping
from urllib.parse import urlparse

from drivers.oct.grabber import FrameGrabber, OCTConnectionError, OCTError, Volume
from drivers.oct.protocol import Decoder

RECV_BYTES = 1 << 20


def parse_tcp_url(url: str) -> tuple[str, int]:
    u = urlparse(url)
    if u.scheme != "tcp" or not u.hostname or u.port is None:
        raise ValueError(f"url = {url!r}: must be tcp://host:port")
    return u.hostname, u.port


class SendTimeFit:
    """The send-time line of a frame stream: under every on-time frame's receive time.

    Every delay is positive, so the line that lies below all (t_device, t_recv) points and
    touches the earliest ones is the send time as a function of the device time: the edge of the
    points' lower convex hull over their mean device time (the linear programme of Moon, Skelly
    and Towsley for one-way delays). Unlike a quantile of residuals, it is not pulled up when most
    frames arrive late (a sender or a receiver starved in a busy process): the few on-time frames
    define it. The slope is kept within `max_ppm` of 1 (clocks of the same kind).
    """

    def __init__(
        self,
        gate_ns: int,
        window: int = 120,
        keep: int = 600,
        max_ppm: float = 1000.0,
        refit_every: int = 8,
    ):
        self.gate_ns = int(gate_ns)
        self.refit_every = int(refit_every)
        self._since = 0
        self.max_ppm = float(max_ppm)
        self._d: deque[int] = deque(maxlen=window)
        self._recent: deque[tuple[int, int]] = deque(maxlen=keep)
        self._pts: deque[tuple[int, int]] = deque(maxlen=keep)  # the on-time (fitted) frames
        self._x0 = 0
        self._y0 = 0
        self._slope = 1.0
        self._intercept = 0.0
        self.late = 0
        self.restarts = 0
        self.samples = 0

    def update(self, t_device_ns: int, t_recv_ns: int) -> int:
        """Add one frame; its fitted send time (ns)."""
        self.samples += 1
        d = t_recv_ns - t_device_ns
        self._recent.append((t_device_ns, t_recv_ns))
        floor = min(self._d) if self._d else None
        self._d.append(d)
        if floor is None or d < floor - self.gate_ns:
            if floor is not None:
                self.restarts += 1
            self._pts = deque(
                ((td, tr) for td, tr in self._recent if tr - td - d <= self.gate_ns),
                maxlen=self._pts.maxlen,
            )
            self._refit()
        elif d - floor > self.gate_ns:
            self.late += 1
        else:
            self._pts.append((t_device_ns, t_recv_ns))
            self._since += 1
            # refit when the point falls below the line (it must stay under every point), while
            # the window fills, and every few frames (the oldest points leave the window)
            if (
                t_recv_ns < self.predict(t_device_ns)
                or len(self._pts) < 32
                or self._since >= self.refit_every
            ):
                self._refit()
        return self.predict(t_device_ns)

    def _refit(self) -> None:
        self._since = 0
        pts = self._pts
        self._x0, self._y0 = pts[0]
        xs = [td - self._x0 for td, _ in pts]
        ys = [tr - self._y0 for _, tr in pts]
        lo, hi = 1.0 - self.max_ppm * 1e-6, 1.0 + self.max_ppm * 1e-6
        slope = self._slope if lo <= self._slope <= hi else 1.0
        hull: list[int] = []  # indices of the lower convex hull (xs ascending)
        for i in range(len(xs)):
            while len(hull) >= 2:
                j, k = hull[-2], hull[-1]
                # drop k when it lies on or above the line from j to i
                if (ys[k] - ys[j]) * (xs[i] - xs[j]) >= (ys[i] - ys[j]) * (xs[k] - xs[j]):
                    hull.pop()
                else:
                    break
            hull.append(i)
        if len(hull) >= 2:
            mean_x = sum(xs) / len(xs)
            for j, k in zip(hull, hull[1:], strict=False):
                if xs[k] >= mean_x or k == hull[-1]:
                    if xs[k] > xs[j]:
                        slope = (ys[k] - ys[j]) / (xs[k] - xs[j])
                    break
        slope = min(max(slope, lo), hi)
        self._slope = slope
        self._intercept = min(y - slope * x for x, y in zip(xs, ys, strict=True))

    @property
    def rate(self) -> float:
        """Fitted host ns per device ns."""
        return self._slope

    def predict(self, t_device_ns: int) -> int:
        return self._y0 + int(round(self._intercept + self._slope * (t_device_ns - self._x0)))

    def stats(self) -> dict:
        res = [tr - self.predict(td) for td, tr in self._pts]
        mean = sum(res) / len(res) if res else 0.0
        return {
            "rate_ns_per_count": self._slope,
            "offset_ns": self.predict(0) if self._pts else 0,
            "residual_rms_ns": (sum((r - mean) ** 2 for r in res) / len(res)) ** 0.5
            if res
            else 0.0,
            "samples": self.samples,
            "fitted": len(self._pts),
            "late": self.late,
            "restarts": self.restarts,
        }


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
        super().__init__(queue_size)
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
        # bounded by the configured volume: a header of another shape (or a larger claimed
        # payload) is rejected before its payload is read, never buffered
        self._decoder = Decoder(shape=self.shape, dtype=self.dtype)
        self._sock: socket.socket | None = None
        self._sock_lock = threading.Lock()
        self.connected = False
        self.last_error: str | None = None
        self.counters.update({"bytes": 0, "wrong_shape": 0, "late": 0})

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

    def open(self) -> StreamGrabber:
        """Connect now, so a wrong address fails here with a clear error, not in a thread."""
        if self._sock is None:
            self._sock = self._connect()
            self.connected = True
            self._event("connected", self.url)
        return self

    def start(self) -> None:
        if self._sock is None and not self.running:
            self.open()
        super().start()

    def close(self) -> None:
        self.stop()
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
            self.counters["bytes"] += n
            dec = self._decoder
            corrupted, wrong = dec.corrupted, dec.wrong_shape
            frames = dec.feed(view[:n], t_recv)
            self.counters["corrupted"] += dec.corrupted - corrupted
            self.counters["wrong_shape"] += dec.wrong_shape - wrong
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
            self.counters["wrong_shape"] += 1
            self.last_error = (
                f"frame_index {f.frame_index}: shape {f.data.shape} {f.data.dtype}, "
                f"configured {self.shape} {self.dtype}"
            )
            self._event("wrong_shape", self.last_error)
            return
        if self._track_index(f.frame_index):
            self.clock = SendTimeFit(self._gate_ns())
        t_end = self.clock.update(f.t_device_ns, t_recv)
        self.counters["late"] = self.clock.late
        half = self.clock.rate * 0.5e9 / self.rate_hz
        t_mid = int(t_end - half) + self.latency_offset_ns
        self._deliver(Volume(f.frame_index, f.t_device_ns, t_recv, t_mid, f.data))

    def _lost(self, why: str) -> None:
        partial = self._decoder.buffered
        self._decoder.reset()
        self._close_sock()
        self.counters["disconnects"] += 1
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
            self.counters["reconnects"] += 1
            self._event("reconnected", f"{self.url} after {tries} tries")
            return True
        return False
