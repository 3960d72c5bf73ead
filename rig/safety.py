"""The one latched stop path of the rig (docs/design.md, The safety path).

Every cause (measured force over its limit, estimated or predicted force over its limit, a stale
stream, a hexapod error, the operator) goes through `StopLatch.trip`, which writes the hexapod's
immediate stop first and only then records why. The first trip wins and stays latched: nothing
resumes motion until the operator clears it. The latch quacks like a `threading.Event`
(`is_set()`, `wait()`), so the trajectory executor can take it as its stop flag.

The measured-force check runs in the force sensor's receive thread (`ForceLimitMonitor` is a
listener), never behind a queue or a UI, so the stop byte leaves within one force period.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

# Causes; a stopped experiment's status is "stopped: <cause>".
FORCE_LIMIT = "force limit"
ESTIMATE_LIMIT = "estimate limit"
PREDICT_LIMIT = "predicted force limit"
STALE_WRENCH = "stale wrench stream"
WRENCH_FAULT = "wrench stream fault"  # repeated implausible sequence numbers from the force sensor
STALE_VOLUME = "stale volume stream"
FROZEN_VOLUME = "frozen volume stream"  # one payload repeated (rig.protection.FrozenPicture)
STALE_ESTIMATE = "stale estimate stream"
ESTIMATE_DISAGREES = "estimate disagrees with the measured force"  # rig.guards.EstimateAgreement
HEXAPOD_ERROR = "hexapod error"
ESTIMATE_CAUSES = (ESTIMATE_LIMIT, PREDICT_LIMIT, STALE_ESTIMATE, ESTIMATE_DISAGREES)
OPERATOR = "operator"
SENSOR_REZEROED = "force sensor re-zeroed"  # a bias command reached the box (rig.guards)
IMPLAUSIBLE_FORCE = "force implausible for the indentation"  # rig.guards.IndentationCheck
DEPTH_LIMIT = "depth limit"  # a MOV past the surface window (rig.guards.DepthGuard)
SIGNAL = "signal"  # SIGTERM, SIGHUP or SIGQUIT to the session (SIGINT is the operator's Ctrl-C)


def signal_trip(name: str) -> tuple[str, str]:
    """The cause and detail of a stop for a signal: Ctrl-C is the operator's, others are not."""
    return (OPERATOR, "Ctrl-C (SIGINT)") if name == "SIGINT" else (SIGNAL, name)


def _wait_until(done: Callable[[], bool], timeout: float) -> bool:
    """Poll `done` every millisecond until it holds or `timeout` seconds pass."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


class Trip(NamedTuple):
    t_ns: int
    cause: str
    detail: str


class StopLatch:
    """First trip wins: stop_now() at once, then on_trip(trip); stays set until clear(operator).

    stop_now must be safe to call from any thread (the hexapod driver's stop_now() writes #24 on
    the socket without waiting for a pending query). A failing stop_now is not swallowed
    silently: it is kept in `stop_error` and named in the trip's detail passed to on_trip.
    """

    def __init__(
        self,
        stop_now: Callable[[], Any],
        on_trip: Callable[[Trip], Any] | None = None,
        on_clear: Callable[[str, Trip], Any] | None = None,
    ):
        self._stop_now = stop_now
        self._on_trip = on_trip
        self._on_clear = on_clear
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._settled = threading.Event()  # the latching trip() has stopped and recorded
        self._trip: Trip | None = None
        self.history: list[Trip] = []
        self.stop_error: Exception | None = None
        self.callback_errors: list[Exception] = []

    def trip(self, cause: str, detail: str = "", t_ns: int | None = None) -> bool:
        """Latch and stop; True for the trip that latched, False when already latched."""
        with self._lock:
            if self._trip is not None:
                return False
            trip = Trip(time.monotonic_ns() if t_ns is None else int(t_ns), cause, detail)
            self._trip = trip
            self._event.set()  # the executor sends no further MOV from here on
        try:
            self._stop_now()
        except Exception as e:  # the stop failing must be recorded, not lost
            self.stop_error = e
            trip = trip._replace(detail=f"{detail}; stop_now failed: {e}")
            with self._lock:
                self._trip = trip
        self.history.append(trip)
        if self._on_trip is not None:
            try:
                self._on_trip(trip)
            except Exception as e:  # recording must never undo the stop
                self.callback_errors.append(e)
        self._settled.set()
        return True

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)

    def wait_settled(self, timeout: float | None = None) -> bool:
        """Wait until the latching trip has sent the stop and recorded it (any thread)."""
        return self._settled.wait(timeout)

    @property
    def tripped(self) -> Trip | None:
        return self._trip

    @property
    def cause(self) -> str | None:
        t = self._trip
        return None if t is None else t.cause

    @property
    def status(self) -> str | None:
        """The experiment status this trip means ("stopped: <cause>"), or None."""
        t = self._trip
        return None if t is None else f"stopped: {t.cause}"

    def clear(self, operator: str) -> Trip | None:
        """The operator's explicit release; returns the trip that was cleared."""
        if not operator or not operator.strip():
            raise ValueError("clear(operator): the operator who clears the latch must be named")
        with self._lock:
            trip, self._trip = self._trip, None
            self._event.clear()
            self._settled.clear()
        if trip is not None and self._on_clear is not None:
            self._on_clear(operator, trip)
        return trip


# --- measured force -----------------------------------------------------------------------


class ForceLimitMonitor:
    """Listener for the force receive thread: SI wrench -> bias -> gravity -> tip -> |F| > limit.

    `chain` is recorder.transform.ForceChain (or anything with its fast path): process_one(w)
    subtracts bias and the gravity at the pose last given to set_pose() (per experiment: motion
    is along the needle, the orientation does not change) and applies the tip transform;
    tip_force_magnitude() reads the result. downstream(sample, wrench6, tip3, force_n) runs
    after the check (recording, publishing) with copies it may keep, so it never delays the stop.

    A force that is not a finite number (NaN compares false with everything, so `f > limit` alone
    would pass it) and a record the chain cannot process are trips too: the force is unknown.
    `on_stream_fault` is the sensor's fault listener (ForceSensor.add_fault_listener): a fault
    report with `stop` set (repeated implausible sequence numbers: the records cannot be trusted
    to be the box's) trips WRENCH_FAULT.
    """

    def __init__(
        self,
        latch: StopLatch,
        limit_n: float,
        chain: Any,
        downstream: Callable[[Any, np.ndarray, np.ndarray, float], Any] | None = None,
        on_wrench: Callable[[int], Any] | None = None,
    ):
        if not (limit_n > 0 and math.isfinite(limit_n)):
            raise ValueError(f"force limit = {limit_n!r} N: must be a finite number > 0")
        self.latch = latch
        self.limit_n = float(limit_n)
        self.chain = chain
        self.downstream = downstream
        self.on_wrench = on_wrench
        self.bias_check: Callable[[Any], bool] | None = None  # rig.guards.BiasStepCheck
        self.agreement: Any = None  # rig.guards.EstimateAgreement: keeps each reading
        self.armed = True
        self.peak_n = 0.0
        self.samples = 0
        self.processed = 0  # samples fully handled, downstream included
        self.over_limit = 0
        self.non_finite = 0
        self.stream_faults = 0
        self.errors = 0
        self.last_error: Exception | None = None

    def reset_peak(self) -> None:
        self.peak_n = 0.0

    def __call__(self, sample: Any) -> None:
        chain = self.chain
        try:
            comp, tip = chain.process_one(sample.wrench)
            f = chain.tip_force_magnitude()
        except Exception as e:  # a bad record must not kill the receive thread, nor pass
            self.errors += 1
            self.last_error = e
            if self.armed and not self.latch.is_set():
                self.latch.trip(
                    FORCE_LIMIT,
                    f"force check failed ({type(e).__name__}: {e}) at ft_sequence "
                    f"{getattr(sample, 'ft_sequence', '?')}: the force is unknown",
                    getattr(sample, "t_ns", None),
                )
            self.processed += 1
            return
        if not f <= self.limit_n:  # over the limit, or NaN (never "not over")
            self.over_limit += 1
            finite = math.isfinite(f)
            if not finite:
                self.non_finite += 1
            if self.armed and not self.latch.is_set():
                what = f"{f:.4f} N > limit" if finite else f"{f} N (non-finite), limit"
                self.latch.trip(
                    FORCE_LIMIT,
                    f"|F_tip| = {what} {self.limit_n:.4f} N at "
                    f"ft_sequence {sample.ft_sequence} (rdt_sequence {sample.rdt_sequence})",
                    sample.t_ns,
                )
        bias = self.bias_check
        if bias is not None and bias(sample.wrench) and self.armed and not self.latch.is_set():
            self.latch.trip(
                SENSOR_REZEROED,
                f"all six channels stepped to zero at ft_sequence {sample.ft_sequence}: a bias "
                "command reached the box (from this host or another); the tare is void",
                sample.t_ns,
            )
        self.samples += 1
        if f > self.peak_n:
            self.peak_n = f
        if self.agreement is not None:
            self.agreement.record(sample.t_ns, f)
        if self.on_wrench is not None:
            self.on_wrench(sample.t_recv_ns)
        if self.downstream is not None:
            try:
                self.downstream(sample, comp.copy(), tip[:3].copy(), f)
            except Exception as e:
                self.errors += 1
                self.last_error = e
        self.processed += 1

    def wait_processed(self, count: int, timeout: float) -> bool:
        """Wait until `count` samples have been fully handled (e.g. the one that tripped)."""
        return _wait_until(lambda: self.processed >= count, timeout)

    def on_stream_fault(self, info: dict) -> None:
        """The force sensor's fault listener (its receive thread): a stop report trips."""
        self.stream_faults += 1
        if info.get("stop") and self.armed and not self.latch.is_set():
            self.latch.trip(WRENCH_FAULT, str(info.get("detail", info)), info.get("t_ns"))


# --- stale streams ----------------------------------------------------------------------------


class _Stream:
    __slots__ = ("name", "cause", "timeout_ns", "last_ns", "armed")

    def __init__(self, name: str, cause: str, timeout_ns: int):
        self.name, self.cause, self.timeout_ns = name, cause, timeout_ns
        self.last_ns: int | None = None
        self.armed = False


class Watchdog:
    """A thread with a short tick that trips the latch when a watched stream goes quiet.

    A stream is watched from its first sample after arm() (a stream that never started is a
    connection problem, reported by the session, not a stall), or, when it was already seen
    before arm(), from the arm time: a stream that goes quiet right at arm() still trips.
    `seen(name)` is cheap enough to call from every receive thread. Silence is only counted
    while this process was listening: when the watchdog's own tick comes late (this process was
    stalled, e.g. a long GIL hold), every stream gets its full timeout again from the end of
    that stall, so our own hiccup is never blamed on a device. That grace is given once per
    twice the longest timeout: late ticks that never end cannot keep a quiet stream from tripping.
    """

    def __init__(self, latch: StopLatch, tick_s: float = 0.005, stall_ticks: int = 4):
        self.latch = latch
        self.tick_s = tick_s
        self._stall_ns = int(tick_s * stall_ticks * 1e9)
        self._streams: dict[str, _Stream] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_check: int | None = None
        self._listening_since = 0
        self._forgiven_at: int | None = None
        self.own_stalls = 0

    def watch(self, name: str, cause: str, period_s: float, periods: int) -> Callable[..., None]:
        """Watch a stream; returns its feed function f(t_ns=None)."""
        if period_s <= 0 or periods < 1:
            raise ValueError(f"watchdog {name}: period {period_s} s x {periods} must be > 0")
        s = _Stream(name, cause, int(period_s * periods * 1e9))
        self._streams[name] = s

        def seen(t_ns: int | None = None) -> None:
            s.last_ns = time.monotonic_ns() if t_ns is None else t_ns

        return seen

    def seen(self, name: str, t_ns: int | None = None) -> None:
        self._streams[name].last_ns = time.monotonic_ns() if t_ns is None else t_ns

    def arm(self, *names: str, now_ns: int | None = None) -> None:
        """Start judging these streams (all when none named): one already seen gets its full
        timeout from now (now_ns), one never seen is judged from its first sample."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        for n in names or tuple(self._streams):
            s = self._streams[n]
            s.last_ns = None if s.last_ns is None else now
            s.armed = True

    def disarm(self, *names: str) -> None:
        for n in names or tuple(self._streams):
            self._streams[n].armed = False

    def check(self, now_ns: int | None = None) -> Trip | None:
        now = time.monotonic_ns() if now_ns is None else now_ns
        last_check, self._last_check = self._last_check, now
        if last_check is not None and now - last_check > self._stall_ns:
            self.own_stalls += 1
            # We were not listening: restart every window, but only for an isolated stall. A
            # process whose ticks keep coming late would otherwise restart them forever and
            # never trip; within 2x the longest timeout of the last forgiven stall, no new grace.
            window = 2 * max((s.timeout_ns for s in self._streams.values()), default=0)
            if self._forgiven_at is None or now - self._forgiven_at > window:
                self._listening_since = now
                self._forgiven_at = now
        for s in list(self._streams.values()):
            last = s.last_ns
            if not s.armed or last is None:
                continue
            quiet = now - max(last, self._listening_since)
            if quiet > s.timeout_ns and not self.latch.is_set():
                self.latch.trip(
                    s.cause,
                    f"no {s.name} for {(now - last) / 1e6:.1f} ms "
                    f"(limit {s.timeout_ns / 1e6:.1f} ms)",
                    now,
                )
                return self.latch.tripped
        return None

    def start(self) -> Watchdog:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.tick_s):
            self.check()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None

    def __enter__(self) -> Watchdog:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- estimates (fed from the bus's estimate topic by the serve wiring) ------------------------


class EstimateMonitor:
    """Estimate-based stops, fed from the bus's `estimate` topic (a listener thread).

    `enabled`: an estimated (horizon 0) or predicted (horizon > 0) force over its limit trips the
    latch; a disabled monitor only counts. `stale_stop` (default: `enabled`): a stale estimate
    stream trips too, through the Watchdog (watched from the first estimate on). `downstream(header,
    t_recv_ns)` runs after the check (recording), so it never delays the stop. `suspended` holds
    the limit checks off (the operator's retraction after a cleared stop, which relieves the force
    the estimator still sees); the stale-stream check stays on.
    """

    def __init__(
        self,
        latch: StopLatch,
        estimate_limit_n: float,
        predict_limit_n: float,
        enabled: bool = True,
        watchdog: Watchdog | None = None,
        period_s: float = 1 / 60,
        stale_periods: int = 12,
        stale_stop: bool | None = None,
        downstream: Callable[[dict, int], Any] | None = None,
    ):
        for name, v in (
            ("estimate_limit_n", estimate_limit_n),
            ("predict_limit_n", predict_limit_n),
        ):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} = {v!r} N: must be a finite number > 0")
        self.latch = latch
        self.estimate_limit_n = float(estimate_limit_n)
        self.predict_limit_n = float(predict_limit_n)
        self.enabled = enabled
        self.stale_stop = enabled if stale_stop is None else bool(stale_stop)
        self.downstream = downstream
        self.suspended = False
        self.estimates = 0
        self.processed = 0  # estimates fully handled, downstream included
        self.over_limit = 0
        self.errors = 0
        self.last_error: Exception | None = None
        self.last: dict | None = None
        self.first = threading.Event()  # set by the first estimate
        self.agreement: Any = None  # rig.guards.EstimateAgreement, when safety.disagree_n is set
        self._seen = None
        if watchdog is not None and self.stale_stop:
            self._seen = watchdog.watch("estimate", STALE_ESTIMATE, period_s, stale_periods)
            watchdog.arm("estimate")

    def on_estimate(self, header: dict, t_recv_ns: int | None = None) -> None:
        t_recv = time.monotonic_ns() if t_recv_ns is None else int(t_recv_ns)
        self.estimates += 1
        try:
            if self._seen is not None:
                self._seen(t_recv)
            force = float(header["force"])
            horizon = int(header.get("horizon", 0))
            limit = self.predict_limit_n if horizon > 0 else self.estimate_limit_n
            if not math.isfinite(force) or force > limit:
                self.over_limit += 1
                if self.enabled and not self.suspended and not self.latch.is_set():
                    cause = PREDICT_LIMIT if horizon > 0 else ESTIMATE_LIMIT
                    self.latch.trip(
                        cause,
                        f"{'predicted' if horizon > 0 else 'estimated'} force {force:.4f} N > "
                        f"limit {limit:.4f} N at frame_index {header.get('frame_index')} "
                        f"(horizon {horizon}, model {header.get('model', '?')})",
                        t_recv,
                    )
            if horizon == 0 and self.agreement is not None and not self.suspended:
                self._judge_agreement(header, force, t_recv)
            self.last = header
            self.first.set()
            if self.downstream is not None:
                self.downstream(header, t_recv)
        except Exception as e:  # a malformed estimate must not kill the listener thread
            self.errors += 1
            self.last_error = e
        finally:
            self.processed += 1

    def _judge_agreement(self, header: dict, force: float, t_recv: int) -> None:
        """The estimate against the measured force at its volume's time (not while resting:
        the retraction's lagging estimates disagree by design)."""
        detail = self.agreement.update(int(header["t_ns"]), force)
        if detail is not None and not self.latch.is_set():
            self.latch.trip(
                ESTIMATE_DISAGREES,
                f"{detail}; frame_index {header.get('frame_index')}, model "
                f"{header.get('model', '?')}",
                t_recv,
            )

    def wait_processed(self, count: int, timeout: float) -> bool:
        """Wait until `count` estimates have been fully handled (e.g. the one that tripped)."""
        return _wait_until(lambda: self.processed >= count, timeout)
