"""The live estimation service: volumes in from the bus, one estimate out per loop iteration.

Each iteration drains every volume queued now and pushes them into the estimator (cheap per-frame
preprocessing; the estimator keeps its p-window), then runs ONE estimate on the newest window (the
expensive part) and publishes it. A service that falls behind therefore never builds a backlog: it
estimates the newest window and counts the volumes it skipped. Nothing queues without bound: the
volume subscriber's RCVHWM and the publisher's high-water mark cap what waits in ZeroMQ (volumes
beyond them are dropped by ZeroMQ and show up as sequence gaps), a drain keeps only the newest
`history` volumes, and a drain whose newest volume is old goes on taking the volumes still in
flight behind the RCVHWM (BACKLOG_AGE_NS), so a slow estimator's latency stays one estimate's
time instead of growing to the publisher's whole queue.

Estimator protocol (duck-typed; the real one is `inference.runtime.StreamingEstimator`):

    model_name: str        shown in every estimate
    history: int           p, volumes per window
    horizon: int           f, frames ahead the estimate refers to (0: the newest volume's time)
    push(data: np.ndarray, frame_index: int, t_ns: int) -> None
                           preprocess one raw volume into the window (cheap)
    ready() -> bool        True once a full window is held
    estimate() -> float    force (N) for the newest window (expensive)

A volume whose header's `experiment` differs from the one before (the session's next
experiment begins its approach) resets the estimator first, so no window or recurrent state
carries over from one experiment to the next (`experiment_resets` in the stats).

Only the last `history` volumes of a drained batch are pushed: older ones would leave the window
before the estimate and cannot change them (they still count as received and skipped).

Input never stops the service: the volume subscriber checks every message (rig.bus
decode_message: exact part count, header fields and types, dtype, shape, payload length) and,
given `volume_shape`/`volume_dtype` (`rig serve` passes `[oct] shape`, uint16), refuses any other
volume shape or dtype before the estimator sees it, with each message part bounded to one
volume's size. A volume the estimator itself refuses (its push or the estimate raises, or the
estimate is not finite) is dropped and its window reset. Rejects are counted by reason
(`rejected` in the stats and the status lines; one log line per second at most, with the number
of others since).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from rig.bus import MAX_HEADER_BYTES, Publisher, Subscriber, estimate_header

VOLUME_DTYPE = np.dtype("<u2")  # what drivers.oct delivers and rig.session publishes
REJECT_LOG_INTERVAL_S = 1.0
# A drain that empties the queue while its newest volume was published more than BACKLOG_AGE_NS
# ago is behind: the volumes after it still wait in ZeroMQ (the publisher's queue, the TCP
# buffers) and refill the RCVHWM-bounded queue within a fraction of a millisecond, so the drain
# waits up to BACKLOG_POLL_MS for each. Without it a slow estimator drains a few volumes per
# estimate and the backlog grows to the publisher's high-water mark (seconds of latency).
BACKLOG_AGE_NS = 50_000_000  # three periods at 60 Hz
BACKLOG_POLL_MS = 2


class Estimator(Protocol):
    model_name: str
    history: int
    horizon: int

    def push(self, data: np.ndarray, frame_index: int, t_ns: int) -> None: ...

    def ready(self) -> bool: ...

    def estimate(self) -> float: ...


def percentiles_ms(values_ns, qs=(50, 99)) -> dict[str, float]:
    """Percentiles in ms of a sequence of ns values ({} when empty)."""
    if not len(values_ns):
        return {}
    p = np.percentile(np.asarray(values_ns, dtype=np.float64), qs) / 1e6
    return {f"p{q}": float(v) for q, v in zip(qs, p, strict=True)}


class EstimateService:
    """Subscribes to `volume` on `bus_in`, publishes `estimate` on `bus_out`.

    `bus_in` is an endpoint to connect to (or a ready Subscriber on the `volume` topic); `bus_out`
    an endpoint to bind (or a ready Publisher). `rcvhwm` bounds the volumes queued in ZeroMQ.
    `volume_shape` (and `volume_dtype`, default uint16) is the only volume accepted; None takes
    any shape the header and payload agree on.
    """

    def __init__(
        self,
        estimator: Estimator,
        bus_in: str | Subscriber,
        bus_out: str | Publisher,
        status_interval_s: float = 5.0,
        rcvhwm: int = 8,
        hwm: int = 32,
        log: Callable[[str], None] | None = None,
        volume_shape: tuple[int, ...] | None = None,
        volume_dtype: Any = None,
    ):
        for name in ("model_name", "history", "horizon", "push", "ready", "estimate"):
            if not hasattr(estimator, name):
                raise TypeError(
                    f"estimator {type(estimator).__name__} has no {name!r} (see rig.serve)"
                )
        if int(estimator.history) < 1:
            raise ValueError(f"estimator history = {estimator.history!r}: must be >= 1")
        self.estimator = estimator
        self.rcvhwm = int(rcvhwm)
        self._drain_cap = 100_000  # bounds one iteration's drain if the publisher outruns it
        self._own_in = isinstance(bus_in, str)
        self._own_out = isinstance(bus_out, str)
        self.volume_shape = None if volume_shape is None else tuple(int(n) for n in volume_shape)
        self.volume_dtype = np.dtype(volume_dtype if volume_dtype is not None else VOLUME_DTYPE)
        expect, max_part = None, None
        if self.volume_shape is not None:
            expect = {"volume": (self.volume_shape, self.volume_dtype)}
            volume_bytes = (
                int(np.prod(self.volume_shape, dtype=np.int64)) * self.volume_dtype.itemsize
            )
            max_part = max(volume_bytes, MAX_HEADER_BYTES) + 1024
        if self._own_in:
            self.sub = Subscriber(
                bus_in, ["volume"], hwm=self.rcvhwm, expect=expect, max_msg_bytes=max_part
            )
        else:
            self.sub = bus_in
            if expect is not None:
                self.sub.expect.update(expect)
        self.pub = Publisher(bus_out, hwm=hwm) if self._own_out else bus_out
        self.status_interval_s = float(status_interval_s)
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.seq = 0
        self.volumes = 0  # volumes received
        self.pushed = 0
        self.experiment: int | None = None  # the experiment of the newest volume (its header)
        self.experiment_resets = 0  # estimator resets because the experiment changed
        self.skipped = 0  # volumes received but not the newest of any estimate
        self.pending = 0  # received since the last estimate
        self.warmup = 0  # received while the estimator's window was not yet full
        self.max_batch = 0  # largest number of volumes drained in one iteration
        self.compute_ns: deque[int] = deque(maxlen=4096)
        self.latency_ns: deque[int] = deque(maxlen=4096)
        self._interval: dict[str, Any] = self._new_interval()
        self.refused = 0  # volumes the estimator refused (push or estimate raised, non-finite)
        self.last_reject: str | None = None
        self._reject_logged_t = -float("inf")
        self._reject_logged_n = 0
        self._sub_rejects_seen = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @staticmethod
    def _new_interval() -> dict[str, Any]:
        return {"t0": time.monotonic(), "volumes": 0, "estimates": 0, "skipped": 0, "lat": []}

    @property
    def rejects(self) -> dict[str, int]:
        """Rejected volume messages by reason: the subscriber's (rig.bus REJECT_REASONS) and
        `estimator` (its push or estimate raised, or the estimate was not finite)."""
        out = dict(getattr(self.sub, "rejects", {}))
        if self.refused:
            out["estimator"] = self.refused
        return out

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())

    def _note_rejects(self) -> None:
        """One log line per REJECT_LOG_INTERVAL_S at most, with the count since the last one."""
        seen = getattr(self.sub, "malformed", 0)
        if seen != self._sub_rejects_seen:
            self._sub_rejects_seen = seen
            self.last_reject = getattr(self.sub, "last_error", None)
        n = self.rejected
        if n == self._reject_logged_n:
            return
        now = time.monotonic()
        if now - self._reject_logged_t < REJECT_LOG_INTERVAL_S:
            return
        new = n - self._reject_logged_n
        self.log(f"serve: rejected {new} volume message{'s' * (new != 1)} (last: "
                 f"{self.last_reject}); total {n} {self._reasons_text()}")  # fmt: skip
        self._reject_logged_t, self._reject_logged_n = now, n

    def _reasons_text(self) -> str:
        r = self.rejects
        return "(" + ", ".join(f"{k} {v}" for k, v in sorted(r.items())) + ")" if r else ""

    @staticmethod
    def _behind(header: dict) -> bool:
        """The newest volume drained was published long ago: more wait in ZeroMQ's queues."""
        t_pub = header.get("t_pub_ns", header.get("t_ns"))
        return isinstance(t_pub, int) and time.monotonic_ns() - t_pub > BACKLOG_AGE_NS

    def step(self, timeout_ms: int = 100) -> dict | None:
        """One iteration: wait for volumes, drain, push, estimate once; the estimate header or None."""
        first = self.sub.recv(timeout_ms)
        if first is None:
            self._note_rejects()
            self._maybe_status()
            return None
        # Only the newest `history` volumes are kept: a bounded window, however far behind we are.
        batch: deque = deque(maxlen=int(self.estimator.history))
        n = 0
        msg = first
        while msg is not None and n < self._drain_cap:
            if msg.topic == "volume" and msg.array is not None:
                batch.append(msg)
                n += 1
            msg = self.sub.recv(0)
            if msg is None and batch and self._behind(batch[-1].header):
                msg = self.sub.recv(BACKLOG_POLL_MS)
        self._note_rejects()
        if not n:
            return None
        self.volumes += n
        self._interval["volumes"] += n
        self.max_batch = max(self.max_batch, n)
        self.pending += n
        pushed = None
        for m in batch:
            experiment = m.header.get("experiment")
            if experiment != self.experiment:  # a new experiment: no window or state carries over
                self.experiment = experiment
                reset = getattr(self.estimator, "reset", None)
                if callable(reset):
                    reset()
                    self.experiment_resets += 1
            try:
                self.estimator.push(m.array, m.header["frame_index"], m.header["t_ns"])
            except Exception as e:  # this volume is refused, the service goes on
                self._refuse(m, e)
                continue
            self.pushed += 1
            pushed = m
        if pushed is None:  # every volume of the batch was refused
            self._maybe_status()
            return None
        if not self.estimator.ready():
            # volumes that fill the window are not skipped ones
            self.warmup += self.pending
            self.pending = 0
            self._maybe_status()
            return None
        newest = pushed.header
        t0 = time.monotonic_ns()
        try:
            force = float(self.estimator.estimate())
            if not math.isfinite(force):
                raise ValueError(f"estimate {force} is not a finite force")
        except Exception as e:  # the newest window is refused (its volume counted), not the service
            self._refuse(pushed, e)
            self.skipped += self.pending
            self._interval["skipped"] += self.pending
            self.pending = 0
            self._maybe_status()
            return None
        t1 = time.monotonic_ns()
        skipped = self.pending - 1
        self.pending = 0
        self.skipped += skipped
        self._interval["skipped"] += skipped
        volume_pub = int(newest.get("t_pub_ns", newest["t_ns"]))
        header = estimate_header(
            seq=self.seq,
            t_ns=newest["t_ns"],
            frame_index=newest["frame_index"],
            horizon=self.estimator.horizon,
            force=force,
            latency_ns=0,
            model=self.estimator.model_name,
            skipped=skipped,
        )
        # the latency ends at the publish itself: set it as late as possible
        header["latency_ns"] = time.monotonic_ns() - volume_pub
        header["compute_ns"] = t1 - t0
        sent = self.pub.publish("estimate", header)
        self.seq += 1
        self.compute_ns.append(t1 - t0)
        self.latency_ns.append(header["latency_ns"])
        self._interval["estimates"] += 1
        self._interval["lat"].append(header["latency_ns"])
        self._maybe_status()
        return sent

    def _refuse(self, m, e: Exception) -> None:
        self.refused += 1
        self.pending -= 1  # neither estimated nor skipped: counted in rejected
        self.last_reject = (
            f"frame_index {m.header.get('frame_index')}: estimator refused it "
            f"({type(e).__name__}: {str(e)[:120]})"
        )
        reset = getattr(self.estimator, "reset", None)
        if callable(reset):  # a failed push may leave a half-updated window
            reset()
        self._note_rejects()

    def stats(self) -> dict:
        return {
            "model": self.estimator.model_name,
            "volumes": self.volumes,
            "estimates": self.seq,
            "skipped": self.skipped,
            "warmup": self.warmup,
            "rejected": self.rejects,
            "gaps": self.sub.gaps.get("volume", 0),
            "reconnects": getattr(self.sub, "reconnects", 0),  # a part over one volume's size
            "max_batch": self.max_batch,
            "experiment_resets": self.experiment_resets,
            "latency_ms": percentiles_ms(self.latency_ns),
            "compute_ms": percentiles_ms(self.compute_ns),
        }

    def status_line(self) -> str:
        iv = self._interval
        dt = max(time.monotonic() - iv["t0"], 1e-9)
        lat = percentiles_ms(iv["lat"], (50, 99))
        lat_txt = f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms" if lat else "latency -"
        return (
            f"serve [{self.estimator.model_name}]: volumes {iv['volumes'] / dt:.1f} Hz, "
            f"estimates {iv['estimates'] / dt:.1f} Hz, skipped {iv['skipped']} "
            f"(total {self.skipped}), gaps {self.sub.gaps.get('volume', 0)}, "
            f"rejected {self.rejected}{' ' if self.rejected else ''}{self._reasons_text()}, "
            f"{lat_txt}"
        )

    def _maybe_status(self) -> None:
        if self.status_interval_s <= 0:
            return
        if time.monotonic() - self._interval["t0"] >= self.status_interval_s:
            self.log(self.status_line())
            self._interval = self._new_interval()

    def run(self, stop: threading.Event | None = None) -> None:
        """Loop until `stop` (or close()) is set."""
        stop = stop or self._stop
        while not stop.is_set() and not self._stop.is_set():
            self.step(timeout_ms=50)

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as e:  # surfaced by close() / .error, never lost silently
            self.error = e
            self.log(f"serve: stopped by {type(e).__name__}: {e}")

    def start(self) -> EstimateService:
        """Run the loop in a background thread (stop it with close())."""
        self._thread = threading.Thread(
            target=self._run_guarded, name="estimate-service", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        if self._own_in:
            self.sub.close()
        if self._own_out:
            self.pub.close()

    def __enter__(self) -> EstimateService:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
