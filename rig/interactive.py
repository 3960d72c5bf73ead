"""The rig opened as a session opens it, for interactive use: Bluesky and `rig jog`.

`RigRuntime(cfg).open()` composes the same parts as `rig.session.Session.connect()` (devices,
safety path, fan-out, procedure), then references the hexapod when it is not referenced and tares
the sensor out of contact. Its calls block (plain threads): the ophyd-async devices
(rig.bluesky.devices) call it through `asyncio.to_thread`, so nothing here runs on the
RunEngine's loop, and `rig jog` (rig.jog) calls it from its key loop. It adds no stop path: the
latch of `rig.protection.SafetyPath` is the only one, tripped by its own monitors.
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import rig
from drivers.oct import Volume
from rig import safety
from rig.config import Config
from rig.console import named_operator, never_clear
from rig.devices import RigDevices, SessionError
from rig.fanout import StreamFanout
from rig.plan import ExperimentPlan, plan_experiments
from rig.procedure import ExperimentResult, Procedure, Tripped
from rig.protection import SafetyPath

RING = 4096  # wrench records kept for readings (8 s at 500 Hz)


class LatchTripped(RuntimeError):
    """A move refused or ended because the stop latch is set; names the trip."""

    def __init__(self, what: str, trip: safety.Trip | None):
        self.trip = trip
        why = f"{trip.cause}: {trip.detail}" if trip is not None else "set"
        super().__init__(
            f"{what}: the stop latch is tripped ({why}); clear it with rig.clear_latch(operator)"
        )


class WrenchRing:
    """The latest tip-frame wrenches; written by the force receive thread (one row, one counter
    increment, no lock), read by the readings."""

    def __init__(self, size: int = RING):
        self.size = size
        self.t_ns = np.zeros(size, np.int64)
        self.t_recv_ns = np.zeros(size, np.int64)
        self.ft_sequence = np.zeros(size, np.int64)
        self.tip = np.zeros((size, 3))
        self.count = 0

    def put(self, sample: Any, tip: np.ndarray) -> None:
        i = self.count % self.size
        self.t_ns[i] = sample.t_ns
        self.t_recv_ns[i] = sample.t_recv_ns
        self.ft_sequence[i] = sample.ft_sequence
        self.tip[i] = tip
        self.count += 1

    def since(self, t_recv_ns: int, n: int) -> dict[str, Any] | None:
        """The mean of the latest n records, when all n arrived at or after t_recv_ns."""
        end = self.count
        if end < n:
            return None
        idx = np.arange(end - n, end) % self.size
        if int(self.t_recv_ns[idx].min()) < t_recv_ns:
            return None
        tip = self.tip[idx].mean(axis=0)
        return {
            "tip": tip,
            "magnitude": float(np.linalg.norm(tip)),
            "t_ns": int(np.round(self.t_ns[idx].astype(np.float64).mean())),
            "ft_sequence": int(self.ft_sequence[idx[-1]]),
        }


class RigRuntime:
    """The opened rig for the Bluesky devices: devices, safety path, fan-out, procedure."""

    def __init__(
        self,
        cfg: Config,
        *,
        out_dir: str | Path = "runs",
        session_id: str | None = None,
        velocity: float | None = None,
        log: Callable[[str], Any] | None = None,
    ):
        self.cfg = cfg
        self.session_id = session_id or _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
        self.out_dir = Path(out_dir) / self.session_id
        self.velocity = float(cfg["hexapod"]["max_velocity"] if velocity is None else velocity)
        self.log = log or (lambda text: None)
        self.devices: RigDevices | None = None
        self.safety: SafetyPath | None = None
        self.fanout = StreamFanout(None)
        self.procedure: Procedure | None = None
        self.wrenches = WrenchRing()
        self.volume: Volume | None = None
        self.experiments = 0  # the next experiment's index
        self.listeners: list[Callable[[], Any]] = []  # latch changes (tripped, cleared)
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ the receive threads
    def _on_wrench(self, sample: Any, w: np.ndarray, tip: np.ndarray, f: float) -> None:
        """The safety path's downstream: after the force check, as the session's fan-out."""
        self.wrenches.put(sample, tip)
        self.fanout.on_wrench(sample, w, tip, f)

    def _on_volume(self, vol: Volume) -> None:
        self.volume = vol

    def _on_trip(self, trip: safety.Trip) -> None:
        self.fanout.on_trip(trip)
        self._notify()

    def _on_clear(self, operator: str, trip: safety.Trip) -> None:
        self.fanout.on_clear(operator, trip)
        self._notify()

    def _notify(self) -> None:
        for fn in list(self.listeners):
            try:
                fn()
            except Exception as e:  # a reading's update must never undo or delay a stop
                self.fanout.failures.append(f"latch listener: {type(e).__name__}: {e}")

    # ------------------------------------------------------------------ open and close
    @property
    def is_open(self) -> bool:
        return self.procedure is not None

    @property
    def latch(self) -> safety.StopLatch:
        return self.require().latch

    def require(self) -> SafetyPath:
        if self.safety is None or self.procedure is None:
            raise SessionError("the rig is not connected: connect it first (init_devices)")
        return self.safety

    def open(self, stream_timeout_s: float = 5.0) -> None:
        """Connect as a session does, reference when needed, tare out of contact."""
        with self._lock:
            if self.is_open:
                return
            cfg, fan = self.cfg, self.fanout
            self.devices = devices = RigDevices.open(cfg, force_sensor=True, log=self.log)
            try:
                self.safety = SafetyPath.assemble(
                    cfg, devices, on_trip=self._on_trip, on_clear=self._on_clear,
                    downstream=self._on_wrench, on_estimate=fan.on_estimate, log=self.log,
                )  # fmt: skip
                fan.attach(devices)
                devices.oct.add_listener(self._on_volume)
                proc = Procedure(
                    cfg, devices, self.safety, fan, self.out_dir, self.session_id,
                    software_version=getattr(rig, "__version__", "0"), say=self.log,
                )  # fmt: skip
                devices.start()
                self.fanout.wait_streams(stream_timeout_s)
                self.safety.arm()
                self._reference(proc)
                self.procedure = proc
                self.tare_here()
            except BaseException:
                self.procedure = None
                self._close_parts()
                raise

    def _reference(self, proc: Procedure) -> None:
        """Servo on; FRF only when some axis is not referenced (the session references always,
        but a connected Bluesky device may find its hexapod referenced, tip in the phantom)."""
        hx, cfg = self.devices.hexapod, self.cfg
        hx.servo(True)
        done = hx.driver.referenced()
        if not all(done.values()):
            self.log("hexapod: referencing")
            hx.reference(cfg["hexapod"]["reference_timeout_s"])
        hx.set_velocity(self.velocity)
        # the expected contact point, untilted (what Procedure.prepare sets after referencing)
        start = np.zeros(6)
        start[2] = cfg["session"]["surface_z_mm"]
        proc.reference_tip = proc.geometry.tip(start)
        proc.prepared = True  # referenced: a retraction may move it

    def height_above_surface(self, pose: np.ndarray) -> float:
        """How far the tip is above the expected surface, along the needle (mm)."""
        proc = self.procedure
        up = -proc.geometry.needle_world(pose[3:])
        return float(np.dot(proc.geometry.tip(pose) - proc.reference_tip, up))

    def tare_here(self) -> np.ndarray:
        """Tare at the present pose, refused unless the tip is approach_height_mm above the
        expected surface (a tare in contact would hide the contact force from the limit)."""
        s = self.cfg["session"]
        pose = np.asarray(tuple(self.devices.hexapod.position()), float)
        h = self.height_above_surface(pose)
        if h < s["approach_height_mm"]:
            raise SessionError(
                f"tare refused: the tip is {h:.3f} mm above the expected surface "
                f"(session.surface_z_mm = {s['surface_z_mm']:g} mm), less than "
                f"session.approach_height_mm = {s['approach_height_mm']:g} mm: it may be in "
                "contact; move it out first"
            )
        return self.procedure.tare(pose)

    def close(self) -> None:
        """Close the safety path and the devices (never raises; failures are counted)."""
        with self._lock:
            self.procedure = None
            self._close_parts()

    def _close_parts(self) -> None:
        if self.safety is not None:
            self.safety.close()
        if self.devices is not None:
            self.devices.close()

    @property
    def failures(self) -> list[str]:
        out = list(self.fanout.failures)
        if self.devices is not None:
            out += self.devices.failures
        return out

    # ------------------------------------------------------------------ motion (blocking)
    def check_latch(self, what: str) -> None:
        latch = self.latch
        if latch.is_set():
            raise LatchTripped(what, latch.tripped)

    def stop_again(self) -> None:
        """#24 once more after a trip, in case a MOV raced it (as the session does after its
        executor); a failure is counted, the trip's own #24 went out or is in the latch."""
        try:
            self.devices.hexapod.stop_now()
        except Exception as e:
            self.devices.failures.append(f"hexapod repeated #24: {type(e).__name__}: {e}")
            self.log(f"hexapod: the repeated #24 after the stop failed ({e})")

    def after_move(self, old_uvw: np.ndarray, new_uvw: np.ndarray) -> None:
        """Tool gravity follows the orientation (as each experiment's tare pose does)."""
        if not np.allclose(old_uvw, new_uvw):
            self.safety.chain.set_pose(new_uvw)

    def clear_latch(self, operator: str, retract: bool = True) -> safety.Trip | None:
        """The operator's release (named): the clear is an event, the controller's error 10 of
        the stop is read, and with `retract` the tip backs out retract_mm along the needle."""
        latch = self.latch
        trip = latch.tripped
        if trip is None:
            return None
        if not retract:
            latch.clear(operator)
            code = self.devices.hexapod.error()
            if code not in (0, 10):
                raise SessionError(f"hexapod: error {code} pending after the stop")
            return trip
        proc = self.procedure
        proc.failure = None  # a stop of a Bluesky move is not a failure of a session
        if not proc.handle_trip(named_operator(operator)):
            raise SessionError(f"latch not cleared ({trip.cause})")
        self.devices.hexapod.set_velocity(self.velocity)
        return trip

    # ------------------------------------------------------------------ one experiment
    def draw_plan(
        self, trajectory: str, duration_s: float, seed: int | None = None
    ) -> ExperimentPlan:
        """The next experiment's parameters, drawn as a session draws them (rig.plan)."""
        hx = self.cfg["hexapod"]
        seed = int(time.time()) if seed is None else int(seed)
        plan = plan_experiments(
            self.cfg["session"], 1, trajectory, duration_s, seed, hx["max_velocity"],
            hx["max_acceleration"], hx["command_rate_hz"],
        )[0]  # fmt: skip
        return _with_index(plan, self.experiments)

    def run_experiment(self, plan: ExperimentPlan) -> ExperimentResult:
        """One experiment of the session procedure, to out_dir/exp-NNN.h5; then the retraction
        (latch clear) or nothing (latch set: the hexapod stays where it stopped)."""
        self.require()
        proc = self.procedure
        self.check_latch(f"experiment {plan.index}")
        self.experiments = max(self.experiments, plan.index + 1)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        proc.out_dir = self.out_dir
        try:
            result = proc.run_experiment(plan)
        except Tripped:
            result = ExperimentResult(plan.index, None, proc.stopped_status(), plan=plan)
            proc.finish(result, result.status)
        except BaseException as e:
            cause = safety.OPERATOR if isinstance(e, KeyboardInterrupt) else "session error"
            self.latch.trip(cause, f"{type(e).__name__}: {e}")
            if proc.recording:
                path = getattr(getattr(self.fanout.recorder, "writer", None), "path", None)
                result = ExperimentResult(plan.index, path, "")
                proc.finish(result, f"aborted: {type(e).__name__}: {e}")
            raise
        proc.after(never_clear)
        if not self.latch.is_set():
            self.devices.hexapod.set_velocity(self.velocity)
        return result


def _with_index(plan: ExperimentPlan, index: int) -> ExperimentPlan:
    import dataclasses

    return dataclasses.replace(plan, index=int(index))
