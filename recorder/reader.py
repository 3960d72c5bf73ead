"""Read an experiment file: finished, still being written (SWMR), or left by a killed writer.

A file being written (or cut off mid-flush) can show a stream's columns at different lengths;
each stream is cut to its shortest column so rows line up, and /label to the volumes it labels.
Volumes stay on disk (`exp.volume(i)`, `exp.volumes[a:b]`); everything else is numpy.

    open_experiment(path, allow_truncated=False) -> Experiment   (a context manager)
        .schema .session_id .experiment_index .software_version .created_utc .status
        .config_text .trajectory (dict) .counters (dict) .estimator (dict) .attrs (all root attrs)
        exp["force/tip"] ... any dataset path -> ndarray;  .n_volumes .n_wrench .n_poses
        .n_estimates (rows of /estimate/*: empty in sessions run without an estimator)
        .volume(i) -> (32, 32, 430) uint16;  .volumes (h5py dataset, cut to n_volumes)
        .events -> list of (t_ns, kind, detail);  .refresh() (re-read a live file);  .close()
        .mode: "closed" (a finished file), "live" (its writer is running: read SWMR),
               "writer gone" (open for write, but its writer died: `rig recover` clears that),
               "truncated" (allow_truncated=True only: cut to what was really written)
        .writer_pids, .truncation (dict or None), .last_intact() -> dict
        .sidecar: the final status and rows a writer that hit a write error could only put in
                  `<file>.status.json` (then .status is that one)

Every path is bounded: the file's superblock is read first without the HDF5 library
(recorder.h5file); a file whose writer is alive is opened SWMR with bounded retries, one whose
writer died is read through a read-only view as `h5clear -s` would leave it, a closed one plainly.
A file that is not ours, or not whole, raises ExperimentFileError naming the file and what is
wrong (missing, a directory, not HDF5, another schema, truncated at byte N of M with the last
intact volume); a truncated file is only read with allow_truncated=True, and then only its rows
whose chunks lie inside the file: data that was never written is never returned.

A closed file is cross-checked against what its recorder says it wrote: the root attribute
`counters` (recorder.Recorder stores `<stream>.written` at close, after the last flush; the writer
itself keeps no row count in the file) must equal each dataset's length, and every dataset's last
row must lie in a chunk that was written. A file lengthened past its data (h5py resize) is then
refused as "inconsistent", naming the dataset, its length and the recorded count, instead of
reading millions of fill-value rows. `exp.verify()` goes further at the cost of walking every
chunk index (what `rig inspect` runs): every row's chunk present and inside the file, every root
attribute readable, the first and last volume read; a file whose data fails that is "damaged".
"""

from __future__ import annotations

import atexit
import json
import os
import time
import weakref
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from recorder import h5file
from recorder.layout import ADDED_IN_MINOR, LAYOUT, SCHEMA, STREAMS

try:  # registers the Blosc filters, for files written with compression "blosc-*"
    import hdf5plugin  # noqa: F401
except ImportError:
    pass

OPTIONAL = {"estimate"}  # streams that older files lack
LIVE_MTIME_S = 5.0  # with no /proc to ask: a file flagged open and this fresh is being written


class ExperimentFileError(ValueError):
    """The file cannot be read as an experiment file; str() is one line naming the file and what
    is wrong. `kind`: missing, directory, not a file, not hdf5, schema, truncated, damaged,
    inconsistent."""

    exit_code = 3  # rig.cli: a bad file or path

    def __init__(self, path: str | os.PathLike, problem: str, kind: str, detail: Any = None):
        self.path, self.problem, self.kind, self.detail = Path(path), problem, kind, detail
        super().__init__(f"{path}: {' '.join(problem.split())}")


def _text(v: Any) -> str:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:200]


def probe(path: str | os.PathLike) -> h5file.Superblock | None:
    """The file's superblock, or ExperimentFileError for what is not an HDF5 file at all. None
    for a superblock version this reader does not know (the library then checks it alone)."""
    p = Path(path)
    if not p.exists():
        raise ExperimentFileError(p, "no such file", "missing")
    if p.is_dir():
        raise ExperimentFileError(p, "a directory, not an experiment file", "directory")
    if not p.is_file():
        raise ExperimentFileError(p, "not a regular file", "not a file")
    try:
        return h5file.read_superblock(p)
    except h5file.SuperblockError as e:
        if e.kind == "version":
            return None
        raise ExperimentFileError(p, e.problem, e.kind) from None
    except OSError as e:
        raise ExperimentFileError(p, f"cannot be read: {e.strerror or e}", "unreadable") from None


def live_writers(path: str | os.PathLike, sb: h5file.Superblock) -> list[int] | None:
    """For a file flagged open for writing: the local processes writing it ([] when none, so its
    writer is gone); None when /proc cannot tell, and the file changed in the last seconds."""
    pids = h5file.writer_pids(path)
    if pids is not None:
        return pids
    try:
        fresh = time.time() - os.stat(path).st_mtime < LIVE_MTIME_S
    except OSError:
        fresh = False
    return None if fresh else []


_OPEN: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # an h5py file on a Python view must close before the view does
    for e in list(_OPEN):
        e.close()


def check_schema(f: h5py.File, path: Path) -> None:
    """ExperimentFileError unless `f` has schema 1's root attribute and every dataset."""
    try:
        _check_schema(f, path)
    except ExperimentFileError:
        raise
    except Exception as e:
        raise ExperimentFileError(
            path, f"its HDF5 structure cannot be read: {_first_line(e)}", "damaged"
        ) from None


def _check_schema(f: h5py.File, path: Path) -> None:
    if "schema" not in f.attrs:
        held = ", ".join(sorted(f.keys())) or "nothing"
        raise ExperimentFileError(
            path,
            f"not an experiment file: HDF5, but without the root attribute 'schema' (experiment "
            f"files have schema = {SCHEMA}; this one holds {held})",
            "schema",
        )
    try:
        schema = int(np.asarray(f.attrs["schema"]).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        schema = f.attrs.get("schema")
    if schema != SCHEMA:
        raise ExperimentFileError(
            path, f"schema = {schema!r}, this reader reads schema {SCHEMA}", "schema"
        )
    for stream, names in STREAMS.items():
        for name in names:
            obj = f.get(name)
            if obj is None:
                if stream in OPTIONAL or name in ADDED_IN_MINOR:
                    continue
                raise ExperimentFileError(
                    path, f"wrong schema: no dataset /{name} (schema {SCHEMA} has it)", "schema"
                )
            if not isinstance(obj, h5py.Dataset) or obj.ndim < 1:
                raise ExperimentFileError(
                    path, f"wrong schema: /{name} is not a dataset of rows", "schema"
                )


class Experiment:
    def __init__(self, path: str | os.PathLike, *, allow_truncated: bool = False):
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._view = None
        self.mode = "closed"
        self.writer_pids: list[int] = []
        self.truncation: dict | None = None
        self.sidecar: dict | None = None  # the status a failed writer could not put in the file
        self._intact: dict[str, int] | None = None
        sb = self.superblock = probe(self.path)
        try:
            self._open(sb, allow_truncated)
            check_schema(self._f, self.path)
            self.schema = SCHEMA
            try:
                self.refresh()
                if self.mode == "closed":
                    self._check_recorded()
            except ExperimentFileError:
                raise
            except Exception as e:  # a dataset the schema check found but cannot be opened
                raise self._fail(
                    f"damaged: its HDF5 structure cannot be read: {_first_line(e)}", "damaged"
                ) from None
        except BaseException:
            self.close()
            raise
        _OPEN.add(self)

    # ------------------------------------------------------------------ opening
    def _fail(self, problem: str, kind: str, detail: Any = None) -> ExperimentFileError:
        return ExperimentFileError(self.path, problem, kind, detail)

    def _open(self, sb: h5file.Superblock | None, allow_truncated: bool) -> None:
        if sb is not None and sb.open_for_write:
            pids = live_writers(self.path, sb)
            if pids is None or pids:
                self.writer_pids = list(pids or [])
                try:
                    self._f = h5file.open_swmr(self.path)
                    self.mode = "live"
                    return
                except Exception:
                    pass  # no bounded SWMR open here: read it as it stands
        if sb is not None and (sb.truncated or sb.open_for_write):
            self._open_view(sb, allow_truncated)
            return
        try:
            self._f = h5py.File(self.path, "r")
        except Exception as e:
            raise self._fail(f"not readable as HDF5: {_first_line(e)}", "damaged") from None

    def _open_view(self, sb: h5file.Superblock, allow_truncated: bool) -> None:
        size = sb.file_size
        cut = f"truncated at byte {size} of {sb.end}" if sb.truncated else ""
        try:
            self._f, self._view = h5file.open_view(self.path, sb)
            check_schema(self._f, self.path)
            self._intact = {
                name: h5file.intact_rows(self._f[name], size) for name in LAYOUT if name in self._f
            }
            if sb.open_for_write:  # a writer that failed may have left its last word beside it
                from recorder.diskspace import read_sidecar

                self.sidecar = read_sidecar(self.path)
                for name, n in ((self.sidecar or {}).get("rows") or {}).items():
                    if name in self._intact:
                        self._intact[name] = min(self._intact[name], int(n))
            self.refresh()
            last = self.last_intact()
        except Exception as e:
            if not cut:
                if isinstance(e, ExperimentFileError):
                    raise
                raise self._fail(f"not readable as HDF5: {_first_line(e)}", "damaged") from None
            if isinstance(e, ExperimentFileError) and e.kind == "schema":
                raise self._fail(f"{cut}, and {e.problem}", "truncated") from None
            raise self._fail(
                f"{cut}: nothing intact (the file's own structure lies past the cut)",
                "truncated",
                {"size": size, "end": sb.end},
            ) from None
        self.mode = "writer gone" if sb.open_for_write else "truncated"
        if not sb.truncated:
            return
        self.truncation = {"size": size, "end": sb.end, **last}
        if sb.open_for_write:  # a writer that died (or failed) with space allocated, unwritten
            return
        if not allow_truncated:
            raise self._fail(f"{cut}; {describe_intact(last)}", "truncated", self.truncation)

    # ------------------------------------------------------------------ reading
    def refresh(self) -> None:
        """Re-read lengths and attributes (a live file grows between calls)."""
        f = self._f
        if f.swmr_mode:
            for name in LAYOUT:
                if name in f:
                    f[name].refresh()
        attrs = {}
        self.unreadable_attrs: list[str] = []
        for k in f.attrs:
            try:
                v = f.attrs[k]
            except Exception:  # its value lies past a cut: left out, never made up
                self.unreadable_attrs.append(k)
                continue
            attrs[k] = v.item() if isinstance(v, np.generic) else v
        self.attrs = attrs
        self._len = {}
        for stream, names in STREAMS.items():
            # a stream missing from the file (older writers had no /estimate) reads as empty
            # (and a dataset added in a later minor version is left out of the count)
            held = [n for n in names if n in self._f or n not in ADDED_IN_MINOR]
            self._len[stream] = min((self._rows(n) for n in held), default=0)
        self._len["label"] = min(self._len["label"], self._len["volume"])
        self._cache: dict[str, np.ndarray] = {}

    def _rows(self, name: str) -> int:
        if name not in self._f:
            return 0
        n = int(self._f[name].shape[0])
        if self._intact is not None:
            n = min(n, self._intact.get(name, 0))
        return n

    def _read(self, name: str, sel) -> np.ndarray:
        try:
            return self._f[name][sel]
        except Exception as e:
            raise self._fail(f"reading /{name} failed: {_first_line(e)}", "damaged") from None

    def last_intact(self) -> dict:
        """The last sample of each stream the file holds: volume index, frame and time (s from
        the first volume), wrench index and time."""
        out: dict[str, Any] = {"volumes": self._len["volume"], "wrench": self._len["wrench"]}
        vt = self["oct/t_ns"] if self._len["volume"] else np.zeros(0, np.int64)
        wt = self["force/t_ns"] if self._len["wrench"] else np.zeros(0, np.int64)
        t0 = int(vt[0]) if len(vt) else (int(wt[0]) if len(wt) else 0)
        if len(vt):
            out["volume"] = len(vt) - 1
            out["frame_index"] = int(self["oct/frame_index"][-1])
            out["volume_t_s"] = (int(vt[-1]) - t0) / 1e9
        if len(wt):
            out["wrench_t_s"] = (int(wt[-1]) - t0) / 1e9
        return out

    # ------------------------------------------------------------------ consistency
    def _recorded(self) -> dict[str, int]:
        """Rows per dataset the recorder says it wrote (root `counters`, `<stream>.written`),
        for a file closed with a final status; {} where the file does not say (written by an
        ExperimentWriter alone, or by an older recorder), or says it for a moment that is not
        its end (still "recording", or "interrupted" by `rig recover`: counters of the last
        periodic store, older than the last flush)."""
        status = self.status
        if (
            status in ("", "recording")
            or status.startswith("interrupted")
            or ("recovered" in self.attrs)
        ):
            return {}
        try:
            counters = self.counters
        except ValueError:
            return {}
        out: dict[str, int] = {}
        for stream in ("volume", "wrench", "pose", "estimate", "label"):
            # labels are appended with their volumes, one each
            c = counters.get("volume" if stream == "label" else stream)
            n = c.get("written") if isinstance(c, dict) else None
            if isinstance(n, int) and not isinstance(n, bool):
                out.update({name: n for name in STREAMS[stream]})
        return out

    def _check_recorded(self) -> None:
        """ExperimentFileError("inconsistent") for a dataset longer or shorter than its recorder
        wrote, or whose last row lies in a chunk that was never written (cheap: one chunk-index
        lookup per dataset, no data read)."""
        recorded = self._recorded()
        for name in LAYOUT:
            if name not in self._f:
                continue
            ds = self._f[name]
            n = int(ds.shape[0])
            want = recorded.get(name)
            if want is not None and n != want:
                raise self._fail(
                    f"inconsistent: /{name} holds {n} rows, but its recorder wrote {want} "
                    f"(counters {self._stream_of(name)}.written); status {self.status!r} "
                    "cannot be trusted",
                    "inconsistent",
                    {"dataset": name, "rows": n, "recorded": want},
                )
            if n and ds.chunks is not None:
                try:
                    last = ds.id.get_chunk_info_by_coord((n - 1,) + (0,) * (ds.ndim - 1))
                except Exception as e:
                    raise self._fail(
                        f"damaged: the chunk index of /{name} cannot be read at its last row "
                        f"{n - 1}: {_first_line(e)}",
                        "damaged",
                        {"dataset": name, "rows": n},
                    ) from None
                if last.byte_offset is None:
                    raise self._fail(
                        f"inconsistent: /{name} holds {n} rows, but its last row lies in a chunk "
                        "that was never written (the dataset was lengthened past its data)",
                        "inconsistent",
                        {"dataset": name, "rows": n, "recorded": want},
                    )

    def verify(self) -> None:
        """ExperimentFileError("damaged") unless what the file holds passes the checks it can be
        given without reading every sample: every root attribute readable, every row of every
        dataset in a chunk that its index finds inside the file (this walks each chunk index,
        whose blocks carry checksums), the first and the last volume read."""
        size = self.path.stat().st_size
        if self.unreadable_attrs:
            names = ", ".join(self.unreadable_attrs)
            raise self._fail(f"damaged: root attribute(s) {names} cannot be read", "damaged")
        for stream, names in STREAMS.items():
            n = self._len[stream]
            for name in names:
                if name not in self._f or not n:
                    continue
                good = h5file.intact_rows(self._f[name], size)
                if good < n:
                    raise self._fail(
                        f"damaged: only the first {good} of {n} rows of /{name} are found in the "
                        "file (the others were never written, or its chunk index is damaged)",
                        "damaged",
                        {"dataset": name, "rows": n, "intact": good},
                    )
        if self.n_volumes:
            self.volume(0)
            self.volume(self.n_volumes - 1)

    # ------------------------------------------------------------------ metadata
    @property
    def status(self) -> str:
        if self.sidecar is not None:
            return self.sidecar["status"]
        return _text(self.attrs.get("status", ""))

    @property
    def session_id(self) -> str:
        return _text(self.attrs.get("session_id", ""))

    @property
    def experiment_index(self) -> int:
        return int(self.attrs.get("experiment_index", -1))

    @property
    def software_version(self) -> str:
        return _text(self.attrs.get("software_version", ""))

    @property
    def created_utc(self) -> str:
        return _text(self.attrs.get("created_utc", ""))

    @property
    def calibration(self) -> dict:
        """The calibrations that applied to the file (schema 1.2; {} before or when none)."""
        text = _text(self.attrs.get("calibration", "")) or "{}"
        try:
            value = json.loads(text)
        except ValueError as e:
            raise ExperimentFileError(
                self.path, f"attribute calibration is not JSON ({e})", "damaged"
            ) from None
        return value if isinstance(value, dict) else {}

    @property
    def config_text(self) -> str:
        return _text(self.attrs.get("rig_config", ""))

    @property
    def trajectory(self) -> dict:
        return json.loads(_text(self.attrs.get("trajectory", "{}")) or "{}")

    @property
    def counters(self) -> dict:
        return json.loads(_text(self.attrs.get("counters", "{}")) or "{}")

    @property
    def estimator(self) -> dict:
        """The live estimator whose output is in /estimate ({} when none ran)."""
        return json.loads(_text(self.attrs.get("estimator", "{}")) or "{}")

    # ------------------------------------------------------------------ arrays
    def _stream_of(self, name: str) -> str:
        for stream, names in STREAMS.items():
            if name in names:
                return stream
        raise KeyError(f"{name}: not a dataset of schema {SCHEMA} (known: {', '.join(LAYOUT)})")

    def __getitem__(self, name: str) -> np.ndarray:
        name = name.strip("/")
        if name == "oct/volume":
            return self.volumes[:]
        if name not in self._cache:
            n = self._len[self._stream_of(name)]
            if name in self._f:
                self._cache[name] = self._read(name, slice(0, n))
            elif name in ADDED_IN_MINOR:  # a schema 1.0 file: derived from what it holds
                self._cache[name] = self._derived(name)
            else:
                row = LAYOUT[name][1] or ()
                self._cache[name] = np.zeros((0, *row), dtype=LAYOUT[name][0])
        return self._cache[name]

    def _derived(self, name: str) -> np.ndarray:
        if name == "force/tip_magnitude":
            return np.linalg.norm(self["force/tip"], axis=1)
        t0 = int(self.attrs.get("created_monotonic_ns", 0))
        return (self["force/t_ns"] - t0) / 1e9

    @property
    def n_volumes(self) -> int:
        return self._len["volume"]

    @property
    def n_labels(self) -> int:
        return self._len["label"]

    @property
    def n_wrench(self) -> int:
        return self._len["wrench"]

    @property
    def n_poses(self) -> int:
        return self._len["pose"]

    @property
    def n_estimates(self) -> int:
        return self._len["estimate"]

    @property
    def volumes(self) -> _Cut:
        return _Cut(self, "oct/volume", self._len["volume"])

    def volume(self, i: int) -> np.ndarray:
        n = self._len["volume"]
        if not -n <= i < n:
            raise IndexError(f"volume {i}: the file holds {n} volumes")
        return self._read("oct/volume", i % n)

    @property
    def events(self) -> list[tuple[int, str, str]]:
        ev = self["events"]
        out = [(int(e["t_ns"]), _text(e["kind"]), _text(e["detail"])) for e in ev]
        last = (self.sidecar or {}).get("event")
        if last:  # the write error, as `rig recover` will append it
            out.append((int(last[0]), str(last[1]), str(last[2])))
        return out

    def close(self) -> None:
        f, self._f = getattr(self, "_f", None), None
        if f is not None:
            try:
                f.close()
            except Exception:
                pass
        view, self._view = getattr(self, "_view", None), None
        if view is not None:
            view.close()

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> Experiment:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Experiment({str(self.path)!r}, status={self.status!r}, volumes={self.n_volumes}, "
            f"wrench={self.n_wrench}, poses={self.n_poses}, events={self._len['event']})"
        )


def describe_intact(last: dict) -> str:
    """'last intact volume 55 (frame 55) at t=0.917 s, 1200 wrench records' and the like."""
    if not last.get("volumes"):
        w = last.get("wrench", 0)
        return f"no intact volume{f', {w} wrench records' if w else ''}"
    return (
        f"last intact volume {last['volume']} (frame {last['frame_index']}) at "
        f"t={last['volume_t_s']:.3f} s, {last['wrench']} wrench records"
    )


class _Cut:
    """An h5py dataset seen only up to n rows (the consistent part of a live file)."""

    def __init__(self, exp: Experiment, name: str, n: int):
        self._exp, self._name, self.n = exp, name, n
        ds = exp._f[name]
        self.shape = (n, *ds.shape[1:])
        self.dtype = ds.dtype

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key):
        read = self._exp._read
        if isinstance(key, slice):
            return read(self._name, slice(*key.indices(self.n)))
        if isinstance(key, int | np.integer):
            if not -self.n <= key < self.n:
                raise IndexError(f"volume {key}: the file holds {self.n} volumes")
            return read(self._name, int(key) % self.n)
        return read(self._name, slice(0, self.n))[key]


def open_experiment(path: str | os.PathLike, *, allow_truncated: bool = False) -> Experiment:
    return Experiment(path, allow_truncated=allow_truncated)
