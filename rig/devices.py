"""The rig's devices, opened from the config: hexapod, force sensor, OCT grabber.

Every device is opened, closed and counted the same way, so a calibration routine, an LSL bridge
or a Bluesky layer can use the rig without a Session:

    with RigDevices.open(cfg, force_sensor=True) as rig:   # connected, identified; streams idle
        rig.sensor.add_listener(fn)                          # hook the listeners first
        rig.start()                                          # then the streams
        rig.identity(), rig.counters()

`rig.hexapod` is a `TappedHexapod`: the driver's face, with every commanded target and every
measured pose reported to `on_pose` (the recorder and the bus take them from there). Closing
never raises: a device that fails to close is logged and counted in `failures`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from drivers.ftsensor import ForceSensor
from drivers.hexapod import Hexapod
from drivers.hexapod.driver import AXES, Pose, PoseLike, as_axes
from drivers.oct import FrameGrabber
from drivers.oct import from_config as grabber_from_config
from rig.config import Config


class SessionError(RuntimeError):
    """The rig cannot go on; the message says what failed."""


class DeviceLost(SessionError):
    """A device stopped answering or streaming (a pulled cable, a crashed box)."""


PoseListener = Callable[[int, np.ndarray, np.ndarray], Any]
PoseCheck = Callable[[int, np.ndarray], Any]  # (t_ns, measured pose)
Log = Callable[[str], Any]


class Stream(Protocol):
    """What the rig needs of a streaming device (ForceSensor, StreamGrabber, ReplayGrabber)."""

    counters: Mapping[str, Any]

    def start(self) -> None: ...
    def drain(self) -> list: ...
    def close(self) -> None: ...


class TappedHexapod:
    """The hexapod driver as the rig uses it; reports each commanded target and measured pose."""

    def __init__(self, hexapod: Hexapod, on_pose: PoseListener | None = None):
        self.driver = hexapod
        self.on_pose = on_pose
        self.target = np.zeros(6)
        # the procedure's independent checks: `guard(pose)` sees every target before it is
        # sent and raises to refuse it (rig.guards.DepthGuard); `pose_check(t_ns, pose)` sees
        # every measured pose (rig.guards.IndentationCheck)
        self.guard: Callable[[np.ndarray], Any] | None = None
        self.pose_check: PoseCheck | None = None

    @property
    def motion_gate(self) -> Callable[[], bool] | None:
        """The driver's: True while a MOV may leave (drivers.hexapod.Hexapod.motion_gate)."""
        return getattr(self.driver, "motion_gate", None)

    @motion_gate.setter
    def motion_gate(self, gate: Callable[[], bool] | None) -> None:
        self.driver.motion_gate = gate

    def move(self, target: PoseLike) -> None:
        axes = as_axes(target)
        t = self.target.copy()
        for i, ax in enumerate(AXES):
            if ax in axes:
                t[i] = axes[ax]
        if self.guard is not None:
            self.guard(t)
        self.driver.move(target)
        self.target = t

    def set_velocity(self, v: float, settle_s: float = 2.0) -> None:
        """VLS once the platform is at rest (the controller refuses it while moving): a move
        that has just ended may still be settling onto its target for a few servo cycles."""
        deadline = time.monotonic() + settle_s
        while self.driver.is_moving() and time.monotonic() < deadline:
            time.sleep(0.005)
        self.driver.set_velocity(v)

    def position(self) -> Pose:
        a = time.monotonic_ns()
        p = self.driver.position()
        b = time.monotonic_ns()
        if self.on_pose is not None or self.pose_check is not None:
            t_ns, pose = (a + b) // 2, np.asarray(tuple(p), float)
            if self.on_pose is not None:
                self.on_pose(t_ns, pose, self.target)
            if self.pose_check is not None:
                self.pose_check(t_ns, pose)
        return p

    # the rest of the driver's face, as it is
    def stop_now(self) -> None:
        """#24 at once, from any thread."""
        self.driver.stop_now()

    def halt(self) -> None:
        self.driver.halt()

    def on_target(self) -> dict[str, bool]:
        return self.driver.on_target()

    def is_moving(self) -> bool:
        return self.driver.is_moving()

    def servo(self, on: bool = True) -> None:
        self.driver.servo(on)

    def reference(self, timeout: float | None = None) -> None:
        self.driver.reference(timeout)

    def limits(self) -> tuple[Pose, Pose]:
        return self.driver.limits()

    def error(self) -> int:
        return self.driver.error()

    def identify(self) -> dict[str, Any]:
        return self.driver.identify()

    def close(self) -> None:
        self.driver.close()


def _plain(v: Any) -> bool:
    return isinstance(v, int | float | str | bool) or v is None


def sensor_address(ft: Mapping[str, Any]) -> str:
    return f"{ft['host']}:{ft['udp_port']}" if ft["transport"] == "udp" else ft["can_channel"]


class RigDevices:
    """The hexapod, the force sensor (optional) and the OCT grabber of one rig."""

    def __init__(
        self,
        hexapod: TappedHexapod,
        sensor: ForceSensor | None,
        oct: FrameGrabber,
        *,
        info: Mapping[str, Any] | None = None,
        log: Log | None = None,
    ):
        self.hexapod = hexapod
        self.sensor = sensor
        self.oct = oct
        self.info = dict(info or {})
        self.log: Log = log or (lambda text: None)
        self.failures: list[str] = []  # what failed without stopping anything (drain, close)
        self._closing = threading.Event()
        self._drainer: threading.Thread | None = None
        self._closed = False

    @classmethod
    def open(
        cls,
        cfg: Config,
        *,
        force_sensor: bool = True,
        on_pose: PoseListener | None = None,
        log: Log | None = None,
    ) -> RigDevices:
        """Connect and identify the hexapod, open the force sensor (its calibration checked) and
        the OCT grabber; the streams start with start(). A device that fails closes the others."""
        say: Log = log or (lambda text: None)
        opened: list[Any] = []
        try:
            say(f"hexapod: connecting to {cfg['hexapod']['url']}")
            hx = Hexapod.from_config(cfg["hexapod"])
            opened.append(hx)
            info = hx.connect()
            say(f"hexapod: {info.get('idn', info) if isinstance(info, dict) else info}")
            sensor = None
            if force_sensor:
                ft = cfg["ftsensor"]
                say(f"force sensor: connecting to {sensor_address(ft)} ({ft['transport']})")
                # one stale setting for the wrench stream: the watchdog's, the driver's stalls too
                sensor = ForceSensor.from_config(
                    ft, stale_periods=cfg["safety"]["wrench_stale_periods"]
                )
                opened.append(sensor)
            say(f"oct: connecting to {cfg['oct']['url']}")
            grabber = grabber_from_config(cfg["oct"])
            opened.append(grabber)
            grabber.open()
        except BaseException:
            for dev in reversed(opened):
                try:
                    dev.close()
                except Exception as e:  # the first error is the one that matters; this is logged
                    say(f"{type(dev).__name__}: close after a failed open: {e}")
            raise
        return cls(TappedHexapod(hx, on_pose), sensor, grabber, info=info, log=say)

    def __enter__(self) -> RigDevices:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def streams(self) -> list[tuple[str, Stream]]:
        out: list[tuple[str, Stream]] = []
        if self.sensor is not None:
            out.append(("ftsensor", self.sensor))
        out.append(("oct", self.oct))
        return out

    def start(self, drain: bool = True) -> None:
        """Start the streams. `drain`: the listeners take every sample, so a thread empties the
        drivers' own queues (which would otherwise overflow) every 0.1 s."""
        for _, dev in self.streams():
            dev.start()
        if drain and self._drainer is None:
            self._drainer = threading.Thread(target=self._drain, name="drain", daemon=True)
            self._drainer.start()

    def _drain(self) -> None:
        logged: set[str] = set()
        while not self._closing.wait(0.1):
            for name, dev in self.streams():
                try:
                    dev.drain()
                except Exception as e:  # counted; logged once per device
                    self.failures.append(f"{name} drain: {type(e).__name__}: {e}")
                    if name not in logged:
                        logged.add(name)
                        self.log(f"{name}: draining its queue failed ({e}); counted")

    def identity(self) -> dict[str, Any]:
        """What each device said it is (plain values)."""
        out: dict[str, Any] = {"hexapod": {k: v for k, v in self.info.items() if _plain(v)}}
        if self.sensor is not None:
            cal = getattr(self.sensor, "calibration", None)
            addr = getattr(self.sensor, "local_address", None)
            out["ftsensor"] = {"calibration": repr(cal), "local_address": repr(addr)}
        out["oct"] = {"type": type(self.oct).__name__}
        return out

    def counters(self) -> dict[str, Any]:
        """The streams' counters (plain values), and the failures counted here."""
        out: dict[str, Any] = {}
        for name, dev in self.streams():
            try:
                c = dev.counters
                c = c() if callable(c) else c  # a dict, or a method returning one
                out[name] = {k: v for k, v in dict(c).items() if _plain(v)}
            except Exception as e:  # a counter that cannot be read is reported, not hidden
                out[name] = {"error": f"{type(e).__name__}: {e}"}
        if self.failures:
            out["failures"] = len(self.failures)
        return out

    def close(self) -> None:
        """Stop the drain thread, close the grabber, the sensor and the hexapod (never raises)."""
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        if self._drainer is not None:
            self._drainer.join(2.0)
        devices: Sequence[tuple[str, Any]] = [
            ("oct", self.oct), ("ftsensor", self.sensor), ("hexapod", self.hexapod),
        ]  # fmt: skip
        for name, dev in devices:
            if dev is None:
                continue
            try:
                dev.close()
            except Exception as e:
                self.failures.append(f"{name} close: {type(e).__name__}: {e}")
                self.log(f"{name}: close failed: {e}")
