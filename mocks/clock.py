"""A mock device's own clock (offset, drift) and its transport jitter.

Every mock device keeps time with one of these, so each mock session exercises the stack's
synchronisation: the stack sees device counters and receive times, never the host's truth.
"""

from __future__ import annotations

import random
import threading
import time


class DeviceClock:
    """device_ns = offset_ns + host_ns * (1 + drift_ppm * 1e-6); delays uniform in [0, 2*jitter]."""

    def __init__(
        self, offset_ns: int = 0, drift_ppm: float = 0.0, jitter_ns: int = 0, seed: int = 0
    ):
        self.offset_ns = int(offset_ns)
        self.drift_ppm = float(drift_ppm)
        self.jitter_ns = int(jitter_ns)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    @property
    def scale(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def device_ns(self, host_ns: int | None = None) -> int:
        host = time.monotonic_ns() if host_ns is None else host_ns
        return self.offset_ns + int(host * self.scale)

    def host_ns(self, device_ns: int) -> int:
        return int((device_ns - self.offset_ns) / self.scale)

    def device_period_ns(self, nominal_period_ns: float) -> float:
        """Host ns between two ticks of a device that thinks its period is nominal_period_ns."""
        return nominal_period_ns / self.scale

    def delay_ns(self) -> int:
        """One transport delay: never negative (nothing arrives before it is sent)."""
        if self.jitter_ns <= 0:
            return 0
        with self._lock:
            return int(self._rng.uniform(0, 2 * self.jitter_ns))
