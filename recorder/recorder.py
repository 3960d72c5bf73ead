"""The recorder: producer threads hand samples over, one writer thread owns the experiment file.

Producers (receive threads, the executor) call `put_*`, which never blocks: each stream has its
own bounded queue, and a full queue drops the sample and counts it. The writer thread drains the
queues, counts gaps in the device counters (Net F/T `rdt_sequence`, OCT frame index), labels each
volume from the wrench stream (`recorder.sync.Labeler`; a volume is written together with its
label once the wrench stream has passed its time), writes events, and stores the counters in the
file about once a second. `close(status)` writes everything already received, then closes the file.

Counters per stream: received (accepted by put), dropped (queue full or after close), written,
rejected (bad input the writer refused, recorded as an `error` event), gaps (missing counter
values seen in what was received: Net F/T `rdt_sequence`, OCT frame index, the estimator's `seq`),
gap_events; labels: valid, invalid, repeated (of the invalid: volumes whose payload repeats the
one before it, `repeated` > 0 on a drivers.oct.stream.StreamVolume: a frozen picture does not
show the force at its time, so its label is NaN and not valid, however good the wrench stream).

    Recorder(writer, *, wrench_period_ns=2_000_000, queue_size=4096, label_latency_ns=50_000_000,
             on_error=None)
        .start(); .put_volume(volume); .put_wrench(sample, tip, wrench=None)
        .put_pose(t_ns, pose, target); .put_event(t_ns, kind, detail)
        .put_estimate(header, t_recv_ns)   (the bus `estimate` header: seq, t_ns, frame_index,
                                            horizon, force, latency_ns)
        .counters -> dict;  .close(status) -> dict (final counters)
        .write_error -> None, or the reason a write failed ("No space left on device")

A write error (recorder.writer.WriteError: a full disk, an I/O error) ends the writing at once:
`on_error(err)` is called from the writer thread (the session stops the hexapod there), every
later sample is refused and counted as dropped, and close() finishes the file with the status
"aborted: write error: <reason>" as far as the disk allows (ExperimentWriter.close). The final
counters then count as `written` only the rows the file kept, and as `lost` the rest.
    `volume` has frame_index, t_ns, t_recv_ns, data (drivers.oct.Volume); `sample` has t_ns,
    t_recv_ns, rdt_sequence, ft_sequence, status, counts, wrench (drivers.ftsensor.WrenchSample).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from recorder.sync import Labeler
from recorder.writer import ExperimentWriter, WriteError, WriterError, check_int

MAX_GAP_EVENTS = 100  # per stream; further gaps are only counted
_NAN3 = np.full(3, np.nan, np.float32)  # the vector of a label that is not valid


class Recorder:
    def __init__(
        self,
        writer: ExperimentWriter,
        *,
        wrench_period_ns: float = 2_000_000,
        queue_size: int = 4096,
        label_latency_ns: int = 50_000_000,
        counters_interval_s: float = 1.0,
        on_error: Callable[[WriteError], Any] | None = None,
    ):
        self.writer = writer
        self.on_error = on_error
        self.write_error: str | None = None
        self._queues = {
            s: queue.Queue(maxsize=queue_size)
            for s in ("volume", "wrench", "pose", "estimate", "event")
        }
        self._counts = {
            s: {"received": 0, "dropped": 0, "written": 0, "rejected": 0} for s in self._queues
        }
        for s in ("volume", "wrench", "estimate"):
            self._counts[s].update(gaps=0, gap_events=0)
        self._labels = {"valid": 0, "invalid": 0, "repeated": 0}
        self._last_seq: dict[str, int | None] = {"volume": None, "wrench": None, "estimate": None}
        self._labeler = Labeler(wrench_period_ns, latency_ns=label_latency_ns)
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._lock = threading.Lock()  # guards counters between producers and the writer
        self._thread: threading.Thread | None = None
        self._counters_interval_s = counters_interval_s
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ producers (any thread)
    def _put(self, stream: str, item: Any) -> bool:
        if self._closing.is_set() or self.write_error is not None:
            with self._lock:
                self._counts[stream]["dropped"] += 1
            return False
        try:
            self._queues[stream].put_nowait(item)
        except queue.Full:
            with self._lock:
                self._counts[stream]["dropped"] += 1
            return False
        with self._lock:
            self._counts[stream]["received"] += 1
        self._wake.set()
        return True

    def put_volume(self, volume: Any) -> bool:
        return self._put("volume", volume)

    def put_wrench(self, sample: Any, tip, wrench=None) -> bool:
        """`wrench`: the processed (bias- and gravity-free) sensor-frame wrench; default raw."""
        return self._put("wrench", (sample, tip, sample.wrench if wrench is None else wrench))

    def put_pose(self, t_ns: int, pose, target) -> bool:
        return self._put("pose", (t_ns, pose, target))

    def put_event(self, t_ns: int, kind: str, detail: str = "") -> bool:
        return self._put("event", (t_ns, kind, detail))

    def put_estimate(self, header: dict, t_recv_ns: int) -> bool:
        """An `estimate` message's header (docs/design.md, The bus) and when this process received it."""
        return self._put("estimate", (header, t_recv_ns))

    @property
    def counters(self) -> dict:
        with self._lock:
            out = {s: dict(c) for s, c in self._counts.items()}
        out["labels"] = dict(self._labels)
        return out

    # ------------------------------------------------------------------ writer thread
    def start(self) -> Recorder:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
            self._thread.start()
        return self

    def _count(self, stream: str, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[stream][key] += n

    def _gap(self, stream: str, seq: int, t_ns: int, modulo: int | None) -> None:
        last = self._last_seq[stream]
        self._last_seq[stream] = seq
        if last is None:
            return
        step = seq - last
        if modulo:
            step %= modulo
        if step > 1:
            self._count(stream, "gaps", step - 1)
            if self._counts[stream]["gap_events"] < MAX_GAP_EVENTS:
                self._count(stream, "gap_events")
                self._write_event(t_ns, "gap", f"{stream}: {step - 1} missing after {last}")

    def _write_event(self, t_ns: int, kind: str, detail: str) -> None:
        try:
            self.writer.event(t_ns, kind, detail)
            self._count("event", "written")
        except WriterError as e:
            self._count("event", "rejected")
            self.writer.event(time.monotonic_ns(), "error", f"event refused: {e}")

    def _reject(self, stream: str, err: Exception) -> None:
        self._count(stream, "rejected")
        self._write_event(time.monotonic_ns(), "error", f"{stream} refused: {err}")

    def _drain(self, stream: str) -> list:
        q = self._queues[stream]
        items = []
        while True:
            try:
                items.append(q.get_nowait())
            except queue.Empty:
                return items

    def _process(self, now_ns: int | None) -> int:
        w = self.writer
        n = 0
        for sample, tip, wrench in self._drain("wrench"):
            n += 1
            try:
                w.append_wrench(
                    sample.t_ns, sample.t_recv_ns, sample.rdt_sequence, sample.ft_sequence,
                    sample.status, sample.counts, wrench, tip,
                )  # fmt: skip
            except (WriterError, TypeError, ValueError, AttributeError) as e:
                self._reject("wrench", e)
                continue
            self._count("wrench", "written")
            self._gap("wrench", int(sample.rdt_sequence), int(sample.t_ns), 1 << 32)
            self._labeler.add_wrench(sample.t_ns, tip)
        for v in self._drain("volume"):
            n += 1
            try:
                if tuple(np.shape(v.data)) != w.volume_shape or v.data.dtype != np.uint16:
                    raise WriterError(
                        f"oct/volume: shape {np.shape(v.data)} dtype {v.data.dtype}, expected "
                        f"{w.volume_shape} uint16"
                    )
                for name in ("frame_index", "t_ns", "t_recv_ns"):  # appended later, untried
                    check_int(f"oct/{name}", getattr(v, name))
            except (WriterError, TypeError, ValueError, AttributeError) as e:
                self._reject("volume", e)
                continue
            self._gap("volume", int(v.frame_index), int(v.t_ns), None)
            self._labeler.add_volume(v.t_ns, v)
        for t_ns, pose, target in self._drain("pose"):
            n += 1
            try:
                w.append_pose(t_ns, pose, target)
                self._count("pose", "written")
            except (WriterError, TypeError, ValueError) as e:
                self._reject("pose", e)
        for h, t_recv in self._drain("estimate"):
            n += 1
            try:
                w.append_estimate(
                    h["seq"], h["t_ns"], h["frame_index"], h.get("horizon", 0), h["force"],
                    h.get("latency_ns", -1), t_recv,
                )  # fmt: skip
            except (WriterError, TypeError, ValueError, KeyError) as e:
                self._reject("estimate", e)
                continue
            self._count("estimate", "written")
            self._gap("estimate", int(h["seq"]), int(t_recv), None)
        for t_ns, kind, detail in self._drain("event"):
            n += 1
            self._write_event(t_ns, kind, detail)
        ready = self._labeler.ready(now_ns) if now_ns is not None else self._labeler.finish()
        for v, mag, vec, valid in ready:
            if getattr(v, "repeated", 0):  # only a StreamVolume says so; others never repeat
                mag, vec, valid = float("nan"), _NAN3, False
                self._labels["repeated"] += 1
            w.append_volume(v.frame_index, v.t_ns, v.t_recv_ns, v.data)
            w.append_label(mag, vec, valid)
            self._count("volume", "written")
            self._labels["valid" if valid else "invalid"] += 1
        return n

    def _run(self) -> None:
        last_counters = time.monotonic()
        try:
            while not self._closing.is_set():
                self._wake.wait(0.05)
                self._wake.clear()
                self._process(time.monotonic_ns())
                self.writer.maybe_flush()
                if time.monotonic() - last_counters >= self._counters_interval_s:
                    self.writer.set_counters(self.counters)
                    last_counters = time.monotonic()
            # closing: producers are refused now; drain what was accepted, then label the rest
            while self._process(time.monotonic_ns()):
                pass
            self._process(None)
        except WriteError as e:
            self._write_failed(e)
        except BaseException as e:  # the file is closed with status aborted by close()
            self.error = e

    def _write_failed(self, e: WriteError) -> None:
        """The first write error: nothing more goes to the writer; whoever listens is told."""
        self.error = e
        self.write_error = e.reason  # producers are refused from here on
        if self.on_error is not None:  # first: the session stops the motion in there
            try:
                self.on_error(e)
            except Exception:  # the listener's failure must not hide the write error
                pass
        for stream in self._queues:  # what was queued will never be written
            self._drain(stream)

    def close(self, status: str = "complete", devices: dict | None = None) -> dict:
        """Write every sample already received, then close the file with `status`; `devices`
        (the devices' own counters) is stored whole beside the streams' in the `counters`
        attribute, under "devices" (an event's 480 bytes cut it short)."""
        self._closing.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:  # what a producer slipped in while closing began, or all of it if never started
            while self.write_error is None and self._process(None):
                pass
        except WriteError as e:
            self._write_failed(e)
        except BaseException as e:
            self.error = e
        if self.write_error is not None:
            if not status.startswith("aborted: write error"):
                status = f"aborted: write error: {self.write_error}"
        elif self.error is not None and status == "complete":
            status = f"aborted: recorder error: {self.error}"
        counters = self.counters
        if self.write_error is not None:  # count what the file keeps, not what was handed over
            kept = self.writer.kept_rows()
            for stream, c in counters.items():
                if stream in kept and "written" in c:
                    c["lost"] = max(0, c["received"] - c["rejected"] - kept[stream])
                    c["written"] = kept[stream]
        if devices is not None:
            counters["devices"] = devices
        self.writer.close(status, counters)
        return counters

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("complete" if exc is None else f"aborted: {type(exc).__name__}: {exc}")
