"""The streams fanned out to the recorder, the bus and the live rate counters.

    fan = StreamFanout(publisher)                 # publisher: rig.bus.Publisher or None
    safety = SafetyPath.assemble(..., downstream=fan.on_wrench, on_estimate=fan.on_estimate,
                                 on_trip=fan.on_trip, on_clear=fan.on_clear)
    fan.attach(devices)                           # volumes, OCT events, poses
    fan.recorder = Recorder(...)                  # the open experiment (None between them)

Each callback runs in the thread that produced the sample (a driver's receive thread, the
executor's for poses) and never blocks: the recorder's puts and the PUB socket both drop and
count rather than wait. A sample's path: wrench -> (safety check) -> on_wrench -> rates, tare
and contact windows, recorder, bus `wrench`; volume -> (watchdog) -> on_volume -> rate,
recorder, bus `volume`, and about every 1/image_hz s the display's picture of it, bus `image`
(rig.images: the B-scan through the needle and the depth map, ~0.3 ms to compute; a failure is
counted in `image_errors`, never raised into the grabber). A bus event that cannot be published is
counted in `failures`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Protocol

import numpy as np

from drivers.ftsensor import WrenchSample
from drivers.oct import Volume
from rig import bus
from rig.devices import DeviceLost, RigDevices
from rig.images import IMAGE_HZ, encode_image
from rig.safety import Trip


class RecorderSink(Protocol):
    """What the fan-out puts into (recorder.Recorder)."""

    def put_wrench(self, sample: WrenchSample, tip: np.ndarray, wrench: np.ndarray) -> Any: ...
    def put_volume(self, vol: Volume) -> Any: ...
    def put_pose(self, t_ns: int, pose: np.ndarray, target: np.ndarray) -> Any: ...
    def put_event(self, t_ns: int, kind: str, detail: str) -> Any: ...
    def put_estimate(self, header: dict, t_recv_ns: int) -> Any: ...


class Rate:
    """Samples per second over the last second, and the count since the start."""

    def __init__(self) -> None:
        self._t: deque[int] = deque()
        self.count = 0

    def tick(self, t_ns: int) -> None:
        self._t.append(t_ns)
        self.count += 1

    def rate(self, now_ns: int | None = None) -> float:
        now = time.monotonic_ns() if now_ns is None else now_ns
        while self._t and now - self._t[0] > 1_000_000_000:
            self._t.popleft()
        return float(len(self._t))


class StreamFanout:
    """Recorder, bus and rates for every stream; also the tare and contact windows."""

    def __init__(
        self,
        publisher: bus.Publisher | None = None,
        contact_window: int = 10,
        image_hz: float = IMAGE_HZ,
    ):
        self.publisher = publisher
        # the display's picture of the newest volume at a reduced rate (0: none)
        self._image_period_ns = int(1e9 / image_hz) if image_hz > 0 else 0
        self._next_image_ns = 0
        self.images = 0
        self.image_errors = 0
        self.last_image_error: Exception | None = None
        self.recorder: RecorderSink | None = None  # the open experiment's, None between them
        # the experiment under way, from its approach until the next one's: in the volume headers
        self.experiment: int | None = None
        self.wrench_rate = Rate()
        self.volume_rate = Rate()
        self.last_force_n = 0.0
        self.recent_tips: deque[np.ndarray] = deque(maxlen=contact_window)
        self.oct_events: deque[tuple[int, str, str]] = deque(maxlen=1000)
        self.failures: list[str] = []
        self._raw: list[np.ndarray] | None = None  # raw SI wrenches while collecting a tare
        self._raw_need = 0
        self._raw_buf = np.zeros((0, 6))
        self._raw_done = threading.Event()

    def attach(self, devices: RigDevices) -> None:
        """Volumes and OCT events from the grabber, poses from the hexapod."""
        devices.oct.add_listener(self.on_volume)
        devices.oct.add_event_listener(self.on_oct_event)
        devices.hexapod.on_pose = self.on_pose

    # ------------------------------------------------------------------ streams
    def on_wrench(self, sample: WrenchSample, w: np.ndarray, tip: np.ndarray, f: float) -> None:
        """A processed wrench (after the force check): sensor frame `w`, tip force, |tip|."""
        self.wrench_rate.tick(time.monotonic_ns())
        self.last_force_n = f
        self.recent_tips.append(tip)
        raw = self._raw
        if raw is not None:
            raw.append(np.asarray(sample.wrench, float))
            if len(raw) >= self._raw_need:
                self._raw = None
                self._raw_buf = np.asarray(raw)
                self._raw_done.set()
        rec = self.recorder
        if rec is not None:
            rec.put_wrench(sample, tip, w)
        pub = self.publisher
        if pub is not None:
            h = bus.wrench_header(sample.t_ns, sample.ft_sequence, sample.status, tip, f)
            pub.publish("wrench", h, w)

    def on_volume(self, vol: Volume) -> None:
        self.volume_rate.tick(time.monotonic_ns())
        rec = self.recorder
        if rec is not None:
            rec.put_volume(vol)
        pub = self.publisher
        if pub is not None:
            header = bus.volume_header(vol.frame_index, vol.t_ns, self.experiment)
            pub.publish("volume", header, vol.data)
            if self._image_period_ns:
                self._publish_image(pub, vol)

    def _publish_image(self, pub: bus.Publisher, vol: Volume) -> None:
        now = time.monotonic_ns()
        if now < self._next_image_ns:
            return
        self._next_image_ns = now + self._image_period_ns
        try:
            header, payload = encode_image(vol.frame_index, vol.t_ns, vol.data)
            pub.publish("image", header, payload)
            self.images += 1
        except Exception as e:  # a viewer's picture never stops the volume stream
            self.image_errors += 1
            self.last_image_error = e

    def on_oct_event(self, kind: str, detail: str) -> None:
        now = time.monotonic_ns()
        self.oct_events.append((now, kind, detail))
        rec = self.recorder
        if rec is not None and kind != "connected":
            rec.put_event(now, f"oct {kind}", detail)

    def on_pose(self, t_ns: int, pose: np.ndarray, target: np.ndarray) -> None:
        rec = self.recorder
        if rec is not None:
            rec.put_pose(t_ns, pose, target)
        pub = self.publisher
        if pub is not None:
            pub.publish("pose", bus.pose_header(t_ns), pose)

    def on_estimate(self, header: dict, t_recv_ns: int) -> None:
        rec = self.recorder
        if rec is not None:
            rec.put_estimate(header, t_recv_ns)

    # ------------------------------------------------------------------ events
    def on_trip(self, trip: Trip) -> None:
        self.event("stop", f"{trip.cause}: {trip.detail}", trip.t_ns)

    def on_clear(self, operator: str, trip: Trip) -> None:
        self.event("clear", f"latch cleared by {operator} (was {trip.cause})")

    def event(self, kind: str, detail: str, t_ns: int | None = None) -> None:
        """An event in the open file (if any) and on the bus."""
        rec = self.recorder
        if rec is not None:
            rec.put_event(time.monotonic_ns() if t_ns is None else t_ns, kind, detail)
        self.publish_event(kind, detail, t_ns)

    def publish_event(self, kind: str, detail: str, t_ns: int | None = None) -> None:
        """On the bus only; a failure is counted (an event never stops the rig)."""
        pub = self.publisher
        if pub is None:
            return
        try:
            pub.publish("event", bus.event_header(kind, detail, t_ns))
        except Exception as e:
            self.failures.append(f"bus event {kind!r}: {type(e).__name__}: {e}")

    # ------------------------------------------------------------------ windows
    def wait_streams(self, timeout_s: float, wrench: bool = True) -> None:
        """Both streams flowing (more than 10 wrench records, unless `wrench` is False, and 2
        volumes) within timeout_s, else DeviceLost naming what is missing."""
        wr, vol = self.wrench_rate, self.volume_rate
        need_wr = 10 if wrench else -1
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if wr.count > need_wr and vol.count > 2:
                return
            time.sleep(0.02)
        missing = []
        if wr.count <= need_wr:
            missing.append(f"force sensor ({wr.count} wrench records)")
        if vol.count <= 2:
            missing.append(f"OCT ({vol.count} volumes)")
        raise DeviceLost(f"no data within {timeout_s} s from: {', '.join(missing)}")

    def collect_raw(self, n: int, timeout_s: float) -> np.ndarray | None:
        """The next n raw SI wrenches (sensor frame, unprocessed), or None after timeout_s."""
        self._raw_done.clear()
        self._raw_need = n
        self._raw = []
        if not self._raw_done.wait(timeout_s):
            self._raw = None
            return None
        return self._raw_buf

    def live(self, peak_n: float) -> dict[str, float]:
        now = time.monotonic_ns()
        return {
            "volumes_per_s": self.volume_rate.rate(now),
            "wrench_per_s": self.wrench_rate.rate(now),
            "force_n": self.last_force_n,
            "peak_n": peak_n,
        }
