"""The HDF5 experiment file, schema 1 of docs/design.md, written from ONE thread.

Every dataset exists before the first append (so the file can switch to SWMR mode, and a reader
or a crash sees a complete layout); rows are buffered per stream and appended in chunks, and the
file is flushed every `flush_interval_s` (at most 1 s), on every event, and at close: a killed
writer leaves a file holding everything up to its last flush. Each row is checked before it is
buffered, so bad input raises a ValueError naming the field and never reaches the file.

    ExperimentWriter(path, *, session_id, experiment_index, rig_config_text, trajectory_json,
                     software_version, compression="none", flush_interval_s=0.5,
                     volume_shape=(32, 32, 430), created_utc=None, estimator_json=None,
                     calibration_json=None)   calibration: the applied calibrations, dated
        .append_volume(frame_index, t_ns, t_recv_ns, data)
        .append_label(force, force_vector, valid)       (in step with the volumes)
        .append_wrench(t_ns, t_recv_ns, rdt_sequence, ft_sequence, status, counts, wrench, tip)
        .append_wrenches(...same, as arrays of M rows...)
        .append_pose(t_ns, pose, target);  .append_poses(t_ns, poses, targets)
        .append_estimate(seq, t_ns, frame_index, horizon, force, latency_ns, t_recv_ns)
        .event(t_ns, kind, detail);  .set_counters(dict);  .maybe_flush();  .flush()
        .close(status)   "complete", "stopped: <reason>" or "aborted: <reason>"

A write that fails (a full disk, an I/O error) raises WriteError, once: from then on the writer
never calls into that h5py file again (the library can crash on later calls, or on the garbage
collection of its objects). close() then finishes the file as far as the disk allows: the h5py
file is closed onto a RAM sink instead of the disk, the reserve (a RESERVE_BYTES file beside the
experiment, taken at the start and given back now) makes room, and a bounded child process
(`python -m recorder.recover finalize`) cuts every dataset to the rows of the last successful
flush (only rows known to be on disk), clears the open-for-write flag and writes the status
("aborted: write error: <reason>") and the counters. If even that fails, the status goes to a
sidecar `<file>.status.json` that the reader and `rig recover` use. `.outcome` says what was kept.

    expected_bytes(duration_s, volume_shape, rate_hz...) / check_free_space(folder, needed)
        the free-space check before an experiment (DiskSpaceError names folder, free and needed)
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno as _errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from recorder.diskspace import (
    RESERVE_BYTES,
    DiskSpaceError,
    WriteError,
    check_free_space,
    expected_bytes,
    free_bytes,
    os_reason,
    reserve_path,
    sidecar_path,
)
from recorder.layout import (
    COMPRESSIONS,
    EVENT_DTYPE,
    LAYOUT,
    NOTES,
    ROW_CHUNK,
    SCHEMA,
    SCHEMA_MINOR,
    STREAMS,
)
from recorder.nexus import annotate_nexus

__all__ = [  # the writer's face; the layout and the disk-space helpers live in their own modules
    "COMPRESSIONS", "EVENT_DTYPE", "LAYOUT", "NOTES", "SCHEMA", "STREAMS", "DiskSpaceError",
    "ExperimentWriter", "WriteError", "WriterError", "check_free_space", "expected_bytes",
    "finalize_in_child", "free_bytes", "reserve_path", "sidecar_path",
]  # fmt: skip

FINALIZE_TIMEOUT_S = 60.0  # the bounded child that finishes a file after a write error


class WriterError(ValueError):
    """Bad input to the writer; the message names the field, what it got and what it needs."""


INT64_MAX = (1 << 63) - 1


def _field(name: str, value: Any, shape: tuple[int, ...], kind: str) -> np.ndarray:
    """Check one value's shape and kind ('i' integer, 'f' real, 'b' bool, 'u2' exact uint16)."""
    a = np.asarray(value)
    if a.shape != shape:
        raise WriterError(f"{name}: shape {a.shape}, expected {shape}")
    if kind == "u2":
        if a.dtype != np.uint16:
            raise WriterError(f"{name}: dtype {a.dtype}, expected uint16")
    elif kind == "i":
        if a.dtype.kind not in "iu":
            raise WriterError(f"{name}: dtype {a.dtype}, expected an integer type")
        if a.dtype == np.uint64 and a.size and int(a.max()) > INT64_MAX:  # else wrapped to < 0
            raise WriterError(f"{name} = {int(a.max())}: over the file's int64 maximum {INT64_MAX}")
    elif kind == "f":
        if a.dtype.kind not in "iuf":
            raise WriterError(f"{name}: dtype {a.dtype}, expected a real number type")
    elif kind == "b" and a.dtype.kind not in "biu":
        raise WriterError(f"{name}: dtype {a.dtype}, expected bool")
    return a


def check_int(name: str, value: Any) -> int:
    """One integer as the file will hold it (int64), or a WriterError naming it and the limit."""
    return int(_field(name, int(value), (), "i"))


def _status_ok(status: str) -> bool:
    return status == "complete" or any(
        status.startswith(p) and len(status) > len(p) for p in ("stopped: ", "aborted: ")
    )


def _check_options(compression: str, flush_interval_s: float) -> None:
    """Refuse bad options before anything touches the disk."""
    if compression not in COMPRESSIONS:
        raise WriterError(f"compression = {compression!r}: must be one of {COMPRESSIONS}")
    if not 0 < flush_interval_s <= 1.0:
        raise WriterError(f"flush_interval_s = {flush_interval_s}: must be > 0 and <= 1")


def _dataset_filters(compression: str) -> dict[str, Any]:
    """The volumes' h5py filter keywords; the blosc ones need the optional hdf5plugin, so a
    missing package is said (as a WriterError) before the file exists."""
    comp: dict[str, Any] = {}
    if compression == "lzf":
        comp = {"compression": "lzf", "shuffle": True}
    elif compression == "gzip":
        comp = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    elif compression.startswith("blosc-"):
        try:
            import hdf5plugin
        except ImportError:
            raise WriterError(
                f"compression = {compression!r}: needs the hdf5plugin package (not installed)"
            ) from None
        cname = compression.split("-", 1)[1]
        comp = dict(
            hdf5plugin.Blosc(
                cname=cname,
                clevel=1 if cname == "zstd" else 5,
                shuffle=hdf5plugin.Blosc.SHUFFLE,
            )
        )
    return comp


class ExperimentWriter:
    def __init__(
        self,
        path: str | Path,
        *,
        session_id: str,
        experiment_index: int,
        rig_config_text: str,
        trajectory_json: str | dict,
        software_version: str,
        compression: str = "none",
        flush_interval_s: float = 0.5,
        volume_shape: tuple[int, ...] = (32, 32, 430),
        created_utc: str | None = None,
        estimator_json: str | dict | None = None,
        calibration_json: str | dict | None = None,
    ):
        _check_options(compression, flush_interval_s)
        self.path = Path(path)
        self.volume_shape = tuple(int(x) for x in volume_shape)
        self.flush_interval_s = float(flush_interval_s)
        if not isinstance(trajectory_json, str):
            trajectory_json = json.dumps(trajectory_json)
        comp = _dataset_filters(compression)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.failed: WriteError | None = None
        self.outcome = ""
        self._f: h5py.File | None = None
        self._ds: dict[str, h5py.Dataset] = {}
        self._reserve = reserve_path(self.path)
        self._take_reserve()
        try:
            f = self._f = h5py.File(self.path, "w", libver="latest")
            a = f.attrs
            a["schema"] = SCHEMA
            a["schema_minor"] = SCHEMA_MINOR
            a["created_utc"] = created_utc or _dt.datetime.now(_dt.UTC).isoformat()
            a["created_monotonic_ns"] = time.monotonic_ns()
            a["session_id"] = str(session_id)
            a["experiment_index"] = int(experiment_index)
            a["software_version"] = str(software_version)
            a["rig_config"] = str(rig_config_text)
            a["trajectory"] = trajectory_json
            a["status"] = "recording"
            a["counters"] = "{}"
            a["compression"] = compression
            if estimator_json is not None and not isinstance(estimator_json, str):
                estimator_json = json.dumps(estimator_json)
            a["estimator"] = estimator_json or "{}"  # model, horizon, checkpoint of /estimate
            if calibration_json is not None and not isinstance(calibration_json, str):
                calibration_json = json.dumps(calibration_json)
            a["calibration"] = calibration_json or "{}"  # layout.ATTRS_ADDED_IN_MINOR
            self._create_datasets(f, comp)
            self._t0_ns = int(a["created_monotonic_ns"])
            annotate_nexus(f, rig_config_text, self.volume_shape)
            f.swmr_mode = True
        except Exception as e:  # nothing is in the file yet: it goes, with its reserve
            reason, code = os_reason(e)
            if self._f is not None:
                self._close_onto_sink()
            for p in (self.path, self._reserve):
                with contextlib.suppress(OSError):
                    p.unlink()
            raise WriteError(self.path, reason, "creating it", code) from None
        self._written = {name: 0 for name in LAYOUT}  # rows each dataset holds
        self._flushed = dict(self._written)  # ... as of the last flush that succeeded
        self._buf: dict[str, list] = {name: [] for name in LAYOUT}
        self._buffered_volumes = 0
        self._last_flush = time.monotonic()
        self.rows = {s: 0 for s in STREAMS}
        self.closed = False
        self.status = "recording"

    # ------------------------------------------------------------------ creation
    def _take_reserve(self) -> None:
        """The room close() gives back after a full disk; taken before the file, so that a disk
        too full for it refuses the experiment before anything is written."""
        try:
            with open(self._reserve, "wb") as r:
                try:
                    os.posix_fallocate(r.fileno(), 0, RESERVE_BYTES)
                except OSError as e:
                    if e.errno not in (_errno.EINVAL, _errno.EOPNOTSUPP):
                        raise
                    r.write(bytes(RESERVE_BYTES))  # a file system without fallocate
                    r.flush()
                    os.fsync(r.fileno())
        except OSError as e:
            with contextlib.suppress(OSError):
                self._reserve.unlink()
            raise WriteError(
                self.path, e.strerror or str(e), "reserving room to close it", e.errno
            ) from None

    def _create_datasets(self, f: h5py.File, comp: dict[str, Any]) -> None:
        """Every dataset of the layout, empty, before the first append: the file can switch to
        SWMR mode only once they all exist, and a reader or a crash then sees the whole layout."""
        self._ds: dict[str, h5py.Dataset] = {}
        for name, (dtype, shape, units) in LAYOUT.items():
            if shape is None:
                row = self.volume_shape
                chunks = (1, *row)
                opts = comp
            else:
                row = shape
                chunks = (ROW_CHUNK if name != "events" else 256, *row)
                opts = {}
            d = f.create_dataset(
                name, shape=(0, *row), maxshape=(None, *row), dtype=dtype, chunks=chunks, **opts
            )
            d.attrs["units"] = units if isinstance(units, str) else list(units)
            if name in NOTES:
                d.attrs["note"] = NOTES[name]
            self._ds[name] = d

    # ------------------------------------------------------------------ appends
    def _push(self, stream: str, values: dict[str, Any]) -> None:
        for name, v in values.items():
            self._buf[name].append(v)
        self.rows[stream] += 1

    def append_volume(self, frame_index: int, t_ns: int, t_recv_ns: int, data) -> None:
        self._check_open()
        d = _field("oct/volume", data, self.volume_shape, "u2")
        fi = _field("oct/frame_index", frame_index, (), "i")
        t = _field("oct/t_ns", t_ns, (), "i")
        tr = _field("oct/t_recv_ns", t_recv_ns, (), "i")
        self._push(
            "volume", {"oct/volume": d, "oct/frame_index": fi, "oct/t_ns": t, "oct/t_recv_ns": tr}
        )
        self._buffered_volumes += 1
        if self._buffered_volumes >= 16:
            self._write_volumes()
        # no flush here: the volume's label comes next, and a flush between them that then
        # fails would leave the file one volume ahead of its labels

    def append_label(self, force: float, force_vector, valid: bool) -> None:
        self._check_open()
        vals = {
            "label/force": _field("label/force", force, (), "f"),
            "label/force_vector": _field("label/force_vector", force_vector, (3,), "f"),
            "label/valid": _field("label/valid", valid, (), "b"),
        }
        self._push("label", vals)
        self.maybe_flush()

    def append_wrench(
        self, t_ns, t_recv_ns, rdt_sequence, ft_sequence, status, counts, wrench, tip
    ) -> None:
        self._check_open()
        vals = {
            "force/t_ns": _field("force/t_ns", t_ns, (), "i"),
            "force/t_recv_ns": _field("force/t_recv_ns", t_recv_ns, (), "i"),
            "force/rdt_sequence": _field("force/rdt_sequence", rdt_sequence, (), "i"),
            "force/ft_sequence": _field("force/ft_sequence", ft_sequence, (), "i"),
            "force/status": _field("force/status", status, (), "i"),
            "force/counts": _field("force/counts", counts, (6,), "i"),
            "force/wrench": _field("force/wrench", wrench, (6,), "f"),
            "force/tip": _field("force/tip", tip, (3,), "f"),
        }
        vals["force/tip_magnitude"] = np.float64(np.linalg.norm(vals["force/tip"]))
        vals["force/time_s"] = np.float64((int(vals["force/t_ns"]) - self._t0_ns) / 1e9)
        self._push("wrench", vals)
        self.maybe_flush()

    def append_wrenches(
        self, t_ns, t_recv_ns, rdt_sequence, ft_sequence, status, counts, wrench, tip
    ) -> None:
        """M wrench rows at once (arrays of M, or (M, 6) / (M, 3))."""
        self._check_open()
        m = len(np.asarray(t_ns).reshape(-1))
        cols = {
            "force/t_ns": _field("force/t_ns", np.asarray(t_ns).reshape(-1), (m,), "i"),
            "force/t_recv_ns": _field("force/t_recv_ns", t_recv_ns, (m,), "i"),
            "force/rdt_sequence": _field("force/rdt_sequence", rdt_sequence, (m,), "i"),
            "force/ft_sequence": _field("force/ft_sequence", ft_sequence, (m,), "i"),
            "force/status": _field("force/status", status, (m,), "i"),
            "force/counts": _field("force/counts", counts, (m, 6), "i"),
            "force/wrench": _field("force/wrench", wrench, (m, 6), "f"),
            "force/tip": _field("force/tip", tip, (m, 3), "f"),
        }
        cols["force/tip_magnitude"] = np.linalg.norm(np.asarray(cols["force/tip"], float), axis=1)
        cols["force/time_s"] = (cols["force/t_ns"].astype(np.int64) - self._t0_ns) / 1e9
        for name, col in cols.items():
            self._buf[name].extend(col)
        self.rows["wrench"] += m
        self.maybe_flush()

    def append_pose(self, t_ns, pose, target) -> None:
        self._check_open()
        vals = {
            "hexapod/t_ns": _field("hexapod/t_ns", t_ns, (), "i"),
            "hexapod/pose": _field("hexapod/pose", pose, (6,), "f"),
            "hexapod/target": _field("hexapod/target", target, (6,), "f"),
        }
        self._push("pose", vals)
        self.maybe_flush()

    def append_poses(self, t_ns, poses, targets) -> None:
        self._check_open()
        k = len(np.asarray(t_ns).reshape(-1))
        cols = {
            "hexapod/t_ns": _field("hexapod/t_ns", np.asarray(t_ns).reshape(-1), (k,), "i"),
            "hexapod/pose": _field("hexapod/pose", poses, (k, 6), "f"),
            "hexapod/target": _field("hexapod/target", targets, (k, 6), "f"),
        }
        for name, col in cols.items():
            self._buf[name].extend(col)
        self.rows["pose"] += k
        self.maybe_flush()

    def append_estimate(
        self, seq, t_ns, frame_index, horizon, force, latency_ns, t_recv_ns
    ) -> None:
        """One estimate from the bus (docs/design.md, the `estimate` header) and when it arrived."""
        self._check_open()
        vals = {
            "estimate/seq": _field("estimate/seq", seq, (), "i"),
            "estimate/t_ns": _field("estimate/t_ns", t_ns, (), "i"),
            "estimate/frame_index": _field("estimate/frame_index", frame_index, (), "i"),
            "estimate/horizon": _field("estimate/horizon", horizon, (), "i"),
            "estimate/force": _field("estimate/force", force, (), "f"),
            "estimate/latency_ns": _field("estimate/latency_ns", latency_ns, (), "i"),
            "estimate/t_recv_ns": _field("estimate/t_recv_ns", t_recv_ns, (), "i"),
        }
        self._push("estimate", vals)
        self.maybe_flush()

    def event(self, t_ns: int, kind: str, detail: str = "") -> None:
        """One event (stops, limits, gaps, operator); flushed at once, events are rare and vital."""
        self._check_open()
        t = int(_field("events.t_ns", t_ns, (), "i"))
        k = str(kind).encode("utf-8", "replace")
        if not k or len(k) > 32:
            raise WriterError(f"events.kind: {kind!r} must be 1 to 32 bytes")
        d = str(detail).encode("utf-8", "replace")
        if len(d) > 480:
            d = d[:477] + b"..."
        self._push("event", {"events": (t, k, d)})
        self.flush()

    def set_counters(self, counters: dict) -> None:
        """Store the stream counters (JSON) in the root attributes."""
        self._check_open()
        self._counters_json = json.dumps(counters, sort_keys=True)
        self._h5("storing the counters", self._f.attrs.__setitem__, "counters", self._counters_json)

    # ------------------------------------------------------------------ I/O
    def _check_open(self) -> None:
        if self.closed:
            raise WriterError(f"{self.path}: writer is closed (status {self.status!r})")
        if self.failed is not None:
            e = self.failed
            raise WriteError(self.path, e.reason, f"{e.during} (nothing written since)", e.errno)

    def _h5(self, during: str, fn, *args):
        """One call into h5py; its first failure makes the writer stop writing (WriteError)."""
        try:
            return fn(*args)
        except Exception as e:
            reason, code = os_reason(e)
            self.failed = WriteError(self.path, reason, during, code)
            raise self.failed from None

    def _append(self, name: str, rows: list) -> None:
        if not rows:
            return
        dtype, _, _ = LAYOUT[name]
        arr = np.asarray(rows if name != "events" else np.array(rows, dtype=EVENT_DTYPE))
        arr = arr.astype(dtype, copy=False)
        d = self._ds[name]
        n = self._written[name]
        self._h5(f"appending to /{name}", d.resize, n + len(arr), 0)
        self._h5(f"appending to /{name}", d.__setitem__, slice(n, None), arr)
        self._written[name] = n + len(arr)
        rows.clear()

    def _write_volumes(self) -> None:
        vols = self._buf["oct/volume"]
        if vols:
            d = self._ds["oct/volume"]
            n = self._written["oct/volume"]
            self._h5("appending to /oct/volume", d.resize, n + len(vols), 0)
            self._h5("appending to /oct/volume", d.__setitem__, slice(n, None), np.stack(vols))
            self._written["oct/volume"] = n + len(vols)
            vols.clear()
        self._buffered_volumes = 0

    def flush(self) -> None:
        """Append every buffered row and flush the file to disk (SWMR readers see it)."""
        if self.closed:
            return
        self._check_open()
        self._write_volumes()
        for name in LAYOUT:
            if name != "oct/volume":
                self._append(name, self._buf[name])
        self._h5("flushing", self._f.flush)
        self._flushed = dict(self._written)
        self._last_flush = time.monotonic()

    def maybe_flush(self) -> None:
        """Flush if the flush interval has passed; call it now and then even with no data."""
        if not self.closed and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def kept_rows(self) -> dict[str, int]:
        """Rows per stream (shortest column) the file holds for sure: after a write error, those
        of the last flush that succeeded; /label no longer than /oct."""
        rows = self._flushed if self.failed is not None else self._written
        out = {s: min(rows[n] for n in names) for s, names in STREAMS.items()}
        out["label"] = min(out["label"], out["volume"])
        return out

    def close(self, status: str = "complete", counters: dict | None = None) -> None:
        if self.closed:
            return
        if not _status_ok(status):
            raise WriterError(
                f"status = {status!r}: must be 'complete', 'stopped: <reason>' or "
                "'aborted: <reason>'"
            )
        if self.failed is None:
            try:
                if counters is not None:
                    self.set_counters(counters)
                self.flush()
                self._h5("writing the status", self._f.attrs.__setitem__, "status", status)
                self._h5("closing", self._f.flush)
                self._h5("closing", self._f.close)
            except WriteError:
                pass
            else:
                self._drop_reserve()
                self.status, self.closed = status, True
                self.outcome = f"closed with status {status!r}"
                return
        self._close_after_failure(status, counters)

    # ------------------------------------------------------------------ after a write error
    def _drop_reserve(self) -> None:
        with contextlib.suppress(OSError):
            self._reserve.unlink()

    def _close_onto_sink(self) -> None:
        """Close the h5py file without letting it touch the disk again: its descriptor is first
        pointed at /dev/null, so the library's close (which flushes what failed before) succeeds
        there, and nothing of it can crash later or write a half of anything into the file."""
        f = self._f
        if f is None:
            return
        with contextlib.suppress(Exception):  # first: even dropping a dataset flushes its cache
            fd = int(f.id.get_vfd_handle())
            sink = os.open(os.devnull, os.O_RDWR)  # takes any write (no RLIMIT_FSIZE, no ENOSPC)
            os.dup2(sink, fd)
            os.close(sink)
        self._f, self._ds = None, {}
        with contextlib.suppress(Exception):
            f.close()

    def _close_after_failure(self, status: str, counters: dict | None) -> None:
        err = self.failed
        final = f"aborted: write error: {err.reason}"
        if status != "complete" and not status.startswith("aborted: write error"):
            final += f" (after {status})"
        elif status.startswith("aborted: write error"):
            final = status
        kept = self.kept_rows()  # whole samples of the last flush that succeeded
        rows = {name: kept[stream] for stream, names in STREAMS.items() for name in names}
        self._drop_reserve()  # room on a full disk for what follows
        self._close_onto_sink()
        self.status, self.closed = final, True
        event = [err.t_ns, "error", f"{err}; nothing written after it"]
        done, why = finalize_in_child(self.path, final, rows, counters, event)
        what = (
            f"{kept['volume']} volumes, {kept['wrench']} wrench records, {kept['pose']} poses "
            "(up to the last flush before the error)"
        )
        if done:
            self.outcome = f"file closed with status {final!r}, keeping {what}"
            return
        side = sidecar_path(self.path)
        try:
            side.write_text(
                json.dumps(
                    {
                        "status": final,
                        "rows": rows,
                        "counters": counters or {},
                        "error": str(err),
                        "event": event,
                        "finalize": why,
                    },
                    indent=1,
                )
            )
        except OSError as e:
            self.outcome = (
                f"the file could not take its final status ({why}), nor the sidecar {side.name} "
                f"({e.strerror or e}): it is left as a killed writer leaves it (status "
                f"'recording'), holding {what}; `rig recover {self.path}` once there is room"
            )
            return
        self.outcome = (
            f"the file could not take its final status ({why}): status {final!r} and the rows "
            f"kept ({what}) are in {side.name} beside it; `rig recover {self.path}` finishes it "
            "once there is room"
        )

    def __enter__(self) -> ExperimentWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.closed:
            self.close("complete" if exc is None else f"aborted: {type(exc).__name__}: {exc}")


def finalize_in_child(
    path: Path, status: str, rows: dict[str, int], counters: dict | None, event: list | None = None
) -> tuple[bool, str]:
    """`python -m recorder.recover finalize` on the file, bounded: (done, why not)."""
    package_root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [package_root, env.get("PYTHONPATH")]))
    request = json.dumps({"status": status, "rows": rows, "counters": counters, "event": event})
    try:
        p = subprocess.run(
            [sys.executable, "-m", "recorder.recover", "finalize", str(path)],
            input=request, capture_output=True, text=True, timeout=FINALIZE_TIMEOUT_S, env=env,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"finalizing failed: {e}"
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or [f"exit status {p.returncode}"])[-1]
        return False, f"finalizing failed: {tail[:300]}"
    return True, ""
