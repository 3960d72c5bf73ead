"""Guards that do not trust the force reading: geometry, plausibility and the box's zero.

The force limit (rig.safety.ForceLimitMonitor) protects the tissue only while the force reading
is right. Anyone who reaches the Net F/T box can re-zero it (an RDT bias command, or READFT with
its bias bit), and a zeroed sensor reads no force at any depth. These checks back the limit up
with what is known without the sensor:

- `BiasStepCheck`: the signature of a box bias in the raw record stream: all six channels fall
  to within noise of zero in one record, from a reading that was not. Raw readings carry the
  tool's weight and the sensor's own offsets, so no real push or release does that.
- `IndentationCheck`: the tip measured well past the found surface while the tip force stays
  near zero for a while: the force cannot be right.
- `DepthGuard`: no MOV puts the tip deeper past the surface than the deepest experiment plus a
  window, whatever the force says (the trajectory, the contact search and a retract alike).
- `EstimateAgreement`: with an estimator beside the sensor, two readings of one force that do
  not share a part; a lasting disagreement means one of them is wrong.

Each is cheap enough for its caller's thread: the bias check runs on every record in the force
receive thread, the agreement check keeps a reading per record there and judges each estimate
in the bus thread, the others run on each commanded target or measured pose.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

TORQUE_LEVER_M = 0.1  # the bias band for torques: the force band at this lever


class BiasStepCheck:
    """True for the record at which the raw stream steps to zero on all six channels."""

    __slots__ = ("step_sq", "band_n", "band_nm", "prev_sq", "count")

    def __init__(self, step_n: float, band_n: float):
        self.step_sq = float(step_n) ** 2
        self.band_n = float(band_n)
        self.band_nm = float(band_n) * TORQUE_LEVER_M
        self.prev_sq = 0.0
        self.count = 0  # steps seen

    def __call__(self, wrench: Sequence[float]) -> bool:
        fx, fy, fz, tx, ty, tz = (float(v) for v in wrench)
        b, bt = self.band_n, self.band_nm
        zeroed = (abs(fx) < b and abs(fy) < b and abs(fz) < b
                  and abs(tx) < bt and abs(ty) < bt and abs(tz) < bt)  # fmt: skip
        stepped = zeroed and self.prev_sq >= self.step_sq  # NaN: never zeroed, never a step
        self.prev_sq = fx * fx + fy * fy + fz * fz
        if stepped:
            self.count += 1
        return stepped


class IndentationCheck:
    """The tip deeper than `depth_mm` past the found surface for `hold_s`, with a tip force that
    does not answer the indentation: implausible. Two signatures, over that window:

    - the force's median stays below `floor_n` (a sensor zeroed once, at rest);
    - the tip travels at least TRAVEL_MM deeper or shallower while the force neither spreads
      (its interdecile range) nor changes along a line fitted against the depth by `floor_n`
      per TRAVEL_MM (a sensor re-zeroed again and again reads a constant: its old tare's
      offset, which can look like a real force). Any tissue this rig pushes answers 0.3 mm of
      travel at 1 mm depth with tens of mN.

    Robust statistics, not a window's extremes: one sample's noise (a few mN per axis on a
    Nano43) must neither hide a dead reading nor fake one, and the max-min swing of a window of
    noise alone reaches the floor often enough to miss a re-zeroed box now and then. The fit
    alone is not enough either: at a turnaround the force of a viscoelastic tissue leads its
    depth, the line explains little, yet the force spreads over tens of mN.

    Only fresh force readings count: a pose sampled while the wrench stream has not moved on
    (a stall, judged by the stale-stream watchdog) restarts the window.

    Only while the tip is at its deepest: withdrawn by more than WITHDRAWN_MM from the deepest
    point it reached since it went past `depth_mm`, nothing is judged. A tissue does not follow
    a needle that withdraws faster than it recovers (no adhesion): its force falls to zero with
    the tip still a millimetre past the surface found (the mock's phantom does this on a fast
    sine's way up, and a session stopped on it). And withdrawing is not the motion a blind
    force limit endangers: pushing deeper, or holding there, is. update() returns the detail of
    a trip, else None."""

    TRAVEL_MM = 0.3
    WITHDRAWN_MM = 0.05  # well above a hexapod's pose noise (micrometres), well below a step

    def __init__(self, depth_mm: float, floor_n: float, hold_s: float):
        self.depth_mm = float(depth_mm)
        self.floor_n = float(floor_n)
        self.hold_ns = int(float(hold_s) * 1e9)
        self._window: list[tuple[int, float, float]] = []  # (t_ns, depth, force), all deep
        self._last_reading = -1
        self._deepest = -math.inf  # since the tip last went past depth_mm
        self.count = 0

    def reset(self) -> None:
        self._window.clear()
        self._deepest = -math.inf

    def update(self, t_ns: int, depth_mm: float, force_n: float, reading: int) -> str | None:
        """`reading`: the count of force readings so far (unchanged: the force is stale)."""
        fresh, self._last_reading = reading != self._last_reading, reading
        if not (depth_mm > self.depth_mm):
            self._window.clear()
            self._deepest = -math.inf
            return None
        self._deepest = max(self._deepest, float(depth_mm))
        if not fresh:
            self._window.clear()
            return None
        force = force_n if force_n == force_n else 0.0  # NaN: no force (the limit trips on it)
        w = self._window
        w.append((int(t_ns), float(depth_mm), float(force)))
        while len(w) > 2 and w[-1][0] - w[1][0] >= self.hold_ns:
            w.pop(0)  # keep just over hold_s
        held = w[-1][0] - w[0][0]
        if held < self.hold_ns or depth_mm < self._deepest - self.WITHDRAWN_MM:
            return None
        why = self._implausible(np.array([d for _, d, _ in w]), np.array([f for _, _, f in w]))
        if why is None:
            return None
        self.count += 1
        self._window.clear()
        return (
            f"tip {depth_mm:.3f} mm past the surface, {why} for {held / 1e9:.2f} s "
            f"(safety.implausible_depth_mm = {self.depth_mm:g} mm): the force reading "
            "cannot be right (a re-zeroed or failing sensor)"
        )

    def _implausible(self, depths: np.ndarray, forces: np.ndarray) -> str | None:
        if float(np.median(forces)) < self.floor_n:
            return f"|F_tip| below {self.floor_n:g} N"
        travel = float(depths.max() - depths.min())
        if travel < self.TRAVEL_MM:
            return None
        # the force's spread without its tails (the interdecile range: a noise spike is not a
        # change), and the change a line through force against depth explains
        spread = float(np.subtract(*np.percentile(forces, [90, 10])))
        d = depths - depths.mean()
        slope = float(d @ (forces - forces.mean()) / (d @ d))  # least squares, N per mm
        answered = abs(slope) * self.TRAVEL_MM
        # both must be small: at a turnaround a viscoelastic tissue's force leads its depth and
        # the line fits it badly, but the force still spreads over tens of mN
        if spread >= self.floor_n or answered >= self.floor_n:
            return None
        return (f"|F_tip| spreading by {spread:.4f} N and changing by {answered:.4f} N per "
                f"{self.TRAVEL_MM:g} mm (< {self.floor_n:g} N) while the tip travelled "
                f"{travel:.3f} mm")  # fmt: skip


class DepthGuard:
    """Refuses a commanded pose whose tip lies deeper than `limit_mm` past the surface plane
    (a point on it and its upward normal): the expected surface, from the configuration or
    `rig calibrate surface`, never the one a contact found (a re-zeroed sensor finds it late)."""

    def __init__(self, tip_of: Callable[[Sequence[float]], np.ndarray], limit_mm: float):
        self.tip_of = tip_of
        self.limit_mm = float(limit_mm)
        self.point: np.ndarray | None = None
        self.normal = np.array([0.0, 0.0, 1.0])
        self.refused = 0

    def set_surface(self, point: Sequence[float], normal: Sequence[float]) -> None:
        self.point = np.asarray(point, float).copy()
        n = np.asarray(normal, float)
        self.normal = n / np.linalg.norm(n)

    def depth_mm(self, pose: Sequence[float]) -> float:
        """How far the pose's tip lies below the surface plane, along its normal (< 0: above)."""
        if self.point is None:
            return float("-inf")
        return float((self.point - self.tip_of(pose)) @ self.normal)

    def check(self, pose: Any) -> str | None:
        """The refusal's detail for a pose past the limit (or not a finite pose), else None."""
        p = np.asarray(pose, float)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            self.refused += 1
            return f"target {list(np.ravel(p))} is not six finite numbers"
        d = self.depth_mm(p)
        if not d <= self.limit_mm:
            self.refused += 1
            return (f"target {np.round(p, 4).tolist()} puts the tip {d:.3f} mm past the surface "
                    f"(limit {self.limit_mm:g} mm: session.depth_max_mm + "
                    "safety.surface_window_mm)")  # fmt: skip
        return None


class EstimateAgreement:
    """The sensor's tip force and the estimator's (from the OCT volumes alone) are two readings
    of one force with no part in common: a re-zeroed or failing sensor and an estimator gone
    wrong both show as a lasting disagreement. |estimate - measured| over `limit_n` for every
    estimate across `hold_s` is a stop; a non-finite estimate disagrees.

    The measured force is the one at the estimate's volume time (`t_ns` of its newest volume):
    the estimate arrives its latency late, and comparing with the force on its arrival would
    blame that lag. No reading within MATCH_NS of that time (a stall, or an estimate older than
    the history): no judgement, the stale-stream watchdogs see to stalls.

    Only an estimator validated on this rig's material can be held to a limit (an untrained or
    foreign model disagrees all the time), so the session arms this check only when
    `safety.disagree_n` is set."""

    HISTORY = 2048  # tip force readings kept (4 s at 500 Hz)
    MATCH_NS = 20_000_000

    def __init__(self, limit_n: float, hold_s: float):
        self.limit_n = float(limit_n)
        self.hold_ns = int(float(hold_s) * 1e9)
        self._recent: collections.deque[tuple[int, float]] = collections.deque(maxlen=self.HISTORY)
        self._since: int | None = None  # volume time of the first estimate of a disagreement
        self.judged = 0
        self.disagreeing = 0
        self.count = 0  # trips

    def record(self, t_ns: int, force_n: float) -> None:
        """A tip force reading (the force receive thread; one deque append, atomic)."""
        self._recent.append((t_ns, force_n))

    def measured_at(self, t_ns: int) -> float | None:
        """The reading nearest `t_ns`, or None when none lies within MATCH_NS of it."""
        best, best_dt = None, self.MATCH_NS + 1
        for t, f in reversed(self._recent.copy()):  # copy(): one C call, safe beside record()
            dt = abs(t - t_ns)
            if dt < best_dt:
                best, best_dt = f, dt
            elif t < t_ns:
                break  # older readings only move further away
        return best

    def update(self, t_ns: int, estimate_n: float) -> str | None:
        """Judge one estimate of the volume acquired at `t_ns`: the trip's detail, else None."""
        measured = self.measured_at(int(t_ns))
        if measured is None:
            return None
        self.judged += 1
        gap = abs(float(estimate_n) - measured)
        if gap <= self.limit_n and math.isfinite(measured):  # NaN: never "agrees"
            self._since = None
            return None
        self.disagreeing += 1
        if self._since is None or t_ns < self._since:
            self._since = int(t_ns)
        held = int(t_ns) - self._since
        if held < self.hold_ns:
            return None
        self.count += 1
        self._since = None
        return (
            f"estimated {float(estimate_n):.4f} N against {measured:.4f} N measured at the "
            f"volume's time, apart by more than safety.disagree_n = {self.limit_n:g} N for "
            f"{held / 1e9:.2f} s: the sensor or the estimator is wrong (a re-zeroed box, a "
            "failing sensor, a model that does not fit this tissue)"
        )
