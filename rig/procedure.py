"""The experiment procedure: reference, approach, tare, contact search, one experiment, retract.

    proc = Procedure(cfg, devices, safety, fanout, out_dir, session_id)
    proc.prepare()                                    # reference, servo, the expected surface
    result = proc.run_experiment(plan, progress)      # one recorded experiment, to its file
    go_on = proc.after(decide)                        # retract, or the operator's call on a trip

`decide(trip) -> operator name | None` is the operator: None leaves the latch set (the session
ends, the hexapod stays where it stopped); a name clears it, and the tip backs out. The terminal
prompt (rig.console.terminal_operator) is one such callable, the mock operator another.

Statuses: "complete", "stopped: <cause>" (a trip; a stall that does not end within a second is a
lost device: "aborted: ... lost"), "aborted: <reason>" (a device failure, a write error). A
failure that ends the session is kept in `failure`, Ctrl-C in `interrupted`.
"""

from __future__ import annotations

import datetime as _dt
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.hexapod.client import GcsError, HexapodConnectionLost
from recorder.recorder import Recorder
from recorder.writer import ExperimentWriter, check_free_space, expected_bytes
from rig import contact, safety
from rig import trajectory as tr
from rig.config import Config
from rig.devices import DeviceLost, RigDevices, SessionError
from rig.fanout import StreamFanout
from rig.geometry import ToolGeometry, surface_normal
from rig.guards import DepthGuard, IndentationCheck
from rig.motion import MotionTimeout, lease_mm, leased_move
from rig.plan import ExperimentPlan
from rig.protection import SafetyPath
from rig.signal_stop import deferred, raise_pending

Decide = Callable[[safety.Trip], "str | None"]
Progress = Callable[[float, float, dict], Any]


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


class Tripped(Exception):
    """The latch was set while the procedure was preparing a move."""


class DepthRefused(Tripped):
    """A MOV target past the surface window (rig.guards.DepthGuard): refused, latch set."""


def _devices_summary(devices: dict) -> str:
    """The `devices` event: each device's non-zero counters, as far as an event's 480 bytes
    hold them; all of them are in the file's `counters` attribute, under "devices"."""
    parts = []
    for name, c in devices.items():
        nonzero = {k: v for k, v in c.items() if v} if isinstance(c, dict) else c
        parts.append(f"{name} {json.dumps(nonzero, default=str)}")
    return "all in the counters attribute, 'devices'; non-zero: " + "; ".join(parts)


def experiment_bytes(cfg: Config, duration_s: float, has_sensor: bool) -> int:
    """About what one experiment's file takes (recorder.diskspace.expected_bytes)."""
    return expected_bytes(
        duration_s, tuple(cfg["oct"]["shape"]), cfg["oct"]["rate_hz"],
        cfg["ftsensor"]["rate_hz"] if has_sensor else 0.0, cfg["hexapod"]["pose_rate_hz"],
    )  # fmt: skip


def disk_plan(cfg: Config, plans: list[ExperimentPlan], has_sensor: bool) -> str:
    """What the session will write, said before it starts: the total and the data rate."""
    rate = (experiment_bytes(cfg, 100.0, has_sensor) - experiment_bytes(cfg, 0.0, has_sensor)) / 100
    total = sum(rate * (p.duration_s + 2.0) for p in plans)  # (2 s: the stop and the drain)
    compression = cfg["recorder"]["compression"]
    return (f"disk: about {total / 1e6:,.0f} MB for {len(plans)} experiment(s), "
            f"{rate / 1e6:.1f} MB/s while recording (recorder.compression = "
            f"{compression!r})")  # fmt: skip


def check_space(cfg: Config, out_dir: Path, plan: ExperimentPlan, has_sensor: bool) -> None:
    """SessionError (naming the folder, free and needed bytes) when the experiment's file would
    not fit in out_dir."""
    need = experiment_bytes(cfg, plan.duration_s, has_sensor)
    try:
        check_free_space(out_dir, need, f"experiment {plan.index} ({plan.duration_s:g} s)")
    except OSError as e:
        raise SessionError(str(e)) from None


def describe(plan: ExperimentPlan) -> str:
    o = ", ".join(f"{x:+.1f}" for x in plan.orientation_deg)
    r = ", ".join(f"{x:+.2f}" for x in plan.roi_offset_mm)
    if plan.kind == "sine":
        m = f"sine to {plan.depth_mm:.2f} mm at {plan.frequency_hz:.2f} Hz"
    else:
        m = f"spline to {plan.depth_mm:.2f} mm, knots every {plan.knot_s:g} s"
    return f"{m}, {plan.duration_s:g} s; tool UVW ({o}) deg; ROI offset ({r}) mm"


class Procedure:
    """The paper's protocol on one rig, step by step; every step checks the latch first."""

    def __init__(
        self,
        cfg: Config,
        devices: RigDevices,
        safety_path: SafetyPath,
        fanout: StreamFanout,
        out_dir: Path,
        session_id: str,
        *,
        software_version: str = "0",
        estimator_info: dict | None = None,
        say: Callable[[str], Any] | None = None,
        on_experiment_start: Callable[[ExperimentPlan], Any] | None = None,
    ):
        self.cfg = cfg
        self.devices = devices
        self.hexapod = devices.hexapod
        self.safety = safety_path
        self.latch = safety_path.latch
        self.fanout = fanout
        self.out_dir = Path(out_dir)
        self.session_id = session_id
        self.software_version = software_version
        self.estimator_info = estimator_info if estimator_info is not None else {}
        self.say = say or (lambda text: None)
        self.on_experiment_start = on_experiment_start
        self.prepared = False  # prepare() has referenced and set up the hexapod
        self.has_sensor = devices.sensor is not None
        self.geometry = ToolGeometry(cfg["tool"])
        self.reference_tip: np.ndarray | None = None
        self.normal = surface_normal(cfg["session"]["surface_tilt_deg"])
        self.calibration: dict = {}  # rig.calibrate's results in force (file attributes)
        self.failure: str | None = None  # the device failure that ended the session
        self.interrupted = False
        self._surface_found = False
        self._arm_guards()

    def _arm_guards(self) -> None:
        """The geometric and plausibility guards on every target and measured pose."""
        sf = self.cfg["safety"]
        limit = self.cfg["session"]["depth_max_mm"] + sf["surface_window_mm"]
        self.depth_guard = DepthGuard(lambda pose: self.geometry.tip(pose), limit)
        self.indentation = IndentationCheck(
            sf["implausible_depth_mm"], sf["implausible_force_n"], sf["implausible_s"]
        )
        if self.reference_tip is not None:
            self.depth_guard.set_surface(self.reference_tip, self.normal)
        if hasattr(self.hexapod, "guard"):  # the session's TappedHexapod
            self.hexapod.guard = self._guard_target
            self.hexapod.pose_check = self._check_indentation
            # asked under the write lock #24 is written under: no MOV decided before a trip
            # (the latch read clear) reaches the controller after the trip's #24
            self.hexapod.motion_gate = self._motion_allowed

    def _motion_allowed(self) -> bool:
        return not self.latch.is_set()

    def _guard_target(self, target: np.ndarray) -> None:
        detail = self.depth_guard.check(target)
        if detail is not None:
            self.latch.trip(safety.DEPTH_LIMIT, detail)
            raise DepthRefused(detail)

    def _check_indentation(self, t_ns: int, pose: np.ndarray) -> None:
        """Deep past the found surface with no force: the reading is wrong (a re-zeroed box)."""
        if not (self._surface_found and self.has_sensor) or self.latch.is_set():
            return
        tip = self.geometry.tip(pose)
        depth = float((self.reference_tip - tip) @ self.normal)  # past the surface found
        readings = self.safety.monitor.samples if self.safety.monitor is not None else 0
        detail = self.indentation.update(t_ns, depth, self.fanout.last_force_n, readings)
        if detail is not None:
            self.latch.trip(safety.IMPLAUSIBLE_FORCE, detail, t_ns)

    @property
    def lever_mm(self) -> float:
        """The tip's distance from the platform's pivot: a rotation's tip travel per radian."""
        return float(np.linalg.norm(self.geometry.tip_platform))

    def reconfigure(self, cfg: Config, calibration: dict | None = None) -> None:
        """A calibrated config (rig.calibrate.steps.run_calibrations) before prepare(): the tool
        geometry, the surface and its tilt from it, and the calibrations for the files."""
        self.cfg = cfg
        self.geometry = ToolGeometry(cfg["tool"])
        self.normal = surface_normal(cfg["session"]["surface_tilt_deg"])
        if calibration:
            self.calibration = {**self.calibration, **calibration}
        self._arm_guards()

    def publish_session_markers(self) -> None:
        """The `identity` (what each device said it is) and `limits` events: at connect, and at
        each experiment's start for whoever subscribed since (a `rig lsl` of its own)."""
        self.fanout.publish_event("identity", json.dumps(self.devices.identity(), default=str))
        s = self.cfg["safety"]
        limits = {k: s[k] for k in ("force_limit_n", "estimate_limit_n", "predict_limit_n")}
        self.fanout.publish_event("limits", json.dumps(limits))

    # ------------------------------------------------------------------ motion helpers
    def check_latch(self, what: str) -> None:
        raise_pending()  # a signal held while a file closed ends the session here
        if self.latch.is_set():
            raise Tripped(what)

    def move_and_wait(
        self, pose: Sequence[float], timeout_s: float = 60.0, speed: float | None = None
    ) -> np.ndarray:
        """To `pose`, lease by lease (rig.motion) at `speed` (default: hexapod.max_velocity,
        which the controller's VLS is then expected to be); the pose reached."""
        speed = self.cfg["hexapod"]["max_velocity"] if speed is None else speed
        self.check_latch("move")
        try:
            return leased_move(
                self.hexapod, list(map(float, pose)), lease=lease_mm(self.cfg["safety"], speed),
                lever_mm=self.lever_mm, check=lambda: self.check_latch("move"),
                timeout_s=timeout_s,
            )  # fmt: skip
        except MotionTimeout as e:
            raise SessionError(str(e)) from e

    def _full_speed_unless_tripped(self) -> None:
        if not self.latch.is_set():
            self.hexapod.set_velocity(self.cfg["hexapod"]["max_velocity"])

    # ------------------------------------------------------------------ steps
    def prepare(self, reference: bool = True) -> None:
        """Reference (unless a calibration just did), servo, full speed; the expected contact
        point and the surface's normal."""
        hx, cfg = self.hexapod, self.cfg
        self.check_latch("prepare")
        try:
            hx.servo(True)
            if reference:
                self.say("hexapod: referencing")
                hx.reference(cfg["hexapod"]["reference_timeout_s"])
            hx.set_velocity(cfg["hexapod"]["max_velocity"])
        except Exception:
            # a stop meanwhile halts the referencing (#24), which then reports unreferenced
            # axes: the stop is the cause, and it ends the first experiment as any stop does
            self.check_latch("prepare")
            raise
        self.prepared = True
        s = cfg["session"]
        start = np.zeros(6)
        start[2] = s["surface_z_mm"]
        self.reference_tip = self.geometry.tip(start)
        self.normal = surface_normal(s["surface_tilt_deg"])
        self.depth_guard.set_surface(self.reference_tip, self.normal)
        self.say(f"hexapod: moving {s['approach_height_mm']} mm above the expected surface")

    def surface_point(self, dx_mm: float, dy_mm: float) -> np.ndarray:
        """The expected surface (session.surface_z_mm, tilted by session.surface_tilt_deg)
        at a lateral offset from the reference tip position."""
        target = self.reference_tip.copy()
        target[0] += dx_mm
        target[1] += dy_mm
        n = self.normal
        target[2] -= (n[0] * dx_mm + n[1] * dy_mm) / n[2]
        return target

    def pose_above_point(self, dx_mm: float, dy_mm: float, orientation, height_mm: float):
        """The pose that puts the tip height_mm back along the needle from the expected surface
        at that lateral offset."""
        up = -self.geometry.needle_world(orientation)
        target = self.surface_point(dx_mm, dy_mm) + height_mm * up
        return self.geometry.pose_for_tip(target, orientation)

    def pose_above(self, plan: ExperimentPlan) -> np.ndarray:
        """approach_height_mm above the surface, at the plan's orientation and ROI offset."""
        dx, dy = plan.roi_offset_mm
        h = self.cfg["session"]["approach_height_mm"]
        return self.pose_above_point(dx, dy, plan.orientation_deg, h)

    def depth_scale(self, orientation) -> float:
        """Travel along the needle per mm of depth along the surface normal (>= 1)."""
        cos = float(-self.normal @ self.geometry.needle_world(orientation))
        if not cos > 0.1:
            raise SessionError(
                f"the needle at UVW {list(orientation)} deg is {np.degrees(np.arccos(cos)):.0f} "
                "deg from the surface normal (session.surface_tilt_deg): more than 84 deg"
            )
        return 1.0 / cos

    def found_surface(self, contact: np.ndarray) -> None:
        """Later approaches start just above the surface found at this contact pose."""
        tip = self.geometry.tip(contact)
        d = tip[:2] - self.reference_tip[:2]
        n = self.normal
        self.reference_tip[2] = tip[2] + (n[0] * d[0] + n[1] * d[1]) / n[2]
        self.indentation.reset()

    def tare(self, pose: Sequence[float]) -> np.ndarray | None:
        """Bias out of contact: mean raw SI wrench minus the tool gravity at this pose."""
        if not self.has_sensor:
            return None
        ft = self.cfg["ftsensor"]
        n = int(ft["bias_samples"])
        raw = self.fanout.collect_raw(n, max(2.0, 3 * n / ft["rate_hz"]))
        if raw is None:
            raise DeviceLost(f"force sensor: fewer than {n} records for the tare")
        chain = self.safety.chain
        bias = chain.set_tare(raw, tuple(pose[3:6]))
        chain.set_pose(pose)
        return bias

    def find_contact(
        self, above: np.ndarray, orientation: Sequence[float], threshold_n: float | None = None
    ) -> np.ndarray:
        """Slow approach along the needle until the tip force passes the contact threshold
        (session.contact_threshold_n, or `threshold_n`): rig.contact.find_contact."""
        return contact.find_contact(self, above, orientation, threshold_n)

    def search_travel(self, above: np.ndarray, direction: np.ndarray) -> tuple[float, str]:
        return contact.search_travel(self, above, direction)

    def trajectory(self, plan: ExperimentPlan, start: np.ndarray) -> tr.Trajectory:
        """The plan's motion from the contact pose, validated against the hexapod's limits."""
        cfg = self.cfg
        rate = cfg["hexapod"]["command_rate_hz"]
        axis = self.geometry.needle_world(plan.orientation_deg)
        k = self.depth_scale(plan.orientation_deg)  # the plan's depths are along the normal
        if plan.kind == "sine":
            traj = tr.sine(
                start, axis, amplitude_mm=k * plan.amplitude_mm, freq_hz=plan.frequency_hz,
                duration_s=plan.duration_s, rate_hz=rate, offset_mm=k * plan.offset_mm,
                phase_rad=plan.phase_rad,
            )  # fmt: skip
        else:
            traj = tr.spline(
                start, axis, d0_mm=0.0, dmax_mm=k * plan.depth_mm, knot_s=plan.knot_s,
                duration_s=plan.duration_s, rate_hz=rate, seed=plan.spline_seed,
            )  # fmt: skip
        lo, hi = self.hexapod.limits()
        tr.validate(traj, tr.Limits.from_config(cfg["hexapod"]).intersect(lo, hi))
        return traj

    def check_space(self, plan: ExperimentPlan) -> None:
        """Refuse an experiment whose file would not fit on the disk (before it moves)."""
        try:
            check_space(self.cfg, self.out_dir, plan, self.has_sensor)
        except SessionError as e:
            self.failure = str(e)
            raise

    # ------------------------------------------------------------------ one experiment
    def _open_recorder(self, plan: ExperimentPlan, path: Path, meta: dict) -> Recorder:
        cfg, r = self.cfg, self.cfg["recorder"]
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
            calibration_json=self.calibration or None,
        )
        return Recorder(
            writer,
            wrench_period_ns=1e9 / cfg["ftsensor"]["rate_hz"],
            queue_size=r["queue_size"],
            on_error=lambda e: self.latch.trip("write error", str(e)),  # a full disk stops motion
        )

    def run_experiment(self, plan: ExperimentPlan, progress: Progress | None = None):
        """Approach, tare, find contact, record the trajectory; the result has the status."""
        cfg = self.cfg
        self.check_space(plan)
        self.fanout.experiment = plan.index  # the volumes say so from the approach on
        above = self.pose_above(plan)
        self.hexapod.set_velocity(cfg["hexapod"]["max_velocity"])
        self.move_and_wait(above)
        self.tare(above)
        contact = self.find_contact(above, plan.orientation_deg)
        if not self._surface_found:  # later approaches start just above the real surface
            self.found_surface(contact)
            self._surface_found = True
        traj = self.trajectory(plan, contact)
        path = self.out_dir / f"exp-{plan.index:03d}.h5"
        meta = {
            "plan": plan.to_dict(),
            "contact_pose": contact.tolist(),
            "contact": "force threshold" if self.has_sensor else "configured surface (no sensor)",
            # the plan's depths are along the surface normal: travel along the needle is x this
            "depth_scale": self.depth_scale(plan.orientation_deg),
            **json.loads(traj.to_json()),
        }
        rec = self._open_recorder(plan, path, meta)
        rec.start()
        if self.safety.monitor is not None:
            self.safety.monitor.reset_peak()
        self.fanout.recorder = rec
        result = ExperimentResult(plan.index, path, "recording", plan=plan)
        rec.put_event(time.monotonic_ns(), "start", f"experiment {plan.index}: {plan.kind}")
        self.fanout.publish_event("start", f"experiment {plan.index} -> {path}")
        self.publish_session_markers()  # again: a bridge started after the session gets them
        if self.on_experiment_start is not None:
            self.on_experiment_start(plan)
        # VLS just above the trajectory's own peak speed: the controller then follows the
        # streamed targets smoothly instead of dashing to each one and waiting
        speed = np.abs(np.diff(traj.poses, axis=0)).max(initial=0.0) * traj.rate_hz
        self.hexapod.set_velocity(
            float(min(cfg["hexapod"]["max_velocity"], max(0.1, 1.25 * speed)))
        )
        executor = tr.Executor(
            self.hexapod, traj, cfg["hexapod"]["command_rate_hz"], cfg["hexapod"]["pose_rate_hz"],
            stop=self.latch, approach=False,
        )  # fmt: skip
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
        except KeyboardInterrupt as e:  # a signal: its watcher has sent the stop already
            self.interrupted = True
            self.latch.trip(*safety.signal_trip(getattr(e, "name", "SIGINT")))
            worker.join(5.0)
        trace = box.get("trace")
        result.duration_s = time.monotonic() - t0
        status = "complete"
        if (
            trace is not None
            and trace.error is not None
            and not isinstance(trace.error, DepthRefused)
        ):  # (a refused target has tripped the latch: a stop, below)
            status = self.device_failure(trace.error)
        elif self.latch.is_set():
            self._stop_again()  # a MOV may have raced the trip
            self.safety.settle()
            status = self.stopped_status()
        if rec.write_error is not None:  # the disk failed; the recorder's trip stopped the motion
            status = f"aborted: write error: {rec.write_error}"
        self.finish(result, status)
        if rec.write_error is not None:  # (also when it failed only while closing)
            result.status = rec.writer.status
            self.failure = f"write error on {path}: motion stopped; {rec.writer.outcome}"
        return result

    def _stop_again(self) -> None:
        try:
            self.hexapod.stop_now()
        except Exception as e:  # the trip's own #24 went out (or its failure is in the latch)
            self.devices.failures.append(f"hexapod repeated #24: {type(e).__name__}: {e}")
            self.say(f"hexapod: the repeated #24 after the stop failed ({e})")

    def device_failure(self, error: BaseException) -> str:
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

    def stopped_status(self, lost_after_s: float = 1.0) -> str:
        """The status for the trip that is set; a stall that does not end within `lost_after_s`
        is a lost device."""
        trip = self.latch.tripped
        if trip is None:
            return "complete"
        if trip.cause in (safety.STALE_WRENCH, safety.STALE_VOLUME):
            wrench = trip.cause == safety.STALE_WRENCH
            rate = self.fanout.wrench_rate if wrench else self.fanout.volume_rate
            before = rate.count
            time.sleep(lost_after_s)
            if rate.count == before:
                dev = "force sensor" if wrench else "OCT"
                reason = f"{dev} lost ({trip.detail}, nothing for {lost_after_s:g} s after)"
                self.failure = reason
                return f"aborted: {reason}"
        return f"stopped: {trip.cause}"

    def live(self) -> dict[str, float]:
        return self.fanout.live(self.safety.peak_n)

    def finish(self, result: ExperimentResult, status: str) -> None:
        """Close the open experiment's file with `status`; the result gets its counts."""
        rec, self.fanout.recorder = self.fanout.recorder, None
        result.status = status
        result.trip = self.latch.tripped
        result.peak_n = self.safety.peak_n
        if rec is None:
            return
        with deferred():  # a signal never cuts the file's closing short
            devices = self.devices.counters()
            rec.put_event(time.monotonic_ns(), "devices", _devices_summary(devices))
            counters = rec.close(status, devices=devices)
        result.counters = counters
        result.volumes = int(counters["volume"]["written"])
        result.wrenches = int(counters["wrench"]["written"])
        result.poses = int(counters["pose"]["written"])
        result.estimates = int(counters.get("estimate", {}).get("written", 0))
        result.drops = sum(int(counters[s]["dropped"]) for s in ("volume", "wrench", "pose"))
        result.gaps = sum(int(counters[s]["gaps"]) for s in ("volume", "wrench"))

    @property
    def recording(self) -> bool:
        return self.fanout.recorder is not None

    # ------------------------------------------------------------------ after an experiment
    def retract(self) -> None:
        """Back out along the needle (only when the latch is clear, and only once prepare() has
        referenced: a stop before that moved nothing, and an unreferenced hexapod refuses MOV)."""
        if self.latch.is_set() or not self.prepared:
            return
        self.hexapod.set_velocity(self.cfg["hexapod"]["max_velocity"])
        self.say(f"hexapod: retracting {self.cfg['session']['retract_mm']:g} mm along the needle")
        pos = np.asarray(tuple(self.hexapod.position()), float)
        up = -self.geometry.needle_world(pos[3:])
        pos[:3] += self.cfg["session"]["retract_mm"] * up
        with self.safety.estimate_limits_resting():
            self.move_and_wait(pos)

    def handle_trip(self, decide: Decide) -> bool:
        """After a stop: True to go on (the operator cleared the latch), False to end."""
        trip = self.latch.tripped
        self.say(f"[bold red]STOP[/]: {trip.cause}: {trip.detail}")
        if self.failure or self.interrupted:
            return False
        operator = decide(trip)
        if operator is None:
            self.say("The stop latch stays set: the hexapod stays where it stopped.")
            return False
        with self.safety.estimate_limits_resting():
            self.latch.clear(operator)
            self.say(f"latch cleared by {operator}; retracting")
            # the clear acknowledges the controller's error 10 of our own #24s (trip and repeat):
            # read it here, so no later command of the retraction reports it as a new fault
            code = self.hexapod.error()
            if code not in (0, 10):
                raise SessionError(f"hexapod: error {code} pending after the stop; not retracting")
            self.retract()
        return True

    def after(self, decide: Decide) -> bool:
        """After an experiment: retract (latch clear) or ask `decide` (latch set). A trip while
        backing out (a dead estimator's stream stays stale) leaves the latch set and ends the
        session stopped, not aborted. True to go on with the next experiment."""
        raise_pending()
        try:
            if self.latch.is_set():
                return self.handle_trip(decide)
            self.retract()
            return True
        except Tripped:
            trip = self.latch.tripped
            self.say(f"[bold red]STOP[/] while retracting: {trip.cause}: {trip.detail}; "
                     "the latch stays set")  # fmt: skip
            return False
