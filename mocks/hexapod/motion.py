"""The simulated hexapod's motion: a velocity-limited setpoint and the position servo behind it.

Times are host `monotonic_ns`; every method takes the time explicitly so the world and the
server agree on what the platform did when. One lock makes it safe to share between the
server threads and the world.

Two layers, as in the controller. The trajectory generator moves the *setpoint* along a straight
6D line at VLS to the newest MOV target (a new MOV retargets from where the setpoint is). The
platform follows the setpoint through the position servo, modelled as a moving average of the
setpoint over the last `servo_window_s` (10 ms, one streaming period at 100 Hz): the platform's
velocity is then continuous, so streamed targets give a smooth motion instead of a dash to each
target and a stop, and a held target is reached exactly, without overshoot, one window after the
setpoint arrived (then ONT? and #5 say on target). The average of a piecewise-linear setpoint has
a closed form, so the pose is exact at any queried time, deterministic and independent of how
often it is asked; a short history of command segments keeps `pose_at(t)` right for times just
before the newest command, whichever thread asks late. A stop (#24, STP, HLT) or the end of a
reference restarts the servo: the platform holds where it is from that instant.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

AXES = ("X", "Y", "Z", "U", "V", "W")
HISTORY = 1024  # command segments kept for late queries (10 s of 100 Hz streaming)


@dataclass(frozen=True)
class _Segment:
    """From t0_ns on the setpoint ramps from s0 to target over ramp_ns, then holds it.

    restart: the servo restarts here (a stop, a finished reference): no earlier setpoint counts,
    the platform is at s0 from t0_ns on.
    """

    t0_ns: int
    s0: np.ndarray
    target: np.ndarray
    ramp_ns: int
    restart: bool = False

    def setpoint(self, t_ns: float) -> np.ndarray:
        if self.ramp_ns <= 0 or t_ns >= self.t0_ns + self.ramp_ns:
            return self.target
        f = max(0.0, (t_ns - self.t0_ns) / self.ramp_ns)
        return self.s0 + (self.target - self.s0) * f

    def integral(self, a: float, b: float, ref: np.ndarray) -> np.ndarray:
        """Integral of (setpoint - ref) over [a, b] ns (within this segment), in mm*ns."""
        out = np.zeros(6)
        if b <= a:
            return out
        r_end = self.t0_ns + max(self.ramp_ns, 0)
        if a < r_end:  # the ramp part: trapezoid (exact for a line)
            e = min(b, r_end)
            out += ((self.setpoint(a) - ref) + (self.setpoint(e) - ref)) * (0.5 * (e - a))
            a = e
        if b > a:
            diff = self.target - ref
            if diff.any():
                out += diff * (b - a)
        return out


class MotionModel:
    def __init__(
        self,
        velocity: float = 10.0,
        reference_time_s: float = 0.5,
        travel_min: Sequence[float] = (-50.0, -50.0, -25.0, -15.0, -15.0, -30.0),
        travel_max: Sequence[float] = (50.0, 50.0, 25.0, 15.0, 15.0, 30.0),
        max_velocity: float = 50.0,
        home: Sequence[float] = (0.0,) * 6,
        servo_window_s: float = 0.010,
    ):
        if servo_window_s < 0:
            raise ValueError(f"servo_window_s = {servo_window_s}: must be >= 0")
        self.velocity = float(velocity)
        self.max_velocity = float(max_velocity)
        self.reference_time_ns = int(reference_time_s * 1e9)
        self.travel_min = np.asarray(travel_min, float)
        self.travel_max = np.asarray(travel_max, float)
        self.home = np.asarray(home, float)
        self.servo_window_ns = int(round(servo_window_s * 1e9))
        self.pivot = np.zeros(3)
        self._lock = threading.Lock()
        self._segments: deque[_Segment] = deque(maxlen=HISTORY)
        self._starts: deque[int] = deque(maxlen=HISTORY)
        self._restart(-(1 << 62), np.zeros(6))  # at rest since long before any command
        self.referenced = False
        self._ref_end_ns: int | None = None
        self.servo = np.zeros(6, bool)

    # --------------------------------------------------------------- internals (lock held)
    def _push(self, seg: _Segment) -> None:
        if self._starts and seg.t0_ns <= self._starts[-1]:
            # a command at the newest segment's start replaces it: time never runs back
            self._segments.pop()
            self._starts.pop()
        self._segments.append(seg)
        self._starts.append(seg.t0_ns)

    def _restart(self, t_ns: int, pose: np.ndarray) -> None:
        p = np.asarray(pose, float).copy()
        self._push(_Segment(int(t_ns), p, p, 0, restart=True))

    def _index(self, t_ns: int) -> int:
        return max(bisect.bisect_right(self._starts, t_ns) - 1, 0)

    def _setpoint(self, t_ns: int) -> np.ndarray:
        return self._segments[self._index(t_ns)].setpoint(t_ns)

    def _pose(self, t_ns: int) -> np.ndarray:
        """The moving average of the setpoint over (t - window, t]."""
        self._finish_reference(t_ns)
        segs = self._segments
        i = self._index(t_ns)
        ref = segs[i].target
        win = self.servo_window_ns
        if win <= 0:
            return segs[i].setpoint(t_ns).copy()
        lo = t_ns - win
        j = i
        while j > 0 and segs[j].t0_ns > lo and not segs[j].restart:
            j -= 1
        acc = np.zeros(6)
        start = segs[j].t0_ns
        if start > lo:  # before a restart (or the oldest history): the platform stood at s0
            acc += (segs[j].s0 - ref) * (start - lo)
            a = float(start)
        else:
            a = float(lo)
        for k in range(j, i + 1):
            end = float(t_ns) if k == i else float(min(segs[k + 1].t0_ns, t_ns))
            acc += segs[k].integral(a, end, ref)
            a = end
        if not acc.any():
            return ref.copy()
        return ref + acc / win

    def _go(
        self, t_ns: int, target: np.ndarray, velocity: float, ramp_ns: int | None = None
    ) -> None:
        t_ns = max(int(t_ns), self._starts[-1])
        s = self._setpoint(t_ns).copy()
        target = np.asarray(target, float).copy()
        if ramp_ns is None:
            span = float(np.max(np.abs(target - s)))
            ramp_ns = int(span / velocity * 1e9) if span > 0 else 0
        self._push(_Segment(t_ns, s, target, int(ramp_ns)))

    def _finish_reference(self, t_ns: int) -> None:
        if self._ref_end_ns is not None and t_ns >= self._ref_end_ns:
            end, self._ref_end_ns = self._ref_end_ns, None
            self.referenced = True
            self._restart(end, self.home)  # the struts' reference ends exactly at home

    # --------------------------------------------------------------- queries
    def pose_at(self, t_ns: int) -> np.ndarray:
        """The platform pose (6,) at host time t_ns (for the world and for POS?)."""
        with self._lock:
            return self._pose(int(t_ns))

    def setpoint_at(self, t_ns: int) -> np.ndarray:
        """The trajectory generator's setpoint (6,) at t_ns: where the servo is led."""
        with self._lock:
            self._finish_reference(int(t_ns))
            return self._setpoint(int(t_ns)).copy()

    def target(self) -> np.ndarray:
        with self._lock:
            return self._segments[-1].target.copy()

    def moving(self, t_ns: int) -> np.ndarray:
        """Per-axis moving flags (6,) bool: the platform is not (yet) exactly at the target."""
        with self._lock:
            pose = self._pose(int(t_ns))
            if self._ref_end_ns is not None:
                return np.ones(6, bool)
            return np.abs(self._segments[-1].target - pose) > 0

    def busy(self, t_ns: int) -> bool:
        """#7: busy while referencing."""
        with self._lock:
            self._finish_reference(t_ns)
            return self._ref_end_ns is not None

    def is_referenced(self, t_ns: int) -> bool:
        with self._lock:
            self._finish_reference(t_ns)
            return self.referenced

    # --------------------------------------------------------------- commands
    def start_reference(self, t_ns: int) -> None:
        """FRF: all six struts home in reference_time; the pose goes to home meanwhile."""
        with self._lock:
            self.referenced = False
            if self.reference_time_ns <= 0:
                self._ref_end_ns = t_ns
                self._finish_reference(t_ns)
                return
            self._go(t_ns, self.home, self.velocity, ramp_ns=self.reference_time_ns)
            self._ref_end_ns = self._starts[-1] + self.reference_time_ns

    def move(self, t_ns: int, target: Mapping[int, float]) -> None:
        """MOV: new target for some axes (index -> value), accepted while moving (retarget)."""
        with self._lock:
            self._finish_reference(t_ns)
            new = self._segments[-1].target.copy()
            for i, v in target.items():
                new[i] = v
            self._go(t_ns, new, self.velocity)

    def stop(self, t_ns: int) -> None:
        """#24 / STP / HLT: the platform stops where it is (the target becomes the pose)."""
        with self._lock:
            if self._ref_end_ns is not None:
                self._ref_end_ns = None  # an aborted reference leaves the hexapod unreferenced
                self.referenced = False
            t_ns = max(int(t_ns), self._starts[-1])
            self._restart(t_ns, self._pose(t_ns))

    def set_velocity(self, v: float) -> None:
        with self._lock:
            self.velocity = float(v)

    def set_servo(self, index: int, on: bool) -> None:
        with self._lock:
            self.servo[index] = on
