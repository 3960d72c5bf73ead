"""The rig as ophyd-async devices: `RigDevices(cfg, name="rig")` and its children.

    with init_devices():                 # connect: open, reference if needed, tare, arm
        rig = RigDevices(cfg)
    RE(bp.scan([rig.force], rig.hexapod.z, -11.8, -12.4, 4))
    rig.close()

- `rig.hexapod`: Movable and Stoppable for a whole pose (6 values or {axis: value}); each axis
  `rig.hexapod.x ... .w` is Movable with its readback (mm, deg);
- `rig.force`: Triggerable and Readable, the mean tip-frame force of the next `average` records
  (`fx fy fz magnitude` N, `t_ns` their mean de-jittered time, `ft_sequence` the last one);
- `rig.volume`: Triggerable and Readable, the next volume's `frame_index`, `t_ns`, `depth_map`;
- `rig.latch`: Readable `tripped`, `cause`, `detail`, updated the moment the latch changes, so a
  suspender can watch it;
- `rig.experiment`: Readable, the last recorded experiment's `status`, `path` and counts.

Every blocking driver call runs in a thread (`asyncio.to_thread`). A move checks the latch
before it starts and while it waits on target: a trip (the ForceLimitMonitor's, in the receive
thread; never this code's) ends the move's status with `LatchTripped`. `stop()` sends #24.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rig.bluesky import INSTALL_HINT

try:
    from ophyd_async.core import (
        AsyncStatus,
        Device,
        DeviceConnector,
        StandardReadable,
        StandardReadableFormat,
        soft_signal_r_and_setter,
    )
except ImportError as e:  # the extra is not installed
    raise ImportError(f"rig.bluesky needs ophyd-async ({e}): {INSTALL_HINT}") from e

from drivers.hexapod.driver import AXES, as_axes
from drivers.hexapod.errors import MotionRefused
from rig.config import Config
from rig.devices import DeviceLost
from rig.interactive import LatchTripped, RigRuntime

UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")
POSE_MAX_AGE_S = 0.005  # reads within this share one POS? (a scan reads six axes at once)


class MoveStopped(RuntimeError):
    """A move ended by stop() (RunEngine pause, abort or a user's stop)."""


class _Motion:
    """The hexapod's moves and pose reads for the axis devices and the pose device."""

    def __init__(self, runtime: RigRuntime, settle_s: float = 0.1):
        if not 0.0 <= settle_s <= 60.0:
            raise ValueError(f"RigDevices settle_s = {settle_s!r}: must be 0 to 60 s")
        self.rt = runtime
        self.settle_s = float(settle_s)
        self._pose: np.ndarray | None = None
        self._pose_t = 0.0
        self._pose_lock: asyncio.Lock | None = None
        self._stopped: bool | None = None  # None: no stop; else stop(success)

    @property
    def hexapod(self):
        self.rt.require()
        return self.rt.devices.hexapod

    async def pose(self) -> np.ndarray:
        """The measured pose (POS?), shared by reads that come within POSE_MAX_AGE_S."""
        if not self.rt.is_open:
            return np.full(6, math.nan)
        if self._pose_lock is None:
            self._pose_lock = asyncio.Lock()
        async with self._pose_lock:
            if self._pose is None or time.monotonic() - self._pose_t > POSE_MAX_AGE_S:
                p = await asyncio.to_thread(self.hexapod.position)
                self._pose = np.asarray(tuple(p), float)
                self._pose_t = time.monotonic()
            return self._pose.copy()

    def check(self, targets: Mapping[str, float]) -> None:
        """The workspace check every move of the stack goes through (drivers.hexapod), before
        anything is sent; and the latch."""
        self.rt.check_latch("move")
        self.hexapod.driver.check(targets)

    async def move(self, target: Mapping[str, float] | Sequence[float], timeout: float | None):
        axes = as_axes(target)
        self._stopped = None  # from here, before any await: a stop while preparing is kept
        self.check(axes)
        hx = self.hexapod
        start = await self.pose()
        goal = start.copy()
        for i, ax in enumerate(AXES):
            if ax in axes:
                goal[i] = axes[ax]
        v = await asyncio.to_thread(hx.driver.velocity)
        if timeout is None:
            timeout = float(np.abs(goal - start).max()) / max(v, 1e-6) * 2.0 + 5.0
        self.rt.check_latch("move")  # again, just before the MOV
        if self._stopped is not None:  # stopped while it read the pose: no MOV at all
            if self._stopped:
                return
            raise MoveStopped(f"move to {axes} stopped before its MOV (#24 sent)")
        try:
            await asyncio.to_thread(hx.move, axes)
        except MotionRefused:  # the latch tripped between the check above and the write
            self.rt.check_latch("move")
            raise
        deadline = time.monotonic() + timeout
        try:
            while True:
                if self.rt.latch.is_set():  # once more (the gate keeps a MOV from following it)
                    await asyncio.to_thread(self.rt.stop_again)
                    self.rt.check_latch("move")
                if self._stopped is not None:  # and may have raced the stop's #24: once more
                    await asyncio.to_thread(self.rt.stop_again)
                    if self._stopped:
                        return
                    raise MoveStopped(f"move to {axes} stopped (#24 sent)")
                ont = await asyncio.to_thread(hx.on_target)
                if all(ont.values()):
                    break
                if time.monotonic() > deadline:
                    off = [a for a, ok in ont.items() if not ok]
                    raise TimeoutError(
                        f"hexapod axes {off} not on target {axes} after {timeout:.1f} s"
                    )
                await asyncio.sleep(0.01)
            if self.settle_s > 0:  # the contact's damping force decays before the move is done
                await asyncio.sleep(self.settle_s)
        finally:
            self._pose = None  # the next read asks the controller
        self.rt.after_move(start[3:], goal[3:])
        self.rt.check_latch("move")

    async def stop(self, success: bool) -> None:
        """#24 at once (thread-safe in the driver); the waiting move ends."""
        self._stopped = bool(success)
        if self.rt.is_open:
            await asyncio.to_thread(self.rt.devices.hexapod.stop_now)


class HexapodAxis(StandardReadable):
    """One axis, Movable and Stoppable; its readback is named as the axis (a motor's)."""

    def __init__(self, motion: _Motion, index: int, name: str = ""):
        self._motion = motion
        self._index = index
        self._axis = AXES[index]
        with self.add_children_as_readables(StandardReadableFormat.HINTED_SIGNAL):
            self.readback, self._set_readback = soft_signal_r_and_setter(
                float, math.nan, units=UNITS[index], precision=4
            )
        with self.add_children_as_readables():
            self.setpoint, self._set_setpoint = soft_signal_r_and_setter(
                float, math.nan, units=UNITS[index], precision=4
            )
        super().__init__(name=name)

    def set_name(self, name: str, *, child_name_separator: str | None = None) -> None:
        super().set_name(name, child_name_separator=child_name_separator)
        self.readback.set_name(name)

    async def refresh(self) -> float:
        """The measured position (POS?, shared by reads within a few ms) into the readback."""
        v = float((await self._motion.pose())[self._index])
        self._set_readback(v)
        return v

    async def read(self) -> dict:
        await self.refresh()
        return await super().read()

    async def check_value(self, value: float) -> None:
        self._motion.check({self._axis: float(value)})

    @AsyncStatus.wrap
    async def set(self, value: float, timeout: float | None = None) -> None:
        self._set_setpoint(float(value))
        try:
            await self._motion.move({self._axis: float(value)}, timeout)
        finally:
            # where it ended (on target, stopped, tripped); a failed POS? must not hide why
            with contextlib.suppress(Exception):
                await self.refresh()

    async def stop(self, success: bool = True) -> None:
        await self._motion.stop(success)

    async def locate(self) -> dict[str, float]:
        return {"setpoint": await self.setpoint.get_value(), "readback": await self.refresh()}


class RigHexapod(StandardReadable):
    """The whole pose, Movable (6 values X Y Z U V W, or {axis: value}) and Stoppable."""

    def __init__(self, motion: _Motion, name: str = ""):
        self._motion = motion
        with self.add_children_as_readables():
            self.x = HexapodAxis(motion, 0)
            self.y = HexapodAxis(motion, 1)
            self.z = HexapodAxis(motion, 2)
            self.u = HexapodAxis(motion, 3)
            self.v = HexapodAxis(motion, 4)
            self.w = HexapodAxis(motion, 5)
        super().__init__(name=name)

    @property
    def axes(self) -> tuple[HexapodAxis, ...]:
        return (self.x, self.y, self.z, self.u, self.v, self.w)

    async def check_value(self, value: Any) -> None:
        self._motion.check(as_axes(value))

    @AsyncStatus.wrap
    async def set(self, value: Any, timeout: float | None = None) -> None:
        axes = as_axes(value)
        for ax, dev in zip(AXES, self.axes, strict=True):
            if ax in axes:
                dev._set_setpoint(axes[ax])
        await self._motion.move(axes, timeout)

    async def stop(self, success: bool = True) -> None:
        await self._motion.stop(success)


class RigForce(StandardReadable):
    """Tip-frame force (the recorder's and the limit's), tared when the rig connected."""

    def __init__(self, runtime: RigRuntime, average: int = 10, name: str = ""):
        if not 1 <= int(average) <= 1000:
            raise ValueError(f"RigForce average = {average!r}: must be 1 to 1000 records")
        self._rt = runtime
        self.average = int(average)
        with self.add_children_as_readables(StandardReadableFormat.HINTED_SIGNAL):
            self.magnitude, self._set_magnitude = soft_signal_r_and_setter(
                float, math.nan, units="N", precision=5
            )
        with self.add_children_as_readables():
            self.fx, self._set_fx = soft_signal_r_and_setter(float, math.nan, units="N")
            self.fy, self._set_fy = soft_signal_r_and_setter(float, math.nan, units="N")
            self.fz, self._set_fz = soft_signal_r_and_setter(float, math.nan, units="N")
            self.t_ns, self._set_t_ns = soft_signal_r_and_setter(int, 0, units="ns")
            self.ft_sequence, self._set_seq = soft_signal_r_and_setter(int, 0)
        super().__init__(name=name)

    @AsyncStatus.wrap
    async def trigger(self) -> None:
        """The mean of the next `average` records received from now on."""
        rt = self._rt
        rt.require()
        t0 = time.monotonic_ns()
        rate = float(rt.cfg["ftsensor"]["rate_hz"])
        wait_s = 1.0 + self.average / rate
        deadline = time.monotonic() + wait_s
        while (m := rt.wrenches.since(t0, self.average)) is None:
            if time.monotonic() > deadline:
                raise DeviceLost(
                    f"force sensor: fewer than {self.average} records within {wait_s:.2f} s"
                )
            await asyncio.sleep(0.002)
        tip = m["tip"]
        self._set_fx(float(tip[0]))
        self._set_fy(float(tip[1]))
        self._set_fz(float(tip[2]))
        self._set_magnitude(m["magnitude"])
        self._set_t_ns(m["t_ns"])
        self._set_seq(m["ft_sequence"])


class RigVolume(StandardReadable):
    """The next OCT volume's frame index, time and depth map (argmax along depth, in [0, 1])."""

    def __init__(self, runtime: RigRuntime, name: str = ""):
        self._rt = runtime
        shape = tuple(runtime.cfg["oct"]["shape"])[:2]
        with self.add_children_as_readables():
            self.frame_index, self._set_frame = soft_signal_r_and_setter(int, -1)
            self.t_ns, self._set_t_ns = soft_signal_r_and_setter(int, 0, units="ns")
            self.depth_map, self._set_depth = soft_signal_r_and_setter(
                np.ndarray, np.zeros(shape, np.float32)
            )
        super().__init__(name=name)

    @AsyncStatus.wrap
    async def trigger(self) -> None:
        rt = self._rt
        rt.require()
        t0 = time.monotonic_ns()
        wait_s = 1.0 + 2.0 / float(rt.cfg["oct"]["rate_hz"])
        deadline = time.monotonic() + wait_s
        while (vol := rt.volume) is None or vol.t_recv_ns < t0:
            if time.monotonic() > deadline:
                raise DeviceLost(f"OCT: no volume within {wait_s:.2f} s")
            await asyncio.sleep(0.002)
        from inference.preprocess import depth_map

        dmap = await asyncio.to_thread(depth_map, vol.data)
        self._set_frame(int(vol.frame_index))
        self._set_t_ns(int(vol.t_ns))
        self._set_depth(dmap)


class RigLatch(StandardReadable):
    """The stop latch, read only: a suspender watches `tripped`; clearing is the operator's."""

    def __init__(self, runtime: RigRuntime, name: str = ""):
        self._rt = runtime
        with self.add_children_as_readables(StandardReadableFormat.HINTED_SIGNAL):
            self.tripped, self._set_tripped = soft_signal_r_and_setter(bool, False)
        with self.add_children_as_readables():
            self.cause, self._set_cause = soft_signal_r_and_setter(str, "")
            self.detail, self._set_detail = soft_signal_r_and_setter(str, "")
        super().__init__(name=name)

    async def read(self) -> dict:
        self.update()  # the latch itself, even before its posted update has run
        return await super().read()

    def update(self) -> None:
        """On the RunEngine's loop: the latch's state into the signals (their subscribers)."""
        trip = self._rt.safety.latch.tripped if self._rt.safety is not None else None
        self._set_cause("" if trip is None else trip.cause)
        self._set_detail("" if trip is None else trip.detail)
        self._set_tripped(trip is not None)


class RigExperiment(StandardReadable):
    """The last recorded experiment: its file, status and counts (set by record_experiment)."""

    def __init__(self, name: str = ""):
        with self.add_children_as_readables(StandardReadableFormat.HINTED_SIGNAL):
            self.status, self._set_status = soft_signal_r_and_setter(str, "")
        with self.add_children_as_readables():
            self.path, self._set_path = soft_signal_r_and_setter(str, "")
            self.index, self._set_index = soft_signal_r_and_setter(int, -1)
            self.volumes, self._set_volumes = soft_signal_r_and_setter(int, 0)
            self.wrenches, self._set_wrenches = soft_signal_r_and_setter(int, 0)
            self.peak_n, self._set_peak = soft_signal_r_and_setter(float, 0.0, units="N")
        super().__init__(name=name)

    def show(self, result: Any) -> None:
        self._set_status(str(result.status))
        self._set_path("" if result.path is None else str(Path(result.path).resolve()))
        self._set_index(int(result.index))
        self._set_volumes(int(result.volumes))
        self._set_wrenches(int(result.wrenches))
        self._set_peak(float(result.peak_n))


class _RigConnector(DeviceConnector):
    """Connecting the rig opens it (in a thread); the children are soft signals."""

    async def connect_real(self, device: Device, timeout: float, force_reconnect: bool):
        rig: RigDevices = device  # type: ignore[assignment]
        loop = asyncio.get_running_loop()
        rt = rig.runtime
        rt.listeners[:] = [lambda: loop.call_soon_threadsafe(rig.latch.update)]
        await asyncio.to_thread(rt.open)
        rig.latch.update()
        await super().connect_real(device, timeout, force_reconnect)


class RigDevices(Device):
    """The rig for a RunEngine; connect() opens it as a session does (see the module doc)."""

    def __init__(
        self,
        cfg: Config,
        name: str = "",
        *,
        out_dir: str | Path = "runs",
        session_id: str | None = None,
        velocity: float | None = None,
        settle_s: float = 0.1,
        force_average: int = 10,
        log=None,
    ):
        self.runtime = RigRuntime(
            cfg, out_dir=out_dir, session_id=session_id, velocity=velocity, log=log
        )
        motion = _Motion(self.runtime, settle_s)
        self.hexapod = RigHexapod(motion)
        self.force = RigForce(self.runtime, force_average)
        self.volume = RigVolume(self.runtime)
        self.latch = RigLatch(self.runtime)
        self.experiment = RigExperiment()
        super().__init__(name=name, connector=_RigConnector())

    @property
    def cfg(self) -> Config:
        return self.runtime.cfg

    def clear_latch(self, operator: str, retract: bool = True):
        """The named operator's release (blocking: call it between plans, not in one); with
        `retract` the tip backs out session.retract_mm along the needle. Returns the trip."""
        return self.runtime.clear_latch(operator, retract)

    def tare(self):
        """Tare again where the tip is (blocking: between plans), refused in contact; returns
        the bias (sensor-frame wrench)."""
        return self.runtime.tare_here()

    def close(self) -> None:
        """Close the safety path and the devices (never raises)."""
        self.runtime.close()


__all__ = [
    "HexapodAxis", "LatchTripped", "MoveStopped", "RigDevices", "RigExperiment", "RigForce",
    "RigHexapod", "RigLatch", "RigVolume",
]  # fmt: skip
