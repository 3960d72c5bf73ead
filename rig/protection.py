"""The safety path of a rig, assembled from `[safety]` and the devices (rig.safety's primitives).

    safety = SafetyPath.assemble(cfg, devices, on_trip=..., on_clear=..., downstream=...)
    ... devices.start(); safety.arm()      # the watchdogs count silence from here
    safety.close()

- one `StopLatch`, wired to the hexapod's `stop_now()` (#24 at once, from any thread);
- the `ForceLimitMonitor`, registered as the force sensor's listener (its receive thread) and
  its fault listener (`on_stream_fault`); `downstream(sample, wrench, tip, force_n)` gets each
  processed wrench after the check (recording, publishing), so it never delays the stop;
- the `Watchdog` over the wrench and volume streams (the volume listener is registered on the
  grabber here, before any other), and over the estimate stream once one arrives;
- `FrozenPicture` over the volumes' repeated payloads: a stop where estimates protect;
- the `EstimateMonitor` for estimates and predictions; `listen_bus(endpoint)` feeds it from the
  estimator's endpoint, where a `stop` event from anyone else is an operator stop.

Usable without a Session: a calibration routine gets the same stop path with no recorder at all.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from recorder.transform import ForceChain
from rig import bus, safety
from rig.config import Config
from rig.devices import RigDevices
from rig.guards import BiasStepCheck, EstimateAgreement
from rig.safety import EstimateMonitor, ForceLimitMonitor, StopLatch, Trip, Watchdog

WrenchDownstream = Callable[[Any, Any, Any, float], Any]


class FrozenPicture:
    """A volume listener: a picture frozen as long as a stale stream is a stale picture.

    A stream that repeats one payload under fresh headers never goes silent, so the stale-volume
    watchdog never sees it, while every estimate made from it shows a needle that does not move.
    A run of more than `max_run` volumes repeating one payload (`repeated`, drivers.oct.stream;
    the session passes `[safety] volume_stale_periods`: as long as a silence the watchdog stops
    for) trips FROZEN_VOLUME when `stop` (estimates protect the session: with `--no-sensor` they
    are its only protection). Without it the force sensor protects: the repeats are counted by
    the grabber and their labels marked not valid by the recorder, and nothing stops here.
    """

    def __init__(self, latch: StopLatch, max_run: int, stop: bool):
        self.latch, self.max_run, self.stop = latch, int(max_run), bool(stop)
        self.longest_run = 0

    def __call__(self, vol: Any) -> None:
        run = getattr(vol, "repeated", 0)  # other sources' volumes never repeat
        if run > self.longest_run:
            self.longest_run = run
        if run > self.max_run and self.stop and not self.latch.is_set():
            self.latch.trip(
                safety.FROZEN_VOLUME,
                f"frame_index {vol.frame_index}: {run} volumes in a row repeat one payload (more "
                f"than volume_stale_periods = {self.max_run}): the estimates see a picture that "
                "does not move",
                vol.t_recv_ns,
            )


class SafetyPath:
    """The latch, the force monitor, the watchdog and the estimate monitor of one rig."""

    def __init__(
        self,
        latch: StopLatch,
        watchdog: Watchdog,
        estimates: EstimateMonitor,
        monitor: ForceLimitMonitor | None = None,
        chain: ForceChain | None = None,
        log: Callable[[str], Any] | None = None,
    ):
        self.latch = latch
        self.watchdog = watchdog
        self.estimates = estimates
        self.monitor = monitor
        self.chain = chain
        self.log = log or (lambda text: None)
        self.frozen: FrozenPicture | None = None  # assemble() watches the volumes' repeats
        self._closing = threading.Event()
        self._bus_thread: threading.Thread | None = None

    @classmethod
    def assemble(
        cls,
        cfg: Config,
        devices: RigDevices,
        *,
        on_trip: Callable[[Trip], Any] | None = None,
        on_clear: Callable[[str, Trip], Any] | None = None,
        downstream: WrenchDownstream | None = None,
        on_estimate: Callable[[dict, int], Any] | None = None,
        require_estimates: bool = False,
        log: Callable[[str], Any] | None = None,
    ) -> SafetyPath:
        s = cfg["safety"]
        latch = StopLatch(devices.hexapod.stop_now, on_trip, on_clear)
        watchdog = Watchdog(latch)
        oct_period = 1 / cfg["oct"]["rate_hz"]
        seen_volume = watchdog.watch(
            "volume", safety.STALE_VOLUME, oct_period, s["volume_stale_periods"]
        )
        devices.oct.add_listener(lambda vol: seen_volume(vol.t_recv_ns))
        monitor = chain = None
        if devices.sensor is not None:
            seen_wrench = watchdog.watch(
                "wrench", safety.STALE_WRENCH, 1 / cfg["ftsensor"]["rate_hz"],
                s["wrench_stale_periods"],
            )  # fmt: skip
            chain = ForceChain.from_tool(cfg["tool"])
            monitor = ForceLimitMonitor(
                latch, s["force_limit_n"], chain, downstream=downstream, on_wrench=seen_wrench
            )
            monitor.armed = True
            # the signature of a bias command to the box: the raw stream steps to zero
            monitor.bias_check = BiasStepCheck(s["bias_step_n"], s["bias_band_n"])
            devices.sensor.add_listener(monitor)
            # repeated implausible sequence numbers: the records may not be the box's, a stop
            devices.sensor.add_fault_listener(monitor.on_stream_fault)
        estimates = EstimateMonitor(
            latch,
            s["estimate_limit_n"],
            s["predict_limit_n"],
            enabled=bool(s["estimate_stop"] or require_estimates),
            watchdog=watchdog,
            period_s=oct_period,
            stale_periods=s["estimate_stale_periods"],
            stale_stop=s["estimate_stop"],
            downstream=on_estimate,
        )
        if monitor is not None and s["disagree_n"] > 0:
            # two readings of one force that share no part (rig.guards.EstimateAgreement)
            estimates.agreement = monitor.agreement = EstimateAgreement(
                s["disagree_n"], s["disagree_s"]
            )
        frozen = FrozenPicture(latch, s["volume_stale_periods"], stop=estimates.enabled)
        devices.oct.add_listener(frozen)
        path = cls(latch, watchdog, estimates, monitor, chain, log)
        path.frozen = frozen
        return path

    # ------------------------------------------------------------------ the bus
    def listen_bus(self, endpoint: str, own_src: str | None = None) -> bool:
        """Estimates and operator stops (`event` kind "stop" from another publisher) from the
        estimator's endpoint, in a thread; False (and a log line) when it cannot subscribe."""
        try:
            sub = bus.Subscriber(endpoint, ["event", "estimate"])
        except bus.BusError as e:
            self.log(f"bus: not listening for operator stops and estimates ({e})")
            return False

        def loop() -> None:
            try:
                while not self._closing.is_set():
                    msg = sub.recv(100)
                    if msg is None:
                        continue
                    h = msg.header
                    if msg.topic == "estimate":
                        self.estimates.on_estimate(h, time.monotonic_ns())
                    elif h.get("kind") == "stop" and h.get("src") != own_src:
                        self.latch.trip(safety.OPERATOR, f"bus event: {h.get('detail', '')}")
            finally:
                sub.close()

        self._bus_thread = threading.Thread(target=loop, name="bus-listener", daemon=True)
        self._bus_thread.start()
        return True

    # ------------------------------------------------------------------ life
    def arm(self) -> None:
        """The watchdogs count silence from now on."""
        self.watchdog.arm()
        self.watchdog.start()

    def close(self) -> None:
        self._closing.set()
        if self._bus_thread is not None:
            self._bus_thread.join(2.0)
        self.watchdog.close()

    # ------------------------------------------------------------------ after a trip
    def settle(self, timeout_s: float = 2.0) -> None:
        """Let the trip's own records reach the file before it closes: the stop event, and the
        wrench record (or the estimate) that tripped, both from a receive thread."""
        self.latch.wait_settled(timeout_s)
        trip = self.latch.tripped
        if trip is None:
            return
        if self.monitor is not None and trip.cause == safety.FORCE_LIMIT:
            self.monitor.wait_processed(self.monitor.samples + 1, 0.5)
        if trip.cause in safety.ESTIMATE_CAUSES:
            self.estimates.wait_processed(self.estimates.estimates, 0.5)

    @contextlib.contextmanager
    def estimate_limits_resting(self) -> Iterator[None]:
        """Backing out relieves the force the estimator still sees in its (lagging) volumes: its
        limit checks rest from the operator's clear to the end of the retraction; the stale
        stream check and the measured force limit do not."""
        est = self.estimates
        before = est.suspended
        est.suspended = True
        try:
            yield
        finally:
            est.suspended = before

    @property
    def peak_n(self) -> float:
        return self.monitor.peak_n if self.monitor is not None else 0.0

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "estimates": self.estimates.estimates,
            "estimate_errors": self.estimates.errors,
            "watchdog_own_stalls": self.watchdog.own_stalls,
            "latch_callback_errors": len(self.latch.callback_errors),
        }
        agreement = self.estimates.agreement
        if agreement is not None:
            out.update(estimates_judged=agreement.judged,
                       estimates_disagreeing=agreement.disagreeing)  # fmt: skip
        m = self.monitor
        if m is not None:
            out.update(wrench_samples=m.samples, wrench_over_limit=m.over_limit,
                       wrench_non_finite=m.non_finite, wrench_stream_faults=m.stream_faults,
                       wrench_errors=m.errors)  # fmt: skip
        return out
