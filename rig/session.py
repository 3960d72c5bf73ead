"""An acquisition session: connect, reference, tare, find contact, then N recorded experiments.

The paper's protocol on the rig (or on the mock rig): the hexapod pushes the needle along its
axis into the phantom while the OCT streams volumes and the force sensor streams wrenches; every
experiment gets a new motion, tool orientation and region-of-interest offset, and goes to its own
HDF5 file through the recorder. The safety path (rig.safety) watches the force in the sensor's
receive thread and the streams from a watchdog; any trip stops the hexapod at once (#24), ends
the experiment with "stopped: <cause>" and nothing moves again until the operator clears the
latch. A device lost mid-experiment halts the motion and closes the file "aborted: <reason>".

    run_session(SessionOptions) -> exit status   (what `rig session` runs)
    Session(cfg, plans, out_dir, ...).run() -> list[ExperimentResult]   (tests drive this)
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig import safety
from rig.plan import ExperimentPlan, plan_experiments
from rig.safety import ForceLimitMonitor, StopLatch, Watchdog


class SessionError(RuntimeError):
    """The session cannot go on; the message says what failed."""


class DeviceLost(SessionError):
    """A device stopped answering or streaming (a pulled cable, a crashed box)."""


@dataclass
class SessionOptions:
    config_path: Path | None = None
    mock: bool = False
    experiments: int = 1
    trajectory: str = "sine"
    duration_s: float = 10.0
    force_limit_n: float | None = None
    out: Path = Path("runs")
    seed: int | None = None
    truth: Path | None = None
    plot: bool = False
    display: bool = False
    session_id: str | None = None
    quiet: bool = False
    overrides: dict | None = None  # config overrides (tests)
    clear_stops_as: str | None = None  # an operator who clears every latch in advance
    mock_args: list[str] = field(default_factory=list)  # extra `rig mock` arguments
    estimate: Path | None = None  # checkpoint: run `rig serve` beside the session
    estimate_device: str = "cpu"
    no_sensor: bool = False  # session.force_sensor = false: estimates alone protect the tissue


@dataclass
class ExperimentResult:
    index: int
    path: Path | None
    status: str
    volumes: int = 0
    wrenches: int = 0
    poses: int = 0
    estimates: int = 0
    drops: int = 0
    gaps: int = 0
    peak_n: float = 0.0
    duration_s: float = 0.0
    plan: ExperimentPlan | None = None
    trip: safety.Trip | None = None
    counters: dict = field(default_factory=dict)


# --- geometry -----------------------------------------------------------------------------------


def rotation(u: float, v: float, w: float) -> np.ndarray:
    """PI's platform rotation R = Rx(U)·Ry(V)·Rz(W), degrees."""
    from recorder.transform import pi_rotation

    return pi_rotation((u, v, w))


class ToolGeometry:
    """Where the needle tip is for a platform pose, and the pose that puts it somewhere."""

    def __init__(self, tool: Any):
        axis = np.asarray(tool["needle_axis"], float)
        self.axis = axis / np.linalg.norm(axis)
        self.sensor_offset = np.asarray(tool["sensor_offset_mm"], float)
        self.tip_platform = self.sensor_offset + float(tool["needle_length_mm"]) * self.axis

    def needle_world(self, orientation: Sequence[float]) -> np.ndarray:
        return rotation(*orientation) @ self.axis

    def tip(self, pose: Sequence[float]) -> np.ndarray:
        p = np.asarray(pose, float)
        return p[:3] + rotation(*p[3:]) @ self.tip_platform

    def pose_for_tip(self, tip_world: Sequence[float], orientation: Sequence[float]) -> np.ndarray:
        xyz = np.asarray(tip_world, float) - rotation(*orientation) @ self.tip_platform
        return np.concatenate([xyz, np.asarray(orientation, float)])


# --- the hexapod as the session sees it: every move and every measured pose tapped ---------------


class _HexapodTap:
    """Forwards to the driver; reports each commanded target and each measured pose."""

    def __init__(self, hexapod: Any, on_pose: Callable[[int, np.ndarray, np.ndarray], Any]):
        self._hx = hexapod
        self._on_pose = on_pose
        self.target = np.zeros(6)

    def move(self, target: Any) -> None:
        self._hx.move(target)
        from drivers.hexapod.driver import as_axes

        axes = as_axes(target)
        order = ("X", "Y", "Z", "U", "V", "W")
        t = self.target.copy()
        for i, ax in enumerate(order):
            if ax in axes:
                t[i] = axes[ax]
        self.target = t

    def set_velocity(self, v: float, settle_s: float = 2.0) -> None:
        """VLS once the platform is at rest (the controller refuses it while moving): a move
        that has just ended may still be settling onto its target for a few servo cycles."""
        deadline = time.monotonic() + settle_s
        while self._hx.is_moving() and time.monotonic() < deadline:
            time.sleep(0.005)
        self._hx.set_velocity(v)

    def position(self) -> Any:
        a = time.monotonic_ns()
        p = self._hx.position()
        b = time.monotonic_ns()
        self._on_pose((a + b) // 2, np.asarray(tuple(p), float), self.target)
        return p

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hx, name)


# --- live counters for the progress line ----------------------------------------------------------


class _Rate:
    """Samples per second over the last second."""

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


# --- the session --------------------------------------------------------------------------------


class Session:
    """One session on one rig; `run()` does everything and always leaves the hexapod stopped
    or retracted and every file closed with its status."""

    def __init__(
        self,
        cfg: Any,
        plans: list[ExperimentPlan],
        out_dir: Path,
        session_id: str,
        *,
        console: Any = None,
        quiet: bool = False,
        publisher: Any = None,
        clear_stops_as: str | None = None,
        on_experiment_start: Callable[[Session, ExperimentPlan], Any] | None = None,
        software_version: str | None = None,
        listen_bus: bool = False,
        require_estimates: bool | None = None,
        estimator_info: dict | None = None,
    ):
        self.cfg = cfg
        self.plans = plans
        self.out_dir = Path(out_dir)
        self.session_id = session_id
        self.console = console
        self.quiet = quiet
        self.publisher = publisher
        self.clear_stops_as = clear_stops_as
        self.on_experiment_start = on_experiment_start
        self.listen_bus = listen_bus
        s = cfg["safety"]
        self.has_sensor = bool(cfg["session"]["force_sensor"])
        # an estimator is expected: limits trip on its estimates, and nothing moves before the first
        self.require_estimates = (
            bool(s["estimate_stop"]) if require_estimates is None else bool(require_estimates)
        )
        self.estimator_info = dict(estimator_info or {})
        if self.require_estimates and not listen_bus:
            raise SessionError(
                "estimates are required (safety.estimate_stop or --estimate) but the session "
                "does not listen on the bus for them (listen_bus=False)"
            )
        if not self.has_sensor and not s["estimate_stop"]:
            raise SessionError(
                "session.force_sensor = false needs safety.estimate_stop = true: without a force "
                "sensor, estimates are the only protection"
            )
        if software_version is None:
            import rig

            software_version = getattr(rig, "__version__", "0")
        self.software_version = software_version
        self.geometry = ToolGeometry(cfg["tool"])
        self.hexapod: Any = None
        self.sensor: Any = None
        self.grabber: Any = None
        self.latch: StopLatch | None = None
        self.watchdog: Watchdog | None = None
        self.monitor: ForceLimitMonitor | None = None
        self.recorder: Any = None
        self.results: list[ExperimentResult] = []
        self.interrupted = False
        self.failure: str | None = None  # the device failure that ended the session
        self._recent: deque[np.ndarray] = deque(maxlen=10)  # tip forces for contact detection
        self._raw: list[np.ndarray] | None = None  # raw SI wrenches while taring
        self._raw_need = 0
        self._raw_buf = np.zeros((0, 6))
        self._raw_done = threading.Event()
        self._wr_rate = _Rate()
        self._vol_rate = _Rate()
        self._last_f = 0.0
        self._oct_events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._drainer: threading.Thread | None = None
        self._bus_thread: threading.Thread | None = None
        self.estimates: safety.EstimateMonitor | None = None
        self.chain: Any = None
        self.contact_pose: np.ndarray | None = None
        self._surface_found = False
        self.reference_tip: np.ndarray | None = None
        self.utc_start = _dt.datetime.now(_dt.UTC).isoformat()

    # ------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        if self.console is not None:
            self.console.print(text)
        elif not self.quiet:
            print(text, flush=True)

    # ------------------------------------------------------------------ stream listeners
    def _on_wrench_processed(self, sample: Any, w: np.ndarray, tip: np.ndarray, f: float) -> None:
        now = time.monotonic_ns()
        self._wr_rate.tick(now)
        self._last_f = f
        self._recent.append(tip)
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
            from rig import bus

            pub.publish(
                "wrench",
                bus.wrench_header(sample.t_ns, sample.ft_sequence, sample.status, tip, f),
                w,
            )

    def _on_volume(self, vol: Any) -> None:
        self._vol_rate.tick(time.monotonic_ns())
        if self.watchdog is not None:
            self.watchdog.seen("volume", vol.t_recv_ns)
        rec = self.recorder
        if rec is not None:
            rec.put_volume(vol)
        pub = self.publisher
        if pub is not None:
            from rig import bus

            pub.publish("volume", bus.volume_header(vol.frame_index, vol.t_ns), vol.data)

    def _on_oct_event(self, kind: str, detail: str) -> None:
        self._oct_events.append((time.monotonic_ns(), kind, detail))
        rec = self.recorder
        if rec is not None and kind not in ("connected",):
            rec.put_event(time.monotonic_ns(), f"oct {kind}", detail)

    def _on_pose(self, t_ns: int, pose: np.ndarray, target: np.ndarray) -> None:
        rec = self.recorder
        if rec is not None:
            rec.put_pose(t_ns, pose, target)
        pub = self.publisher
        if pub is not None:
            from rig import bus

            pub.publish("pose", bus.pose_header(t_ns), pose)

    def _on_trip(self, trip: safety.Trip) -> None:
        rec = self.recorder
        if rec is not None:
            rec.put_event(trip.t_ns, "stop", f"{trip.cause}: {trip.detail}")
        self._publish_event("stop", f"{trip.cause}: {trip.detail}", trip.t_ns)

    def _on_clear(self, operator: str, trip: safety.Trip) -> None:
        rec = self.recorder
        detail = f"latch cleared by {operator} (was {trip.cause})"
        if rec is not None:
            rec.put_event(time.monotonic_ns(), "clear", detail)
        self._publish_event("clear", detail)

    def _publish_event(self, kind: str, detail: str, t_ns: int | None = None) -> None:
        pub = self.publisher
        if pub is not None:
            from rig import bus

            with contextlib.suppress(Exception):
                pub.publish("event", bus.event_header(kind, detail, t_ns))

    def event(self, kind: str, detail: str) -> None:
        """An event in the current file (if any) and on the bus."""
        rec = self.recorder
        if rec is not None:
            rec.put_event(time.monotonic_ns(), kind, detail)
        self._publish_event(kind, detail)

    # ------------------------------------------------------------------ connect
    def connect(self) -> None:
        from drivers.ftsensor import ForceSensor
        from drivers.hexapod import Hexapod
        from drivers.oct import from_config as grabber_from_config
        from recorder import transform

        cfg = self.cfg
        self.say(f"hexapod: connecting to {cfg['hexapod']['url']}")
        hx = Hexapod.from_config(cfg["hexapod"])
        info = hx.connect()
        self.hexapod = _HexapodTap(hx, self._on_pose)
        self.say(f"hexapod: {info.get('idn', info) if isinstance(info, dict) else info}")
        self.latch = StopLatch(hx.stop_now, self._on_trip, self._on_clear)
        s = cfg["safety"]
        self.watchdog = Watchdog(self.latch)
        self.watchdog.watch(
            "volume", safety.STALE_VOLUME, 1 / cfg["oct"]["rate_hz"], s["volume_stale_periods"]
        )
        if self.has_sensor:
            self.watchdog.watch(
                "wrench",
                safety.STALE_WRENCH,
                1 / cfg["ftsensor"]["rate_hz"],
                s["wrench_stale_periods"],
            )
            self.chain = transform.ForceChain.from_tool(cfg["tool"])
            self.monitor = ForceLimitMonitor(
                self.latch,
                s["force_limit_n"],
                self.chain,
                downstream=self._on_wrench_processed,
                on_wrench=lambda t: self.watchdog.seen("wrench", t),
            )
            self.monitor.armed = True
            ft = cfg["ftsensor"]
            where = (
                f"{ft['host']}:{ft['udp_port']}" if ft["transport"] == "udp" else ft["can_channel"]
            )
            self.say(f"force sensor: connecting to {where} ({ft['transport']})")
            self.sensor = ForceSensor.from_config(ft.to_dict() if hasattr(ft, "to_dict") else ft)
            self.sensor.add_listener(self.monitor)
            # repeated implausible sequence numbers: the records may not be the box's, a stop
            self.sensor.add_fault_listener(self.monitor.on_stream_fault)
            self.sensor.start()
        else:
            self.say(
                "force sensor: none (session.force_sensor = false): no wrench stream, no labels; "
                "protected by the estimator alone"
            )
        self.say(f"oct: connecting to {cfg['oct']['url']}")
        self.grabber = grabber_from_config(cfg["oct"])
        self.grabber.add_listener(self._on_volume)
        self.grabber.add_event_listener(self._on_oct_event)
        self.grabber.open()
        self.grabber.start()
        self._drainer = threading.Thread(target=self._drain_queues, name="drain", daemon=True)
        self._drainer.start()
        self.estimates = safety.EstimateMonitor(
            self.latch,
            s["estimate_limit_n"],
            s["predict_limit_n"],
            enabled=s["estimate_stop"] or self.require_estimates,
            watchdog=self.watchdog,
            period_s=1 / cfg["oct"]["rate_hz"],
            stale_periods=s["estimate_stale_periods"],
            stale_stop=s["estimate_stop"],
            downstream=self._on_estimate,
        )
        if self.listen_bus:
            self._start_bus_listener()
        self._publish_event(
            "limits",
            json.dumps({k: s[k] for k in ("force_limit_n", "estimate_limit_n", "predict_limit_n")}),
        )
        self._wait_streams(5.0)
        if self.require_estimates:
            self._wait_estimates(float(cfg["session"]["estimate_wait_s"]))
        self.watchdog.arm()
        self.watchdog.start()

    def _on_estimate(self, header: dict, t_recv_ns: int) -> None:
        rec = self.recorder
        if rec is not None:
            rec.put_estimate(header, t_recv_ns)

    def _wait_estimates(self, timeout_s: float) -> None:
        """Nothing moves under estimate-based protection before the estimator is streaming."""
        ep = self.cfg["bus"]["estimate_endpoint"]
        self.say(f"estimator: waiting for the first estimate on {ep}")
        if not self.estimates.first.wait(timeout_s):
            raise DeviceLost(
                f"estimator: no estimate on {ep} within session.estimate_wait_s = {timeout_s:g} s "
                f"(estimates are required: safety.estimate_stop or --estimate)"
            )
        h = self.estimates.last or {}
        self.estimator_info.setdefault("model", h.get("model"))
        self.estimator_info.setdefault("horizon", h.get("horizon"))
        self.estimator_info.setdefault("endpoint", ep)
        s = self.cfg["safety"]
        self.say(
            f"estimator: {h.get('model')} (horizon {h.get('horizon')}) streaming; limits "
            f"estimate {s['estimate_limit_n']:g} N, predicted {s['predict_limit_n']:g} N"
            + ("; stale stream stops" if s["estimate_stop"] else "")
        )

    def _start_bus_listener(self) -> None:
        """Operator stops (`event` kind "stop") and estimates from the estimator's endpoint."""
        from rig import bus

        try:
            sub = bus.Subscriber(self.cfg["bus"]["estimate_endpoint"], ["event", "estimate"])
        except bus.BusError as e:
            self.say(f"bus: not listening for operator stops and estimates ({e})")
            return
        own = getattr(self.publisher, "src", None)

        def loop() -> None:
            try:
                while not self._closing.is_set():
                    msg = sub.recv(100)
                    if msg is None:
                        continue
                    h = msg.header
                    if msg.topic == "estimate":
                        self.estimates.on_estimate(h, time.monotonic_ns())
                    elif h.get("kind") == "stop" and h.get("src") != own:
                        self.latch.trip(safety.OPERATOR, f"bus event: {h.get('detail', '')}")
            finally:
                sub.close()

        self._bus_thread = threading.Thread(target=loop, name="bus-listener", daemon=True)
        self._bus_thread.start()

    def _drain_queues(self) -> None:
        """Everything is taken by the listeners; keep the drivers' own queues from overflowing."""
        while not self._closing.wait(0.1):
            for dev in (self.sensor, self.grabber):
                if dev is not None:
                    with contextlib.suppress(Exception):
                        dev.drain()

    def _wait_streams(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        need_wr = 10 if self.has_sensor else -1
        while time.monotonic() < deadline:
            if self._wr_rate.count > need_wr and self._vol_rate.count > 2:
                return
            time.sleep(0.02)
        missing = []
        if self._wr_rate.count <= need_wr:
            missing.append(f"force sensor ({self._wr_rate.count} wrench records)")
        if self._vol_rate.count <= 2:
            missing.append(f"OCT ({self._vol_rate.count} volumes)")
        raise DeviceLost(f"no data within {timeout_s} s from: {', '.join(missing)}")

    # ------------------------------------------------------------------ motion helpers
    def _check_latch(self, what: str) -> None:
        if self.latch is not None and self.latch.is_set():
            raise _Tripped(what)

    def _move_and_wait(self, pose: Sequence[float], timeout_s: float = 60.0) -> None:
        self._check_latch("move")
        self.hexapod.move(list(map(float, pose)))
        deadline = time.monotonic() + timeout_s
        while True:
            self._check_latch("move")
            if all(self.hexapod.on_target().values()):
                return
            if time.monotonic() > deadline:
                raise SessionError(f"hexapod did not reach {list(pose)} within {timeout_s} s")
            time.sleep(0.01)

    def prepare(self) -> None:
        """Reference, servo, move above the expected surface."""
        hx, cfg = self.hexapod, self.cfg
        self.say("hexapod: referencing")
        hx.servo(True)
        hx.reference(cfg["hexapod"]["reference_timeout_s"])
        hx.set_velocity(cfg["hexapod"]["max_velocity"])
        s = cfg["session"]
        start = np.zeros(6)
        start[2] = s["surface_z_mm"]
        self.reference_tip = self.geometry.tip(start)  # expected contact, untilted
        self.say(f"hexapod: moving {s['approach_height_mm']} mm above the expected surface")

    def tare(self, pose: Sequence[float]) -> np.ndarray | None:
        """Bias out of contact: mean raw SI wrench minus the tool gravity at this pose."""
        if not self.has_sensor:
            return None
        n = int(self.cfg["ftsensor"]["bias_samples"])
        self._raw_done.clear()
        self._raw_need = n
        self._raw = []
        if not self._raw_done.wait(max(2.0, 3 * n / self.cfg["ftsensor"]["rate_hz"])):
            self._raw = None
            raise DeviceLost(f"force sensor: fewer than {n} records for the tare")
        bias = self.chain.set_tare(self._raw_buf, tuple(pose[3:6]))
        self.chain.set_pose(pose)
        return bias

    def find_contact(self, above: np.ndarray, orientation: Sequence[float]) -> np.ndarray:
        """Slow approach along the needle until the tip force passes the contact threshold."""
        s = self.cfg["session"]
        hx = self.hexapod
        direction = self.geometry.needle_world(orientation)
        if not self.has_sensor:
            return self._contact_at_surface(above, direction)
        end = above.copy()
        end[:3] += s["max_approach_mm"] * direction
        self._recent.clear()
        hx.set_velocity(s["approach_speed"])
        try:
            self._check_latch("approach")
            hx.move(list(map(float, end)))
            t_end = time.monotonic() + s["max_approach_mm"] / s["approach_speed"] + 5.0
            threshold = s["contact_threshold_n"]
            while True:
                self._check_latch("approach")
                recent = list(self._recent)
                if len(recent) >= self._recent.maxlen:
                    f = float(np.linalg.norm(np.mean(recent, axis=0)))
                    if f > threshold:
                        hx.halt()
                        break
                if time.monotonic() > t_end or (
                    not hx.is_moving() and time.monotonic() > t_end - 5.0
                ):
                    raise SessionError(
                        f"no contact within session.max_approach_mm = {s['max_approach_mm']} mm "
                        f"(tip force stayed below session.contact_threshold_n = {threshold} N)"
                    )
                time.sleep(0.002)
            deadline = time.monotonic() + 5.0
            while hx.is_moving() and time.monotonic() < deadline:
                time.sleep(0.005)
            contact = np.asarray(tuple(hx.position()), float)
        finally:
            if self.latch is None or not self.latch.is_set():
                hx.set_velocity(self.cfg["hexapod"]["max_velocity"])
        return contact

    def _contact_at_surface(self, above: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """No sensor, no search by force: the tip goes, slowly, to the configured surface."""
        s = self.cfg["session"]
        contact = above.copy()
        contact[:3] += s["approach_height_mm"] * direction
        self.hexapod.set_velocity(s["approach_speed"])
        try:
            self._move_and_wait(contact, s["approach_height_mm"] / s["approach_speed"] + 10.0)
        finally:
            if self.latch is None or not self.latch.is_set():
                self.hexapod.set_velocity(self.cfg["hexapod"]["max_velocity"])
        self._publish_event(
            "contact",
            f"no force sensor: contact taken at session.surface_z_mm = {s['surface_z_mm']:g} mm",
        )
        return np.asarray(tuple(self.hexapod.position()), float)

    # ------------------------------------------------------------------ one experiment
    def _trajectory(self, plan: ExperimentPlan, start: np.ndarray):
        from rig import trajectory as tr

        cfg = self.cfg
        rate = cfg["hexapod"]["command_rate_hz"]
        axis = self.geometry.needle_world(plan.orientation_deg)
        if plan.kind == "sine":
            traj = tr.sine(
                start,
                axis,
                amplitude_mm=plan.amplitude_mm,
                freq_hz=plan.frequency_hz,
                duration_s=plan.duration_s,
                rate_hz=rate,
                offset_mm=plan.offset_mm,
                phase_rad=plan.phase_rad,
            )
        else:
            traj = tr.spline(
                start,
                axis,
                d0_mm=0.0,
                dmax_mm=plan.depth_mm,
                knot_s=plan.knot_s,
                duration_s=plan.duration_s,
                rate_hz=rate,
                seed=plan.spline_seed,
            )
        lo, hi = self.hexapod.limits()
        tr.validate(traj, tr.Limits.from_config(cfg["hexapod"]).intersect(lo, hi))
        return traj

    def _pose_above(self, plan: ExperimentPlan) -> np.ndarray:
        s = self.cfg["session"]
        target = self.reference_tip.copy()
        target[0] += plan.roi_offset_mm[0]
        target[1] += plan.roi_offset_mm[1]
        up = -self.geometry.needle_world(plan.orientation_deg)
        target += s["approach_height_mm"] * up
        return self.geometry.pose_for_tip(target, plan.orientation_deg)

    def run_experiment(self, plan: ExperimentPlan, progress: Any = None) -> ExperimentResult:
        from recorder.recorder import Recorder
        from recorder.writer import ExperimentWriter
        from rig import trajectory as tr

        cfg = self.cfg
        self._check_space(plan)
        above = self._pose_above(plan)
        self.hexapod.set_velocity(cfg["hexapod"]["max_velocity"])
        self._move_and_wait(above)
        self.tare(above)
        contact = self.find_contact(above, plan.orientation_deg)
        if not self._surface_found:  # later approaches start just above the real surface
            self.reference_tip[2] = self.geometry.tip(contact)[2]
            self._surface_found = True
        traj = self._trajectory(plan, contact)
        path = self.out_dir / f"exp-{plan.index:03d}.h5"
        meta = {
            "plan": plan.to_dict(),
            "contact_pose": contact.tolist(),
            "contact": "force threshold" if self.has_sensor else "configured surface (no sensor)",
            **json.loads(traj.to_json()),
        }
        r = cfg["recorder"]
        writer = ExperimentWriter(
            path,
            session_id=self.session_id,
            experiment_index=plan.index,
            rig_config_text=cfg.text,
            trajectory_json=json.dumps(meta),
            software_version=self.software_version,
            compression=r["compression"],
            flush_interval_s=r["flush_interval_s"],
            volume_shape=tuple(cfg["oct"]["shape"]),
            created_utc=_dt.datetime.now(_dt.UTC).isoformat(),
            estimator_json=self.estimator_info or None,
        )
        rec = Recorder(
            writer,
            wrench_period_ns=1e9 / cfg["ftsensor"]["rate_hz"],
            queue_size=r["queue_size"],
            on_error=lambda e: self.latch.trip("write error", str(e)),  # a full disk stops motion
        )
        rec.start()
        if self.monitor is not None:
            self.monitor.reset_peak()
        self.recorder = rec
        result = ExperimentResult(plan.index, path, "recording", plan=plan)
        rec.put_event(time.monotonic_ns(), "start", f"experiment {plan.index}: {plan.kind}")
        self._publish_event("start", f"experiment {plan.index} -> {path}")
        if self.on_experiment_start is not None:
            self.on_experiment_start(self, plan)
        # VLS just above the trajectory's own peak speed: the controller then follows the
        # streamed targets smoothly instead of dashing to each one and waiting
        speed = np.abs(np.diff(traj.poses, axis=0)).max(initial=0.0) * traj.rate_hz
        self.hexapod.set_velocity(
            float(min(cfg["hexapod"]["max_velocity"], max(0.1, 1.25 * speed)))
        )
        executor = tr.Executor(
            self.hexapod,
            traj,
            cfg["hexapod"]["command_rate_hz"],
            cfg["hexapod"]["pose_rate_hz"],
            stop=self.latch,
            approach=False,
        )
        box: dict[str, Any] = {}
        worker = threading.Thread(
            target=lambda: box.setdefault("trace", executor.run()), name="executor", daemon=True
        )
        t0 = time.monotonic()
        worker.start()
        try:
            while worker.is_alive():
                worker.join(0.1)
                if progress is not None:
                    progress(time.monotonic() - t0, plan.duration_s, self.live())
        except KeyboardInterrupt:
            self.interrupted = True
            self.latch.trip(safety.OPERATOR, "Ctrl-C")
            worker.join(5.0)
        trace = box.get("trace")
        result.duration_s = time.monotonic() - t0
        status = "complete"
        if trace is not None and trace.error is not None:
            status = self._device_failure(trace.error)
        elif self.latch.is_set():
            with contextlib.suppress(Exception):
                self.hexapod._hx.stop_now()  # a MOV may have raced the trip: stop once more
            self._settle()
            status = self._stopped_status()
        if rec.write_error is not None:  # the disk failed; the recorder's trip stopped the motion
            status = f"aborted: write error: {rec.write_error}"
        self._finish(result, status)
        if rec.write_error is not None:  # (also when it failed only while closing)
            result.status = writer.status
            self.failure = f"write error on {path}: motion stopped; {writer.outcome}"
        return result

    def _check_space(self, plan: ExperimentPlan) -> None:
        """Refuse an experiment whose file would not fit on the disk (before it moves)."""
        from recorder.writer import check_free_space, expected_bytes

        cfg = self.cfg
        need = expected_bytes(
            plan.duration_s, tuple(cfg["oct"]["shape"]), cfg["oct"]["rate_hz"],
            cfg["ftsensor"]["rate_hz"] if self.has_sensor else 0.0, cfg["hexapod"]["pose_rate_hz"],
        )  # fmt: skip
        try:
            check_free_space(self.out_dir, need, f"experiment {plan.index} ({plan.duration_s:g} s)")
        except OSError as e:
            self.failure = str(e)
            raise SessionError(str(e)) from None

    def _settle(self) -> None:
        """Let the trip's own records reach the file before it closes: the stop event, and
        the wrench record that tripped (both come from the receive thread)."""
        self.latch.wait_settled(2.0)
        trip = self.latch.tripped
        if self.monitor is not None and trip is not None and trip.cause == safety.FORCE_LIMIT:
            self.monitor.wait_processed(self.monitor.samples + 1, 0.5)
        est = self.estimates
        if est is not None and trip is not None and trip.cause in safety.ESTIMATE_CAUSES:
            est.wait_processed(est.estimates, 0.5)  # the estimate that tripped is recorded

    def _device_failure(self, error: BaseException) -> str:
        from drivers.hexapod.client import GcsError, HexapodConnectionLost

        if isinstance(error, HexapodConnectionLost | ConnectionError | OSError):
            reason = f"hexapod connection lost: {error}"
            self.latch.trip(safety.HEXAPOD_ERROR, reason)
            self.failure = reason
            return f"aborted: {reason}"
        if isinstance(error, GcsError):
            self.latch.trip(safety.HEXAPOD_ERROR, str(error))
            return f"stopped: {safety.HEXAPOD_ERROR} ({error})"
        reason = f"{type(error).__name__}: {error}"
        self.latch.trip(safety.HEXAPOD_ERROR, reason)
        self.failure = reason
        return f"aborted: {reason}"

    def _stopped_status(self) -> str:
        trip = self.latch.tripped
        if trip is None:
            return "complete"
        if trip.cause in (safety.STALE_WRENCH, safety.STALE_VOLUME):
            # a stall that does not end within a second is a lost device
            name = "wrench" if trip.cause == safety.STALE_WRENCH else "volume"
            rate = self._wr_rate if name == "wrench" else self._vol_rate
            before = rate.count
            time.sleep(1.0)
            if rate.count == before:
                dev = "force sensor" if name == "wrench" else "OCT"
                reason = f"{dev} lost ({trip.detail}, nothing for 1 s after)"
                self.failure = reason
                return f"aborted: {reason}"
        return f"stopped: {trip.cause}"

    def live(self) -> dict:
        now = time.monotonic_ns()
        return {
            "volumes_per_s": self._vol_rate.rate(now),
            "wrench_per_s": self._wr_rate.rate(now),
            "force_n": self._last_f,
            "peak_n": self.monitor.peak_n if self.monitor else 0.0,
        }

    def _finish(self, result: ExperimentResult, status: str) -> None:
        rec, self.recorder = self.recorder, None
        result.status = status
        result.trip = self.latch.tripped if self.latch else None
        result.peak_n = self.monitor.peak_n if self.monitor else 0.0
        if rec is None:
            return
        rec.put_event(time.monotonic_ns(), "devices", json.dumps(self._device_counters()))
        counters = rec.close(status)
        result.counters = counters
        result.volumes = int(counters["volume"]["written"])
        result.wrenches = int(counters["wrench"]["written"])
        result.poses = int(counters["pose"]["written"])
        result.estimates = int(counters.get("estimate", {}).get("written", 0))
        result.drops = sum(int(counters[s]["dropped"]) for s in ("volume", "wrench", "pose"))
        result.gaps = sum(int(counters[s]["gaps"]) for s in ("volume", "wrench"))

    def _device_counters(self) -> dict:
        out: dict[str, Any] = {}
        for name, dev in (("ftsensor", self.sensor), ("oct", self.grabber)):
            with contextlib.suppress(Exception):
                out[name] = {k: v for k, v in dict(dev.counters).items() if _plain(v)}
        return out

    def retract(self) -> None:
        """Back out along the needle (only when the latch is clear)."""
        if self.latch.is_set():
            return
        self.hexapod.set_velocity(self.cfg["hexapod"]["max_velocity"])
        pos = np.asarray(tuple(self.hexapod.position()), float)
        up = -self.geometry.needle_world(pos[3:])
        pos[:3] += self.cfg["session"]["retract_mm"] * up
        with self._estimate_limits_resting():
            self._move_and_wait(pos)

    @contextlib.contextmanager
    def _estimate_limits_resting(self):
        """Backing out relieves the force the estimator still sees in its (lagging) volumes: its
        limit checks rest from the operator's clear to the end of the retraction; the stale
        stream check and the measured force limit do not."""
        est = self.estimates
        before = est.suspended if est is not None else False
        if est is not None:
            est.suspended = True
        try:
            yield
        finally:
            if est is not None:
                est.suspended = before

    def _handle_trip(self) -> bool:
        """After a stop: True to go on (the operator cleared the latch), False to end."""
        trip = self.latch.tripped
        self.say(f"[bold red]STOP[/]: {trip.cause}: {trip.detail}")
        if self.failure or self.interrupted:
            return False
        operator = self.clear_stops_as
        if operator is None and sys.stdin.isatty() and not self.quiet:
            answer = input("Latch set. Clear it, retract and go on? [y/N] ").strip().lower()
            if answer in ("y", "yes"):
                import getpass

                operator = getpass.getuser()
        if operator is None:
            self.say("The stop latch stays set: the hexapod stays where it stopped.")
            return False
        with self._estimate_limits_resting():
            self.latch.clear(operator)
            self.say(f"latch cleared by {operator}; retracting")
            # the clear acknowledges the controller's error 10 of our own #24s (trip and repeat):
            # read it here, so no later command of the retraction reports it as a new fault
            code = self.hexapod.error()
            if code not in (0, 10):
                raise SessionError(f"hexapod: error {code} pending after the stop; not retracting")
            self.retract()
        return True

    # ------------------------------------------------------------------ the whole run
    def run(self, progress_factory: Callable[[ExperimentPlan], Any] | None = None):
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.plans:  # the first experiment must fit before anything connects
            self._check_space(self.plans[0])
        try:
            self.connect()
            self.prepare()
            for i, plan in enumerate(self.plans):
                self.say(f"experiment {plan.index}: {_describe(plan)}")
                progress = progress_factory(plan) if progress_factory else None
                try:
                    result = self.run_experiment(plan, progress)
                except _Tripped:
                    result = ExperimentResult(plan.index, None, self._stopped_status(), plan=plan)
                    self._finish(result, result.status)
                finally:
                    if progress is not None and hasattr(progress, "close"):
                        progress.close()
                self.results.append(result)
                try:
                    if self.latch.is_set():
                        go_on = self._handle_trip()
                    else:
                        self.retract()
                        go_on = True
                except _Tripped:  # stopped again while backing out (a dead estimator's stream
                    # stays stale): the latch stays set and the session ends stopped, not aborted
                    trip = self.latch.tripped
                    self.say(f"[bold red]STOP[/] while retracting: {trip.cause}: {trip.detail}; "
                             "the latch stays set")  # fmt: skip
                    go_on = False
                if not go_on:
                    for p in self.plans[i + 1 :]:
                        self.results.append(ExperimentResult(p.index, None, "not run", plan=p))
                    break
        except KeyboardInterrupt:
            self.interrupted = True
            if self.latch is not None:
                self.latch.trip(safety.OPERATOR, "Ctrl-C")
            self._abort_open("stopped: operator")
        except Exception as e:
            self.failure = self.failure or f"{type(e).__name__}: {e}"
            if self.latch is not None:
                self.latch.trip(safety.HEXAPOD_ERROR if _is_hexapod(e) else "session error", str(e))
            self._abort_open(f"aborted: {self.failure}")
            raise
        finally:
            self.close()
        return self.results

    def _abort_open(self, status: str) -> None:
        if self.recorder is not None:
            idx = self.recorder_index
            result = ExperimentResult(idx, None, status)
            self._finish(result, status)
            self.results.append(result)

    @property
    def recorder_index(self) -> int:
        return len(self.results)

    def close(self) -> None:
        self._closing.set()
        for t in (self._drainer, self._bus_thread):
            if t is not None:
                t.join(2.0)
        if self.watchdog is not None:
            self.watchdog.close()
        for dev in (self.grabber, self.sensor):
            if dev is not None:
                with contextlib.suppress(Exception):
                    dev.close()
        if self.hexapod is not None:
            with contextlib.suppress(Exception):
                self.hexapod.close()


def _plain(v: Any) -> bool:
    return isinstance(v, int | float | str | bool) or v is None


class _Tripped(Exception):
    """The latch was set while the session was preparing a move."""


def _is_hexapod(e: BaseException) -> bool:
    return type(e).__module__.startswith("drivers.hexapod")


def _describe(plan: ExperimentPlan) -> str:
    o = ", ".join(f"{x:+.1f}" for x in plan.orientation_deg)
    r = ", ".join(f"{x:+.2f}" for x in plan.roi_offset_mm)
    if plan.kind == "sine":
        m = f"sine to {plan.depth_mm:.2f} mm at {plan.frequency_hz:.2f} Hz"
    else:
        m = f"spline to {plan.depth_mm:.2f} mm, knots every {plan.knot_s:g} s"
    return f"{m}, {plan.duration_s:g} s; tool UVW ({o}) deg; ROI offset ({r}) mm"


# --- the mock rig in a child process --------------------------------------------------------------


class MockChild:
    """`python -m rig.cli mock` on ephemeral loopback ports; the ready line gives the endpoints.

    The child watches its stdin: when this process dies (even by kill -9) the pipe closes and the
    child shuts down, so no mock rig outlives its session.
    """

    def __init__(self, config_path: Path | None, truth: Path | None, extra: Sequence[str] = ()):
        cmd = [sys.executable, "-m", "rig.cli", "mock", "--host", "127.0.0.1",
               "--hexapod-port", "0", "--no-serial", "--netft-udp-port", "0",
               "--netft-tcp-port", "0", "--netft-http-port", "0", "--oct-port", "0",
               "--exit-on-stdin-eof"]  # fmt: skip
        if config_path is not None:
            cmd += ["--config", str(config_path)]
        if truth is not None:
            cmd += ["--truth", str(truth)]
        cmd += list(extra)
        self.cmd = cmd
        self.proc: subprocess.Popen | None = None
        self.ready: dict | None = None

    def start(self, timeout_s: float = 30.0) -> dict:
        import tempfile

        # stderr goes to a file: a pipe nobody reads would block the child once it filled up
        self._err = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            self.cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err
        )
        deadline = time.monotonic() + timeout_s
        buf = b""
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                err = self._stderr()
                self.close()
                raise SessionError(f"the mock rig did not start ({' '.join(self.cmd)}): {err}")
            r, _, _ = select.select([self.proc.stdout], [], [], min(left, 0.2))
            if r:
                chunk = os.read(self.proc.stdout.fileno(), 65536)
                if not chunk:
                    continue
                buf += chunk
        line = buf.split(b"\n", 1)[0]
        try:
            self.ready = json.loads(line)
        except json.JSONDecodeError as e:
            self.close()
            raise SessionError(f"the mock rig's ready line is not JSON: {line[:200]!r}") from e
        return self.ready

    def _stderr(self) -> str:
        err = getattr(self, "_err", None)
        if self.proc is None or err is None:
            return ""
        if self.proc.poll() is None:
            return "(no ready line in time)"
        with contextlib.suppress(Exception):
            err.seek(0)
            return err.read().decode(errors="replace").strip()[-2000:]
        return ""

    def close(self, timeout_s: float = 10.0) -> int | None:
        p, self.proc = self.proc, None
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in (p.stdin, p.stdout, getattr(self, "_err", None)):
            if f is not None:
                with contextlib.suppress(Exception):
                    f.close()
        return p.returncode


# --- the estimator in a child process ------------------------------------------------------------


def _parent_death_signal() -> Callable[[], Any] | None:
    """Linux: a preexec hook that has the child sent SIGTERM when the session dies (even by
    kill -9). libc is loaded here, in the parent: between fork and exec the hook only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class EstimatorChild:
    """`python -m rig.cli serve` beside the session: volumes from `bus_in`, estimates on its own
    endpoint (`bus_out`; port 0 binds an ephemeral one, read back from its start line).

    Its own process, so the estimator's compute never takes the GIL from the receive threads
    that carry the measured-force stop. stderr is read by a thread (the status lines), the last
    lines are kept for the error message.
    """

    START = re.compile(r"estimates on (\S+)\s*$")

    def __init__(
        self,
        checkpoint: Path,
        bus_in: str,
        bus_out: str,
        config_path: Path | None = None,
        device: str = "cpu",
    ):
        cmd = [sys.executable, "-m", "rig.cli", "serve", "--checkpoint", str(checkpoint),
               "--bus-in", bus_in, "--bus-out", bus_out, "--device", device]  # fmt: skip
        if config_path is not None:
            cmd += ["--config", str(config_path)]
        self.cmd = cmd
        self.proc: subprocess.Popen | None = None
        self.endpoint: str | None = None
        self.lines: deque[str] = deque(maxlen=40)
        self._started = threading.Event()
        self._reader: threading.Thread | None = None

    def start(self, timeout_s: float = 60.0) -> str:
        """Start it and wait for its start line; returns the endpoint it publishes on."""
        self.proc = subprocess.Popen(
            self.cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            preexec_fn=_parent_death_signal(),
        )
        self._reader = threading.Thread(target=self._read, name="serve-stderr", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not self._started.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self._reader.join(1.0)
                why = (
                    "exited" if self.proc.poll() is not None else f"no start line in {timeout_s} s"
                )
                tail = " | ".join(self.lines) or "(no output)"
                self.close()
                raise SessionError(f"the estimator ({' '.join(self.cmd)}) {why}: {tail}")
        return self.endpoint

    def _read(self) -> None:
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            m = self.START.search(line)
            if m and not self._started.is_set():
                self.endpoint = m.group(1)
                self._started.set()

    def close(self, timeout_s: float = 10.0) -> int | None:
        p, self.proc = self.proc, None
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGINT)  # rig serve prints its final stats and exits 0
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self._reader is not None:
            self._reader.join(2.0)
        with contextlib.suppress(Exception):
            p.stderr.close()
        return p.returncode


# --- progress and summary (rich) --------------------------------------------------------------------


class _Progress:
    """A rich progress bar for one experiment with live rates and force."""

    def __init__(self, console: Any, plan: ExperimentPlan, limit_n: float):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._p = Progress(
            TextColumn(f"exp {plan.index:03d}"),
            BarColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[live]}"),
            console=console,
            transient=False,
        )
        self._limit = limit_n
        self._task = self._p.add_task("", total=plan.duration_s, live="")
        self._p.start()

    def __call__(self, elapsed_s: float, total_s: float, live: dict) -> None:
        text = (
            f"{live['volumes_per_s']:5.1f} vol/s  {live['wrench_per_s']:5.0f} wrench/s  "
            f"F {live['force_n']:.3f} N (peak {live['peak_n']:.3f} / limit {self._limit:g})"
        )
        self._p.update(self._task, completed=min(elapsed_s, total_s), live=text)

    def close(self) -> None:
        self._p.stop()


def summary_table(results: Sequence[ExperimentResult], limit_n: float):
    from rich.table import Table

    t = Table(title="session summary")
    estimated = any(r.estimates for r in results)
    cols = ("exp", "file", "volumes", "wrench", *(("estimates",) if estimated else ()), "drops",
            "gaps", "peak N", "status")  # fmt: skip
    for col in cols:
        t.add_column(col, justify="right" if col not in ("file", "status") else "left")
    for r in results:
        style = (
            "red"
            if r.status.startswith("aborted")
            else ("yellow" if r.status.startswith("stopped") else None)
        )
        t.add_row(
            f"{r.index:03d}",
            r.path.name if r.path else "-",
            str(r.volumes),
            str(r.wrenches),
            *((str(r.estimates),) if estimated else ()),
            str(r.drops),
            str(r.gaps),
            f"{r.peak_n:.3f}",
            r.status,
            style=style,
        )
    return t


def session_id_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


class SessionIdError(ValueError):
    """A --session-id that is no plain folder name (it could write outside --out)."""

    exit_code = 2  # rig.cli: a usage error, refused before anything connects


def check_session_id(session_id: str) -> str:
    if session_id in (".", "..") or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", session_id):
        raise SessionIdError(
            f"--session-id {session_id!r}: must be a plain folder name under --out (1 to 64 "
            "letters, digits, '-', '_' or '.'; not '.' or '..')"
        )
    return session_id


# --- `rig session` --------------------------------------------------------------------------------


def load_config(opts: SessionOptions):
    """The merged, validated config (refused here, before anything connects)."""
    from rig.config import load

    overrides: dict = {}
    for section, values in (opts.overrides or {}).items():
        overrides.setdefault(section, {}).update(values)
    if opts.force_limit_n is not None:
        overrides.setdefault("safety", {})["force_limit_n"] = float(opts.force_limit_n)
    if opts.no_sensor:
        overrides.setdefault("session", {})["force_sensor"] = False
    if opts.session_id is not None:
        check_session_id(opts.session_id)
    cfg = load(opts.config_path, overrides or None)
    if not cfg["session"]["force_sensor"] and opts.estimate is None:
        from rig.config import ConfigError

        raise ConfigError(
            "session.force_sensor",
            False,
            "a session without a force sensor needs its estimator: rig session --estimate ckpt.pt",
        )
    if opts.estimate is not None and not Path(opts.estimate).is_file():
        raise ValueError(f"--estimate {str(opts.estimate)!r}: no such checkpoint file")
    return cfg


def make_plans(cfg: Any, opts: SessionOptions) -> list[ExperimentPlan]:
    hx = cfg["hexapod"]
    seed = opts.seed if opts.seed is not None else int(time.time())
    plans = plan_experiments(
        cfg["session"],
        opts.experiments,
        opts.trajectory,
        opts.duration_s,
        seed,
        hx["max_velocity"],
        hx["max_acceleration"],
        hx["command_rate_hz"],
    )
    s = cfg["session"]
    if opts.mock and s["mock_last_to_max_depth"] and len(plans) >= 2:
        plans[-1] = to_max_depth(plans[-1], s, hx)
    return plans


def to_max_depth(plan: ExperimentPlan, session: Any, hexapod: Any) -> ExperimentPlan:
    """The plan driven to the deepest point of the range (session.depth_max_mm), fastest sine."""
    import dataclasses

    depth = float(session["depth_max_mm"])
    if plan.kind == "sine":
        amp = depth / 2
        f_cap = 0.9 * hexapod["max_velocity"] / (2 * math.pi * amp)
        f = min(float(session["sine_freq_max_hz"]), f_cap)
        return dataclasses.replace(
            plan, depth_mm=depth, amplitude_mm=amp, offset_mm=amp, frequency_hz=f
        )
    return dataclasses.replace(plan, depth_mm=depth)


def run_session(opts: SessionOptions) -> int:
    from rich.console import Console

    from rig.config import ConfigError

    console = Console(stderr=False, highlight=False, soft_wrap=True)
    try:
        cfg = load_config(opts)
        plans = make_plans(cfg, opts)
    except (ConfigError, ValueError) as e:
        console.print(f"rig session: refused before any motion: {e}", markup=False)
        return 2
    if opts.mock and cfg["session"]["mock_last_to_max_depth"] and len(plans) >= 2:
        console.print(
            f"mock rig: the last experiment goes to session.depth_max_mm = "
            f"{plans[-1].depth_mm:g} mm, past the {cfg['safety']['force_limit_n']:g} N force "
            "limit of the mock phantom, to show the threshold stop"
        )
    session_id = opts.session_id or session_id_now()
    out_dir = Path(opts.out) / session_id
    mock: MockChild | None = None
    estimator: EstimatorChild | None = None
    publisher = None
    display = None
    results: list[ExperimentResult] = []
    failure: str | None = None
    interrupted = False
    try:
        if opts.mock:
            if opts.truth is not None:
                Path(opts.truth).parent.mkdir(parents=True, exist_ok=True)
            mock = MockChild(opts.config_path, opts.truth, opts.mock_args)
            ready = mock.start()
            from mocks.rig import config_overrides

            cfg = cfg.replace(**config_overrides(ready))
            console.print(f"mock rig: {json.dumps(ready)}", markup=False, highlight=False)
        from rig import bus

        try:
            publisher = bus.Publisher.from_config(cfg["bus"])
            console.print(f"bus: publishing volume, wrench, pose, event on {publisher.endpoint}")
        except bus.BusError as e:
            if opts.estimate is not None:  # the estimator lives on the volume stream
                raise SessionError(f"bus: cannot publish volumes for the estimator: {e}") from e
            console.print(f"bus: not publishing ({e})", markup=False)
        if opts.estimate is not None:
            estimator = EstimatorChild(
                Path(opts.estimate),
                publisher.endpoint,
                cfg["bus"]["estimate_endpoint"],
                opts.config_path,
                opts.estimate_device,
            )
            console.print(f"estimator: starting rig serve --checkpoint {opts.estimate}")
            ep = estimator.start(cfg["session"]["estimate_wait_s"])
            cfg = cfg.replace(bus={"estimate_endpoint": ep})
            console.print(f"estimator: publishing estimate on {ep}", markup=False)
        if opts.display and publisher is not None:
            from rig.display import DisplayServer

            d, sf = cfg["display"], cfg["safety"]
            display = DisplayServer(
                bus=publisher.endpoint,
                estimates=cfg["bus"]["estimate_endpoint"],
                host=d["host"],
                port=d["port"],
                force_limit=sf["force_limit_n"],
                estimate_limit=sf["estimate_limit_n"],
                predict_limit=sf["predict_limit_n"],
                window_s=d["window_s"],
                oct_rate_hz=cfg["oct"]["rate_hz"],
            )
            try:
                console.print(f"display: {display.start()}")
            except Exception as e:  # a viewer must never keep the session from running
                console.print(f"display: not started ({e})", markup=False)
                display = None
        clear_as = opts.clear_stops_as
        if opts.mock and clear_as is None and not sys.stdin.isatty():
            clear_as = "mock operator"
            console.print(
                "mock rig: a simulated operator clears each stop, so every experiment runs "
                "(on a real rig the latch waits for you)"
            )
        session = Session(
            cfg,
            plans,
            out_dir,
            session_id,
            console=console,
            quiet=opts.quiet,
            publisher=publisher,
            clear_stops_as=clear_as,
            listen_bus=True,
            require_estimates=bool(cfg["safety"]["estimate_stop"] or opts.estimate is not None),
            estimator_info={"checkpoint": str(opts.estimate)} if opts.estimate else None,
        )
        limit = cfg["safety"]["force_limit_n"]

        def progress(plan: ExperimentPlan):
            return None if opts.quiet else _Progress(console, plan, limit)

        try:
            results = session.run(progress)
        except Exception as e:  # the session already closed its files with the reason
            results = session.results
            failure = session.failure or f"{type(e).__name__}: {e}"
        failure = failure or session.failure
        interrupted = session.interrupted
    except KeyboardInterrupt:
        interrupted = True
    except SessionError as e:
        failure = str(e)
    finally:
        if display is not None:
            with contextlib.suppress(Exception):
                display.close()
        if estimator is not None:
            estimator.close()
        if publisher is not None:
            publisher.close()
        if mock is not None:
            mock.close()
    if results:
        console.print(summary_table(results, cfg["safety"]["force_limit_n"]))
    _report_limit(console, results, cfg["safety"]["force_limit_n"], cfg["session"]["force_sensor"])
    files = [r.path for r in results if r.path is not None]
    if files:
        console.print(f"experiment files: {out_dir}/ ({', '.join(p.name for p in files)})")
    if opts.truth is not None and opts.mock:
        console.print(f"truth file: {opts.truth}")
    if opts.plot and files:
        from rig.commands.plot import plot_experiment

        png = files[0].with_suffix(".png")
        plot_experiment(files[0], png)
        console.print(f"plot: {png}")
    if failure:
        console.print(f"[bold red]session aborted[/]: {failure}")
        return 1
    if interrupted:
        console.print("[bold red]session interrupted by the operator[/]: hexapod stopped")
        return 130
    return 0


def _report_limit(
    console: Any, results: Sequence[ExperimentResult], limit: float, sensor: bool = True
) -> None:
    for r in results:
        if r.trip is not None and r.trip.cause in safety.ESTIMATE_CAUSES:
            console.print(
                f"estimate-based stop in experiment {r.index:03d}: {r.trip.cause}: "
                f"{r.trip.detail}; #24 sent, trajectory aborted, event and status recorded",
                markup=False,
            )
    stops = [r for r in results if r.status == f"stopped: {safety.FORCE_LIMIT}"]
    if not sensor:
        console.print("no force sensor: the session was protected by the estimator alone")
    elif stops:
        for r in stops:
            detail = r.trip.detail if r.trip else ""
            console.print(
                f"force-limit stop in experiment {r.index:03d}: {detail}; #24 sent, "
                "trajectory aborted, event and status recorded",
                markup=False,
            )
    elif results:
        peak = max(r.peak_n for r in results)
        console.print(f"the force limit ({limit:g} N) was not reached (peak {peak:.3f} N)")
