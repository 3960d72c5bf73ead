"""The simulated hexapod's motion: straight 6D lines at VLS, retargeting, referencing, servo.

Times are host `monotonic_ns`; every method takes the time explicitly so the world and the
server agree on what the platform did when. One lock makes it safe to share between the
server threads and the world.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np

AXES = ("X", "Y", "Z", "U", "V", "W")
_NS = 1e-9


class MotionModel:
    def __init__(
        self,
        velocity: float = 10.0,
        reference_time_s: float = 0.5,
        travel_min: Sequence[float] = (-50.0, -50.0, -25.0, -15.0, -15.0, -30.0),
        travel_max: Sequence[float] = (50.0, 50.0, 25.0, 15.0, 15.0, 30.0),
        max_velocity: float = 50.0,
        home: Sequence[float] = (0.0,) * 6,
    ):
        self.velocity = float(velocity)
        self.max_velocity = float(max_velocity)
        self.reference_time_ns = int(reference_time_s * 1e9)
        self.travel_min = np.asarray(travel_min, float)
        self.travel_max = np.asarray(travel_max, float)
        self.home = np.asarray(home, float)
        self.pivot = np.zeros(3)
        self._lock = threading.Lock()
        self._start = np.zeros(6)
        self._target = np.zeros(6)
        self._t0 = time.monotonic_ns()
        self._duration_ns = 0
        self.referenced = False
        self._ref_end_ns: int | None = None
        self.servo = np.zeros(6, bool)

    # --------------------------------------------------------------- internals (lock held)
    def _pose(self, t_ns: int) -> np.ndarray:
        self._finish_reference(t_ns)
        if self._duration_ns <= 0 or t_ns >= self._t0 + self._duration_ns:
            return self._target.copy()
        if t_ns <= self._t0:
            return self._start.copy()
        f = (t_ns - self._t0) / self._duration_ns
        return self._start + (self._target - self._start) * f

    def _go(self, t_ns: int, target: np.ndarray, velocity: float) -> None:
        now = self._pose(t_ns)
        self._start, self._target, self._t0 = now, target.astype(float), t_ns
        span = float(np.max(np.abs(self._target - self._start)))
        self._duration_ns = int(span / velocity * 1e9) if span > 0 else 0

    def _finish_reference(self, t_ns: int) -> None:
        if self._ref_end_ns is not None and t_ns >= self._ref_end_ns:
            self._ref_end_ns = None
            self.referenced = True
            self._start = self._target = self.home.copy()
            self._duration_ns = 0

    # --------------------------------------------------------------- queries
    def pose_at(self, t_ns: int) -> np.ndarray:
        """The platform pose (6,) at host time t_ns (for the world and for POS?)."""
        with self._lock:
            return self._pose(t_ns)

    def target(self) -> np.ndarray:
        with self._lock:
            return self._target.copy()

    def moving(self, t_ns: int) -> np.ndarray:
        """Per-axis moving flags (6,) bool."""
        with self._lock:
            pose = self._pose(t_ns)
            if self._ref_end_ns is not None:
                return np.ones(6, bool)
            return np.abs(self._target - pose) > 0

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
            now = self._pose(t_ns)
            self._start, self._target, self._t0 = now, self.home.copy(), t_ns
            self._duration_ns = self.reference_time_ns
            self._ref_end_ns = t_ns + self.reference_time_ns

    def move(self, t_ns: int, target: Mapping[int, float]) -> None:
        """MOV: new target for some axes (index -> value), accepted while moving (retarget)."""
        with self._lock:
            new = self._target.copy()
            for i, v in target.items():
                new[i] = v
            self._go(t_ns, new, self.velocity)

    def stop(self, t_ns: int) -> None:
        """#24 / STP / HLT: the platform stops where it is (the target becomes the pose)."""
        with self._lock:
            if self._ref_end_ns is not None:
                self._ref_end_ns = None  # an aborted reference leaves the hexapod unreferenced
                self.referenced = False
            now = self._pose(t_ns)
            self._start = self._target = now
            self._duration_ns = 0

    def set_velocity(self, v: float) -> None:
        with self._lock:
            self.velocity = float(v)

    def set_servo(self, index: int, on: bool) -> None:
        with self._lock:
            self.servo[index] = on
