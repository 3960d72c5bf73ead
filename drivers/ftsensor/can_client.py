"""The Net F/T's basic CAN protocol over python-can (socketcan, pcan, virtual, ...).

The box answers each request with one sample, so one thread polls at the configured rate
(deadline-scheduled) and assembles the answer frames. A sample gets the same WrenchSample as over
UDP: rdt_sequence is this client's counter of accepted answers (1, 2, ...), ft_sequence the box's
sample number (16-bit in short data, unwrapped here), counts are in 32-bit count units (short
data times the 16-bit scale factors).

Only data frames with the answer's standard IDs are taken (error, remote, extended and other IDs
are counted `foreign_frames`). The box's sample number must advance (stream.SampleNumberCheck):
an answer with the same number again (replayed or frozen) is counted `repeated_samples` and not
handed on, one that steps back or jumps implausibly is a sequence fault (repeated: a stop). The
stall check runs after every poll on the time since the last accepted answer, so answers that are
rejected (malformed, repeated, faulty) never keep it quiet.
"""

from __future__ import annotations

import threading
import time

import can

from . import codec
from .calibration import Calibration
from .stream import Delivery, FTSensorError, SampleNumberCheck

# the CAN client's own counters, beside Delivery's
CAN_COUNTERS = ("requests", "timeouts", "foreign_frames", "stale_frames", "send_errors")
# the Net F/T samples at up to 7000 Hz internally; a sample number may not advance faster
MAX_BOX_RATE_HZ = 8000.0


class CANClient(Delivery):
    """The Net F/T over CAN: a StreamSource (via Delivery) whose producer is the polling thread.

    Constructing it opens it (the bus and the thread); start() polls, stop() stops polling."""

    def __init__(
        self,
        *,
        calibration: Calibration,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int | None = 500000,
        base_id: int = 1,
        data: str = "long",
        rate_hz: float = 500.0,
        queue_size: int = 20000,
        stale_periods: int = 25,
        answer_timeout_s: float | None = None,
        bus: can.BusABC | None = None,
        max_sequence_jump_s: float = 1.0,
        sequence_faults_stop: int = 3,
    ):
        if data not in ("long", "short"):
            raise ValueError(f"data = {data!r}: must be 'long' or 'short'")
        self.base_id = int(base_id)
        self.where = f"{interface}:{channel} base 0x{self.base_id:x}"
        calibration.check(f"the calibration of the Net F/T on {self.where}")
        self.calibration = calibration
        self.data = data
        self.rate_hz = float(rate_hz)
        super().__init__(
            rate_hz,
            queue_size,
            stale_periods,
            sequence_faults_stop,
            name=f"Net F/T on {self.where}",
            counters=CAN_COUNTERS,
        )
        self.samples = SampleNumberCheck(
            max(MAX_BOX_RATE_HZ, 2 * self.rate_hz),
            max_sequence_jump_s,
            bits=32 if data == "long" else 16,
        )
        # a late answer only delays the next poll; a short timeout would just count it lost
        self.answer_timeout_s = answer_timeout_s or max(0.9 / rate_hz, 0.02)
        if bus is None:
            kwargs = {"interface": interface, "channel": channel}
            if bitrate and interface not in ("virtual",):
                kwargs["bitrate"] = bitrate
            try:
                bus = can.Bus(**kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as e:
                raise FTSensorError(f"CAN bus {interface}:{channel}: {e}") from None
            self._own_bus = True
        else:
            self._own_bus = False
        self.bus = bus
        self._to_si = calibration.to_si
        self._scale = tuple(int(s) for s in calibration.scale_factors)
        self._send_lock = threading.Lock()
        self._streaming = threading.Event()
        self._closing = threading.Event()
        self._first = threading.Event()
        self._answers = 0
        self._sample_last16: int | None = None
        self._sample_unwrapped = 0
        self._thread = threading.Thread(target=self._run, name="netft-can", daemon=True)
        self._thread.start()

    def _send(self, code: int) -> None:
        msg = can.Message(
            arbitration_id=self.base_id, data=codec.can_request(code), is_extended_id=False
        )
        try:
            with self._send_lock:
                self.bus.send(msg)
        except can.CanError as e:
            self.n["send_errors"] += 1
            raise FTSensorError(f"CAN request 0x{code:02x} on {self.where}: {e}") from None

    @property
    def running(self) -> bool:
        return self._streaming.is_set() and not self._closed

    def start(self, timeout_s: float = 1.0) -> None:
        """Poll; an error naming the bus when no answer comes within timeout_s."""
        self._start_timeout_s = timeout_s
        super().start()

    def _start_source(self) -> None:
        timeout_s = self._start_timeout_s
        self._first.clear()
        self._answers = 0
        self._sample_last16 = None
        self.samples.reset()
        self.delivery.reset_stream()
        self._streaming.set()
        if not self._first.wait(timeout_s):
            self._streaming.clear()
            raise FTSensorError(
                f"no CAN answer from the Net F/T on {self.where} within {timeout_s} s: "
                "check the base address (DIP switches), bit rate and that CAN is selected"
            )

    def _stop_source(self) -> None:
        self._streaming.clear()

    def bias(self) -> None:
        self._send(codec.CAN_BIAS)

    def clear_latch(self) -> None:
        self._send(codec.CAN_CLEAR_LATCH)

    def _close_source(self) -> None:
        self._streaming.clear()
        self._closing.set()
        self._thread.join(2.0)
        if self._own_bus:
            self.bus.shutdown()

    def _extra_counters(self) -> dict:
        return {
            "dropped": self.n["timeouts"],
            "lost": self.n["timeouts"],
            "duplicates": self.samples.repeated,
            "repeated_samples": self.samples.repeated,
            "out_of_order": 0,
        }

    # --- the polling thread ----------------------------------------------------------------

    def _run(self) -> None:
        period = 1e9 / self.rate_hz
        code = codec.CAN_LONG if self.data == "long" else codec.CAN_SHORT
        offsets = codec.CAN_LONG_OFFSETS if self.data == "long" else codec.CAN_SHORT_OFFSETS
        deadline = time.monotonic_ns()
        while not self._closing.is_set():
            if not self._streaming.is_set():
                self._streaming.wait(0.05)
                deadline = time.monotonic_ns()
                continue
            try:
                self._send(code)
            except FTSensorError:
                time.sleep(0.01)
                continue
            self.n["requests"] += 1
            frames = self._collect(offsets, time.monotonic() + self.answer_timeout_s)
            if frames is None:
                self.n["timeouts"] += 1
            else:
                self._handle(frames, time.monotonic_ns())
            self.check_stall()  # since the last accepted answer, whatever came
            deadline += period
            now = time.monotonic_ns()
            if deadline < now - 10 * period:  # far behind (a stall): resynchronise, do not burst
                deadline = now
            elif deadline > now:
                time.sleep((deadline - now) / 1e9)

    def _collect(self, offsets, until: float) -> dict[int, bytes] | None:
        """One whole answer: its frames in order, so a late answer's rest is never mixed in."""
        frames: dict[int, bytes] = {}
        while len(frames) < len(offsets):
            left = until - time.monotonic()
            if left <= 0:
                return None
            msg = self.bus.recv(left)
            if msg is None:
                return None
            off = msg.arbitration_id - self.base_id
            if (
                msg.is_extended_id
                or msg.is_error_frame
                or msg.is_remote_frame
                or off not in offsets
            ):
                self.n["foreign_frames"] += 1
                continue
            if off == offsets[0]:
                frames = {}
            elif off != offsets[len(frames)]:
                self.n["stale_frames"] += 1
                continue
            frames[off] = bytes(msg.data)
        return frames

    def _handle(self, frames: dict[int, bytes], t_recv_ns: int) -> None:
        d = self
        try:
            if self.data == "long":
                counts, status, sample = codec.unpack_can_long(frames)
                raw = sample
            else:
                c16, status, raw = codec.unpack_can_short(frames)
                counts = tuple(c * s for c, s in zip(c16, self._scale, strict=True))
        except codec.CodecError:
            d.n["malformed"] += 1
            return
        d.n["received"] += 1
        check = self.samples
        ok = check.accept(raw, t_recv_ns)
        if check.fault is not None:
            d.report_fault("sample number", check.fault, t_recv_ns)
            check.fault = None
        if not ok:
            return
        if self.data == "short":
            if self._sample_last16 is None:
                self._sample_unwrapped = raw
            else:
                self._sample_unwrapped += (raw - self._sample_last16) & 0xFFFF
            self._sample_last16 = raw
            sample = self._sample_unwrapped & 0xFFFFFFFF
        self._answers += 1
        k = self._to_si
        wrench = tuple(c * f for c, f in zip(counts, k, strict=True))
        d.deliver(t_recv_ns, self._answers & 0xFFFFFFFF, sample, status, counts, wrench)
        self._first.set()
