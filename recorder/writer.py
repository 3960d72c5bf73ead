"""The HDF5 experiment file, schema 1 of docs/design.md, written from ONE thread.

Every dataset exists before the first append (so the file can switch to SWMR mode, and a reader
or a crash sees a complete layout); rows are buffered per stream and appended in chunks, and the
file is flushed every `flush_interval_s` (at most 1 s), on every event, and at close: a killed
writer leaves a file holding everything up to its last flush. Each row is checked before it is
buffered, so bad input raises a ValueError naming the field and never reaches the file.

    ExperimentWriter(path, *, session_id, experiment_index, rig_config_text, trajectory_json,
                     software_version, compression="none", flush_interval_s=0.5,
                     volume_shape=(32, 32, 430), created_utc=None)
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
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

SCHEMA = 1
EVENT_DTYPE = np.dtype([("t_ns", "<i8"), ("kind", "S32"), ("detail", "S480")])
COMPRESSIONS = ("lzf", "gzip", "none", "blosc-lz4", "blosc-zstd")  # blosc-*: needs hdf5plugin

# path -> (dtype, row shape or None for the volume, units, chunk rows)
ROW_CHUNK = 4096
LAYOUT: dict[str, tuple[Any, tuple[int, ...] | None, str]] = {
    "oct/volume": ("u2", None, "counts (OCT intensity), axes x, y, depth"),
    "oct/t_ns": ("i8", (), "ns"),
    "oct/t_recv_ns": ("i8", (), "ns"),
    "oct/frame_index": ("i8", (), "1"),
    "force/counts": ("i4", (6,), "counts"),
    "force/status": ("u4", (), "1"),
    "force/rdt_sequence": ("u4", (), "1"),
    "force/ft_sequence": ("u4", (), "1"),
    "force/t_ns": ("i8", (), "ns"),
    "force/t_recv_ns": ("i8", (), "ns"),
    "force/wrench": ("f8", (6,), "N,N,N,N*m,N*m,N*m"),
    "force/tip": ("f8", (3,), "N"),
    "hexapod/pose": ("f8", (6,), "mm,mm,mm,deg,deg,deg"),
    "hexapod/t_ns": ("i8", (), "ns"),
    "hexapod/target": ("f8", (6,), "mm,mm,mm,deg,deg,deg"),
    "label/force": ("f4", (), "N"),
    "label/force_vector": ("f4", (3,), "N"),
    "label/valid": ("?", (), "1"),
    "estimate/seq": ("i8", (), "1"),
    "estimate/t_ns": ("i8", (), "ns"),
    "estimate/frame_index": ("i8", (), "1"),
    "estimate/horizon": ("i4", (), "frames"),
    "estimate/force": ("f4", (), "N"),
    "estimate/latency_ns": ("i8", (), "ns"),
    "estimate/t_recv_ns": ("i8", (), "ns"),
    "events": (EVENT_DTYPE, (), "t_ns: ns"),
}
STREAMS = {
    "volume": ("oct/frame_index", "oct/t_ns", "oct/t_recv_ns", "oct/volume"),
    "label": ("label/force", "label/force_vector", "label/valid"),
    "wrench": (
        "force/t_ns", "force/t_recv_ns", "force/rdt_sequence", "force/ft_sequence",
        "force/status", "force/counts", "force/wrench", "force/tip",
    ),
    "pose": ("hexapod/t_ns", "hexapod/pose", "hexapod/target"),
    "estimate": (
        "estimate/seq", "estimate/t_ns", "estimate/frame_index", "estimate/horizon",
        "estimate/force", "estimate/latency_ns", "estimate/t_recv_ns",
    ),
    "event": ("events",),
}  # fmt: skip
NOTES = {
    "force/wrench": "sensor frame, SI, bias and tool gravity removed",
    "force/tip": "needle-tip frame (z along the needle, x from platform x; recorder.transform)",
    "label/force": "tip force magnitude at each volume's t_ns; NaN where invalid",
    "oct/t_ns": "de-jittered host time of the middle of the acquisition window",
    "estimate/seq": "the estimator's own sequence number (a jump: estimates lost on the bus)",
    "estimate/t_ns": "t_ns of the newest volume the estimate used (/oct/t_ns)",
    "estimate/frame_index": "frame index of that volume (/oct/frame_index)",
    "estimate/horizon": "f: the estimate is for the time of frame frame_index + horizon",
    "estimate/force": "estimated (horizon 0) or predicted (horizon > 0) tip force magnitude",
    "estimate/latency_ns": "from the volume's publish on the bus to the estimate's publish",
    "estimate/t_recv_ns": "host time the session received the estimate",
}


class WriterError(ValueError):
    """Bad input to the writer; the message names the field, what it got and what it needs."""


class WriteError(OSError):
    """Writing the file failed (a full disk, an I/O error); `reason` is the system's word for
    it ("No space left on device"). Nothing more is written to the file; close() finishes it."""

    def __init__(self, path: Path, reason: str, during: str, code: int | None = None):
        super().__init__(code or _errno.EIO, f"{path}: write error while {during}: {reason}")
        self.path, self.reason, self.during = Path(path), reason, during
        self.t_ns = time.monotonic_ns()

    def __str__(self) -> str:
        return str(self.strerror)


class DiskSpaceError(OSError):
    """Not enough free space for an experiment; the message names the folder, free and needed."""


RESERVE_BYTES = 1 << 20  # kept free beside each file being written: room to close it after ENOSPC
FINALIZE_TIMEOUT_S = 60.0


def _reason(e: BaseException) -> tuple[str, int | None]:
    """The OS error behind an h5py exception ("No space left on device", 28) when it names one."""
    text = str(e)
    code = getattr(e, "errno", None)
    m = re.search(r"errno = (\d+)", text)
    if m:
        code = int(m.group(1))
    if isinstance(code, int) and code > 0:
        return os.strerror(code), code
    first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
    return first[:200], None


def reserve_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.reserve")


def sidecar_path(path: Path) -> Path:
    """Where the final status goes when the file itself could not take it."""
    return path.with_name(f"{path.name}.status.json")


def expected_bytes(
    duration_s: float,
    volume_shape: tuple[int, ...],
    volume_rate_hz: float,
    wrench_rate_hz: float = 500.0,
    pose_rate_hz: float = 25.0,
) -> int:
    """About how many bytes an experiment of `duration_s` writes, uncompressed: every stream's
    rows (2 s more than the trajectory: the stop and the drain), 5 % more, the chunk rounding
    and metadata (8 MiB) and the reserve."""
    row = {name: np.dtype(dt).itemsize * int(np.prod(shape or ())) for name, (dt, shape, _) in
           LAYOUT.items() if shape is not None}  # fmt: skip
    per_volume = 2 * int(np.prod(volume_shape))
    per_volume += sum(row[n] for n in STREAMS["volume"] if n != "oct/volume")
    per_volume += sum(row[n] for n in STREAMS["label"]) + sum(row[n] for n in STREAMS["estimate"])
    per_wrench = sum(row[n] for n in STREAMS["wrench"])
    per_pose = sum(row[n] for n in STREAMS["pose"])
    t = max(0.0, float(duration_s)) + 2.0
    body = t * (volume_rate_hz * per_volume + wrench_rate_hz * per_wrench + pose_rate_hz * per_pose)
    return int(body * 1.05) + (8 << 20) + RESERVE_BYTES


def free_bytes(folder: str | os.PathLike) -> int:
    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def check_free_space(folder: str | os.PathLike, needed: int, what: str = "the experiment") -> int:
    """Free bytes in `folder`'s file system; DiskSpaceError when fewer than `needed`."""
    free = free_bytes(folder)
    if free < needed:
        raise DiskSpaceError(
            _errno.ENOSPC,
            f"not enough free space in {folder}: {free} bytes free ({free / 1e6:.1f} MB), "
            f"{what} needs about {needed} bytes ({needed / 1e6:.1f} MB); free some space or "
            "record to another folder (--out)",
        )
    return free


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
    elif kind == "f":
        if a.dtype.kind not in "iuf":
            raise WriterError(f"{name}: dtype {a.dtype}, expected a real number type")
    elif kind == "b" and a.dtype.kind not in "biu":
        raise WriterError(f"{name}: dtype {a.dtype}, expected bool")
    return a


def _status_ok(status: str) -> bool:
    return status == "complete" or any(
        status.startswith(p) and len(status) > len(p) for p in ("stopped: ", "aborted: ")
    )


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
    ):
        if compression not in COMPRESSIONS:
            raise WriterError(f"compression = {compression!r}: must be one of {COMPRESSIONS}")
        if not 0 < flush_interval_s <= 1.0:
            raise WriterError(f"flush_interval_s = {flush_interval_s}: must be > 0 and <= 1")
        self.path = Path(path)
        self.volume_shape = tuple(int(x) for x in volume_shape)
        self.flush_interval_s = float(flush_interval_s)
        if not isinstance(trajectory_json, str):
            trajectory_json = json.dumps(trajectory_json)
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
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.failed: WriteError | None = None
        self.outcome = ""
        self._f: h5py.File | None = None
        self._ds: dict[str, h5py.Dataset] = {}
        self._reserve = reserve_path(self.path)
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
        try:
            f = self._f = h5py.File(self.path, "w", libver="latest")
            a = f.attrs
            a["schema"] = SCHEMA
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
                d.attrs["units"] = units
                if name in NOTES:
                    d.attrs["note"] = NOTES[name]
                self._ds[name] = d
            f.swmr_mode = True
        except Exception as e:  # nothing is in the file yet: it goes, with its reserve
            reason, code = _reason(e)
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
        self.maybe_flush()

    def append_label(self, force: float, force_vector, valid: bool) -> None:
        self._check_open()
        vals = {
            "label/force": _field("label/force", force, (), "f"),
            "label/force_vector": _field("label/force_vector", force_vector, (3,), "f"),
            "label/valid": _field("label/valid", valid, (), "b"),
        }
        self._push("label", vals)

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
            reason, code = _reason(e)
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
