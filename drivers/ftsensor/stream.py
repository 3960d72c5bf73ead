"""What both transports share: the sample type, sequence accounting and delivery.

Delivery runs in the transport's receive thread and never blocks on a consumer: listeners run at
once (the safety check), the queue is bounded and an overflow is counted, never waited for.

A sequence number that no real stream can produce (a forward jump far beyond any loss burst, a
step back past the reorder history) is a fault: counted, reported to the fault listeners, and the
record is not handed on, so one bogus record can never take the stream over. Faults that repeat
(`faults_to_stop` within the stale period) are reported with `stop` set: the safety path trips.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

from drivers.source import SourceError, StreamSource
from drivers.timing import ClockFit

from .codec import STATUS_ERROR, STATUS_LATCHED, STATUS_SATURATION

# a fitted time further from its receive time than these is no send time (a fit a few ms
# ahead is only a poor one: a buffered box's first datagrams, before the rate is learned)
MAX_RECORD_AGE_NS = 10_000_000_000
MAX_RECORD_AHEAD_NS = 1_000_000_000

# the Net F/T's own counters, beside the common ones (drivers.source.COMMON_COUNTERS)
NETFT_COUNTERS = (
    "saturated",
    "latched",
    "errors",
    "sequence_faults",
    "fault_stops",
    "resyncs",
    "clock_errors",
)


class FTSensorError(SourceError):
    """The force sensor cannot deliver: no data, a bad answer, a closed transport."""


class WrenchSample(NamedTuple):
    t_ns: int  # de-jittered host time (ClockFit of t_recv_ns against ft_sequence)
    t_recv_ns: int  # host receive time, time.monotonic_ns()
    rdt_sequence: int
    ft_sequence: int
    status: int  # uint32 status word
    counts: tuple  # 6 ints Fx..Tz
    wrench: tuple  # 6 floats, SI (N, N·m), sensor frame, no software processing


class SequenceTracker:
    """rdt_sequence accounting with the 2^32 wrap.

    A gap adds to `lost`; a record from inside a recent gap arrives late and is counted
    `out_of_order` (and leaves `lost`, since it was not lost); any other repeat is a duplicate.
    Late and repeated records are dropped: the stream handed on is strictly increasing.

    Implausible numbers are faults (`faults`, the last one in `fault`), never accepted:
    - a forward jump of more than `max_jump` records plus twice what the time since the last
      accepted record could hold at `period_ns` (a real gap is lost records, and records are
      only lost as fast as the box sends them; the factor 2 covers a box faster than configured);
      None: no forward bound;
    - a step back of more than `history` records (older than any late record can be).
    The tracker does not move on a fault, so the real stream goes on being accepted. Only when
    `resync_after` faulting records in a row are consecutive among themselves, with no accepted
    record between them (the box's counter really jumped, e.g. a restarted box), does it follow
    the new numbering (`resyncs`); those faults have long tripped the stop by then.
    """

    def __init__(
        self,
        history: int = 4096,
        max_jump: int | None = None,
        period_ns: float | None = None,
        resync_after: int = 16,
    ):
        self.history = history
        self.max_jump = max_jump
        self.period_ns = period_ns
        self.resync_after = max(2, int(resync_after))
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None
        self.last_t_ns: int | None = None
        self.missing: deque[int] = deque()
        self._missing_set: set[int] = set()
        self.lost = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.accepted = 0
        self.faults = 0
        self.resyncs = 0
        self.fault: dict | None = None  # the latest fault (or resync), for the caller to report
        self._run_last: int | None = None  # consecutive faulting records: the newest, and how many
        self._run = 0

    def bound(self, t_ns: int | None) -> int | None:
        """The largest plausible forward jump for a record received at t_ns."""
        if self.max_jump is None:
            return None
        b = self.max_jump
        if self.period_ns and t_ns is not None and self.last_t_ns is not None:
            b += int(2 * max(0, t_ns - self.last_t_ns) / self.period_ns)
        return b

    def accept(self, seq: int, t_ns: int | None = None) -> bool:
        """True when seq is the next new record (to be handed on); t_ns: its receive time."""
        last = self.last
        if last is None:
            self.last = seq
            self.last_t_ns = t_ns
            self.accepted += 1
            return True
        diff = (seq - last) & 0xFFFFFFFF
        if diff >= 1 << 31:
            diff -= 1 << 32
        if diff == 1:
            self.last = seq
            self.last_t_ns = t_ns
            self.accepted += 1
            self._run = 0
            return True
        if diff > 1:
            bound = self.bound(t_ns) if self.max_jump is not None else None
            if bound is not None and diff > bound:
                return self._fault(
                    seq, diff, t_ns, f"{diff} records ahead (plausible: at most {bound})"
                )
            self._run = 0
            self.lost += diff - 1
            if diff - 1 <= self.history:
                for k in range(1, diff):
                    m = (last + k) & 0xFFFFFFFF
                    self.missing.append(m)
                    self._missing_set.add(m)
                while len(self.missing) > self.history:
                    self._missing_set.discard(self.missing.popleft())
            self.last = seq
            self.last_t_ns = t_ns
            self.accepted += 1
            return True
        if diff < -self.history:
            return self._fault(
                seq, diff, t_ns, f"{-diff} records behind (reorder history {self.history})"
            )
        if diff < 0 and seq in self._missing_set:
            self._missing_set.discard(seq)
            self.lost -= 1
            self.out_of_order += 1
        else:
            self.duplicates += 1
        return False

    def _fault(self, seq: int, diff: int, t_ns: int | None, why: str) -> bool:
        last = self.last
        run_last = self._run_last
        self._run = (
            self._run + 1 if run_last is not None and seq == (run_last + 1) & 0xFFFFFFFF else 1
        )
        self._run_last = seq
        info = {"number": seq, "rdt_sequence": seq, "last": last, "diff": diff, "why": why}
        if self._run >= self.resync_after:
            # a consistent new numbering: follow it (the records between are not "lost")
            self.resyncs += 1
            self.missing.clear()
            self._missing_set.clear()
            self.last = seq
            self.last_t_ns = t_ns
            self.accepted += 1
            self._run = 0
            self.fault = {**info, "resync": True}
            return True
        self.faults += 1
        self.fault = {**info, "resync": False}
        return False


class SampleNumberCheck:
    """The box's own sample counter (CAN answers): it must advance, and no faster than it can.

    A repeat (the same sample number again: a replayed or frozen answer, or a poll faster than
    the box samples) is counted `repeated` and not handed on, so a box that keeps answering with
    the same reading is a stall, not a live stream. A step back, or a jump of more than
    `max_jump_s` seconds' worth at `max_rate_hz` beyond twice what the time since the last
    accepted sample holds, is a fault (`faults`, the last one in `fault`); the check does not move,
    and follows a new numbering only after `resync_after` faulting samples in a row that advance
    plausibly among themselves (as SequenceTracker). `bits`: the counter's width (32 long, 16
    short data).
    """

    def __init__(
        self,
        max_rate_hz: float,
        max_jump_s: float = 1.0,
        bits: int = 32,
        resync_after: int = 16,
    ):
        self.max_rate_hz = float(max_rate_hz)
        self.max_jump = max(1, int(max_rate_hz * max_jump_s))
        self.bits = int(bits)
        self._mask = (1 << self.bits) - 1
        self._half = 1 << (self.bits - 1)
        self.resync_after = max(2, int(resync_after))
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None
        self.last_t_ns: int | None = None
        self.repeated = 0
        self.faults = 0
        self.resyncs = 0
        self.fault: dict | None = None
        self._run_last: tuple[int, int | None] | None = None
        self._run = 0

    def _diff(self, a: int, b: int) -> int:
        d = (a - b) & self._mask
        return d - (1 << self.bits) if d >= self._half else d

    def bound(self, t_ns: int | None, since: int | None) -> int:
        b = self.max_jump
        if t_ns is not None and since is not None:
            b += int(2 * max(0, t_ns - since) * self.max_rate_hz / 1e9)
        return min(b, self._half - 1)

    def accept(self, sample: int, t_ns: int | None = None) -> bool:
        last = self.last
        if last is None:
            self.last, self.last_t_ns = sample, t_ns
            return True
        diff = self._diff(sample, last)
        if diff == 0:
            self.repeated += 1
            return False
        bound = self.bound(t_ns, self.last_t_ns)
        if 0 < diff <= bound:
            self.last, self.last_t_ns = sample, t_ns
            self._run = 0
            return True
        why = f"{-diff} behind" if diff < 0 else f"{diff} ahead (plausible: at most {bound})"
        run = self._run_last
        consistent = run is not None and 0 < self._diff(sample, run[0]) <= self.bound(t_ns, run[1])
        self._run = self._run + 1 if consistent else 1
        self._run_last = (sample, t_ns)
        info = {"number": sample, "ft_sequence": sample, "last": last, "diff": diff, "why": why}
        if self._run >= self.resync_after:
            self.resyncs += 1
            self.last, self.last_t_ns = sample, t_ns
            self._run = 0
            self.fault = {**info, "resync": True}
            return True
        self.faults += 1
        self.fault = {**info, "resync": False}
        return False


class Delivery(StreamSource):
    """The Net F/T's StreamSource (both transports subclass it): time-stamps each accepted record
    (ClockFit of t_recv_ns against ft_sequence), counts its status bits, reports sequence faults
    and judges stalls; the queue (drop_newest: what is queued is never rewritten), listeners and
    counters are the StreamSource's."""

    __slots__ = ("faults_to_stop", "clock", "_fault_times", "last_ft_sequence", "last_status")

    def __init__(
        self,
        rate_hz: float,
        queue_size: int,
        stale_periods: int,
        faults_to_stop: int = 3,
        *,
        name: str = "Net F/T",
        counters: tuple[str, ...] = (),
    ):
        period_ns = 1e9 / rate_hz
        super().__init__(
            name=name,
            queue_size=queue_size,
            overflow="drop_newest",
            counters=(*NETFT_COUNTERS, *counters),
            stale_ns=int(stale_periods * period_ns),
            period_ns=period_ns,
        )
        self.faults_to_stop = max(1, int(faults_to_stop))
        # refit about every 100 ms of stream: the fit cost per record stays flat at any rate
        self.clock = ClockFit(period_ns, wrap_bits=32, refit_every=max(16, int(rate_hz / 10)))
        self._fault_times: deque[int] = deque(maxlen=self.faults_to_stop)
        self.last_ft_sequence: int | None = None
        self.last_status = 0

    @property
    def delivery(self) -> Delivery:
        """The client itself (the name the transports' code and tests have always used)."""
        return self

    def deliver(self, t_recv_ns: int, rdt_seq: int, ft_seq: int, status: int, counts, wrench):
        """Hand on one accepted record (receive thread)."""
        if self.stalled:
            self._end_stall(t_recv_ns)
        try:
            t_ns = self.clock.update(ft_seq, t_recv_ns)
            if not t_recv_ns - MAX_RECORD_AGE_NS <= t_ns <= t_recv_ns + MAX_RECORD_AHEAD_NS:
                raise ValueError(f"fitted time {t_ns} for a record received at {t_recv_ns}")
            t_ns = min(t_ns, t_recv_ns)  # sent after it was received: never closer to the truth
        except Exception:  # noqa: BLE001 - the fit only dates records: it never keeps one from
            self.n["clock_errors"] += 1  # the force limit; counted, and the fit starts over
            self.clock.reset()
            t_ns = t_recv_ns
        s = WrenchSample(t_ns, t_recv_ns, rdt_seq, ft_seq, status, counts, wrench)
        self.last_t_recv_ns = t_recv_ns
        self.last_ft_sequence = ft_seq
        if status:
            n = self.n
            self.last_status = status
            if status & STATUS_SATURATION:
                n["saturated"] += 1
            if status & STATUS_LATCHED:
                n["latched"] += 1
            if status & ~(STATUS_ERROR | STATUS_LATCHED) & 0xFFFFFFFF:
                n["errors"] += 1
        else:
            self.last_status = 0
        return self._deliver(s)

    def report_fault(self, what: str, info: dict, t_ns: int) -> dict:
        """A sequence fault (receive thread): counted, kept, handed to the fault listeners.

        `stop` is set when this is the faults_to_stop-th within the stale period: the stream
        cannot be trusted, the safety path trips. A resync (info["resync"]) is reported too (kind
        "resync"), never a stop by itself.
        """
        n = self.n
        head = f"{what} {info['number']}"
        if info.get("resync"):
            n["resyncs"] += 1
            detail = (
                f"{head}: resynchronised after {n['sequence_faults']} sequence faults "
                f"(last accepted {info['last']})"
            )
            ev = {**info, "kind": "resync", "t_ns": t_ns, "stop": False, "detail": detail}
        else:
            n["sequence_faults"] += 1
            times = self._fault_times
            times.append(t_ns)
            stop = len(times) >= self.faults_to_stop and t_ns - times[0] <= self.stale_ns
            detail = f"{head}: {info['why']}, last accepted {info['last']}"
            if stop:
                n["fault_stops"] += 1
                span_ms = (t_ns - times[0]) / 1e6
                detail += f"; {len(times)} sequence faults within {span_ms:.1f} ms: stream fault"
            ev = {**info, "kind": "sequence", "t_ns": t_ns, "stop": stop, "detail": detail}
        self._fault(ev)
        return ev

    def _stall_detail(self) -> dict:
        return {"last_ft_sequence": self.last_ft_sequence}

    def reset_stream(self) -> None:
        """A new stream (after start): no stall open across the restart."""
        self._reset_stall()
        self._fault_times.clear()
