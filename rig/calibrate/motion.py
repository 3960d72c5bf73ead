"""The motion and the measurements every calibration shares, on the session's own safety path.

    with CalibrationRig.open(cfg, log) as rig:          # devices, safety path, streams, armed
        rig.move(pose)                                   # workspace-checked, latch-checked
        w = rig.average(0.5)                             # mean raw wrench over 0.5 s
    CalibrationRig(cfg, devices, safety, fanout, log)    # on a session's open parts

A calibration moves the hexapod only through `rig.procedure.Procedure` (reference, the expected
surface, the contact search, retract) and `move()`, which first validates the pose against the
workspace (`[hexapod] workspace_min/max` intersected with the controller's TMN?/TMX?) exactly as
a trajectory is validated, and checks the latch, so a trip during a calibration stops it as it
stops a session.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig import trajectory as tr
from rig.config import Config
from rig.devices import DeviceLost, RigDevices, SessionError
from rig.fanout import StreamFanout
from rig.procedure import Procedure
from rig.protection import SafetyPath

Log = Callable[[str], Any]


class CalibrationError(SessionError):
    """A calibration that cannot give a trustworthy result (it says why): exit status 1."""

    exit_code = 1


@dataclass
class Averaged:
    """The mean of the raw SI wrenches (sensor frame) over a window, and their spread."""

    mean: np.ndarray  # (6,)
    std: np.ndarray  # (6,) per-sample standard deviation
    n: int
    t_ns: int  # the window's middle, host clock
    pose: np.ndarray  # the measured pose (6,)


class CalibrationRig:
    """One rig's devices, safety path and stream fan-out, for a calibration's moves."""

    def __init__(
        self,
        cfg: Config,
        devices: RigDevices,
        safety: SafetyPath,
        fanout: StreamFanout,
        log: Log | None = None,
    ):
        self.cfg = cfg
        self.devices = devices
        self.hexapod = devices.hexapod
        self.safety = safety
        self.fanout = fanout
        self.log = log or (lambda text: None)
        self._tmp = tempfile.TemporaryDirectory(prefix="rig-calibrate-")
        self.procedure = self.new_procedure(cfg)
        lo, hi = self.hexapod.limits()
        self.limits = tr.Limits.from_config(cfg["hexapod"]).intersect(lo, hi)

    def new_procedure(self, cfg: Config) -> Procedure:
        """A Procedure on these parts (no file is ever written: calibrations record nothing)."""
        self.cfg = cfg
        self.procedure = Procedure(
            cfg, self.devices, self.safety, self.fanout, Path(self._tmp.name), "calibrate",
            say=self.log,
        )  # fmt: skip
        if getattr(self, "_prepared", False):  # referenced already: the expected surface only
            self.prepare()
        return self.procedure

    @classmethod
    @contextlib.contextmanager
    def open(cls, cfg: Config, log: Log | None = None) -> Iterator[CalibrationRig]:
        """Open the devices and the stop path as a session does, wait for both streams, arm."""
        log = log or (lambda text: None)
        fan = StreamFanout(None)
        devices = RigDevices.open(cfg, force_sensor=True, log=log)
        safety = None
        try:
            safety = SafetyPath.assemble(
                cfg, devices, on_trip=lambda trip: log(f"STOP: {trip.cause}: {trip.detail}"),
                downstream=fan.on_wrench, log=log,
            )  # fmt: skip
            fan.attach(devices)
            rig = cls(cfg, devices, safety, fan, log)
            devices.start()
            rig.wait_streams(5.0)
            safety.arm()
            yield rig
        finally:
            if safety is not None:
                safety.close()
            devices.close()

    def close(self) -> None:
        self._tmp.cleanup()

    # ------------------------------------------------------------------ streams
    def wait_streams(self, timeout_s: float) -> None:
        self.fanout.wait_streams(timeout_s)

    def average(self, seconds: float) -> Averaged:
        """The raw wrenches of the next `seconds` (at least 10 records), averaged."""
        n = max(10, int(round(seconds * self.cfg["ftsensor"]["rate_hz"])))
        t0 = time.monotonic_ns()
        raw = self.fanout.collect_raw(n, max(2.0, 3.0 * seconds))
        t1 = time.monotonic_ns()
        if raw is None:
            raise DeviceLost(f"force sensor: fewer than {n} records within {3 * seconds:g} s")
        w = np.asarray(raw, float)
        if not np.all(np.isfinite(w)):
            raise CalibrationError("force sensor: a non-finite wrench while averaging")
        pose = np.asarray(tuple(self.hexapod.position()), float)
        return Averaged(w.mean(axis=0), w.std(axis=0, ddof=1), len(w), (t0 + t1) // 2, pose)

    # ------------------------------------------------------------------ motion
    def check_pose(self, pose: Sequence[float], what: str) -> np.ndarray:
        """The pose, refused (naming it) when it leaves the workspace."""
        p = np.asarray(pose, float).reshape(6)
        try:
            tr.validate(tr.Trajectory(np.zeros(1), p[None, :], 1.0, "move"), self.limits)
        except tr.TrajectoryError as e:
            raise CalibrationError(f"{what}: pose {np.round(p, 3).tolist()}: {e}") from None
        return p

    def move(self, pose: Sequence[float], what: str = "calibration pose") -> None:
        """Workspace-checked move at full speed, waited on (the latch is checked throughout)."""
        p = self.check_pose(pose, what)
        self.hexapod.set_velocity(self.cfg["hexapod"]["max_velocity"])
        self.procedure.move_and_wait(p)
        chain = self.safety.chain
        if chain is not None:
            chain.set_pose(p)

    def settle(self) -> None:
        time.sleep(float(self.cfg["calibrate"]["settle_s"]))
        self.procedure.check_latch("settle")

    def prepare(self) -> None:
        """Reference (once per rig) and the expected surface."""
        if getattr(self, "_prepared", False):
            self.procedure.reference_tip = self.procedure.geometry.tip(
                np.array([0, 0, self.cfg["session"]["surface_z_mm"], 0, 0, 0.0])
            )
            self.procedure.prepared = True  # referenced by an earlier procedure of this rig
            return
        self.procedure.prepare()
        self._prepared = True


class Collector:
    """A recorder stand-in for the fan-out (rig.fanout.RecorderSink): keeps tip forces, volume
    signals and poses with their times in memory, for a calibration's own analysis."""

    def __init__(self, volume_signal: Callable[[np.ndarray], float] | None = None):
        self.volume_signal = volume_signal
        self.wrench_t: list[int] = []
        self.tips: list[np.ndarray] = []
        self.volume_t: list[int] = []
        self.volume_frame: list[int] = []
        self.signals: list[float] = []
        self.pose_t: list[int] = []
        self.poses: list[np.ndarray] = []

    def put_wrench(self, sample: Any, tip: np.ndarray, wrench: np.ndarray) -> None:
        self.wrench_t.append(int(sample.t_ns))
        self.tips.append(np.array(tip[:3], float))

    def put_volume(self, vol: Any) -> None:
        if self.volume_signal is not None:
            self.volume_t.append(int(vol.t_ns))
            self.volume_frame.append(int(vol.frame_index))
            self.signals.append(float(self.volume_signal(vol.data)))

    def put_pose(self, t_ns: int, pose: np.ndarray, target: np.ndarray) -> None:
        self.pose_t.append(int(t_ns))
        self.poses.append(np.array(pose, float))

    def put_event(self, t_ns: int, kind: str, detail: str) -> None:
        pass

    def put_estimate(self, header: dict, t_recv_ns: int) -> None:
        pass

    @contextlib.contextmanager
    def attached(self, fanout: StreamFanout) -> Iterator[Collector]:
        """The fan-out feeds this collector while the block runs."""
        fanout.recorder = self
        try:
            yield self
        finally:
            fanout.recorder = None
