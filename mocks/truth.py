"""The mock rig's truth file: what really happened, on the host clock, to measure the stack against.

Layout (docs/design.md, The mock rig and its truth; every time is host `time.monotonic_ns()`):

    /tip/t_ns (K,) int64  /tip/force (K, 3) N, tip frame  /tip/indentation (K,) mm
    /netft/t_send_ns (M,) int64  /netft/rdt_sequence /netft/ft_sequence (M,) uint32
    /netft/counts (M, 6) int32  /netft/wrench_true (M, 6) float64
    /oct/t_send_ns /oct/frame_index /oct/t_mid_ns (N,) int64
    /hexapod/t_recv_ns (C,) int64  /hexapod/command (C,) fixed-length ASCII (S256)

The writer is called from many mock threads at once; each call appends one row to an in-memory
buffer under a lock, and a background thread writes the buffers out and flushes (SWMR) every
`flush_interval_s`, so a mock thread never waits on the disk. Commands are stored as fixed-length
strings because SWMR readers handle fixed-size rows safely; a command longer than 255 bytes is
truncated and counted in the `truncated_commands` attribute at close.

    TruthWriter(path, flush_interval_s=0.25, attrs=None)   attrs: the world's hidden truth
                                                            (mocks.rig.truth_attrs)
        .tip(t_ns, force_xyz, indentation_mm)
        .netft_sent(t_send_ns, rdt_sequence, ft_sequence, counts, wrench_true)
        .oct_sent(t_send_ns, frame_index, t_mid_ns)
        .hexapod_command(t_recv_ns, text)
        .flush(); .close()
    open_truth(path) -> Truth   (truth["tip/force"], truth.tip.force, ...; works on a live file)
"""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np

SCHEMA = 1
COMMAND_BYTES = 256

# name -> (dtype, row shape, units)
LAYOUT: dict[str, dict[str, tuple[str, tuple[int, ...], str]]] = {
    "tip": {
        "t_ns": ("i8", (), "ns"),
        "force": ("f8", (3,), "N"),
        "indentation": ("f8", (), "mm"),
    },
    "netft": {
        "t_send_ns": ("i8", (), "ns"),
        # when the mock really put the record on its link: later than t_send_ns (the device's
        # scheduled send tick) when the mock's own loop woke late; that lateness is the mock's,
        # not the stack's, so latency budgets are measured from here
        "t_emit_ns": ("i8", (), "ns"),
        "rdt_sequence": ("u4", (), "1"),
        "ft_sequence": ("u4", (), "1"),
        "counts": ("i4", (6,), "counts"),
        "wrench_true": ("f8", (6,), "N,N,N,N*m,N*m,N*m"),
    },
    "oct": {
        "t_send_ns": ("i8", (), "ns"),
        "frame_index": ("i8", (), "1"),
        "t_mid_ns": ("i8", (), "ns"),
    },
    "hexapod": {
        "t_recv_ns": ("i8", (), "ns"),
        "command": (f"S{COMMAND_BYTES}", (), ""),
    },
}


class TruthWriter:
    """Thread-safe, buffered appender of the truth layout; a background thread does the I/O."""

    def __init__(
        self,
        path: str | Path,
        *,
        flush_interval_s: float = 0.25,
        chunk_rows: int = 4096,
        attrs: dict | None = None,
    ):
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self._lock = threading.Lock()  # guards the buffers
        self._io = threading.Lock()  # guards the file
        self._buf: dict[str, dict[str, list]] = {
            g: {n: [] for n in fields} for g, fields in LAYOUT.items()
        }
        self.truncated_commands = 0
        self._f = h5py.File(self.path, "w", libver="latest")
        self._f.attrs["schema"] = SCHEMA
        self._f.attrs["clock"] = "host time.monotonic_ns()"
        for name, value in (attrs or {}).items():  # the world's hidden truth (mocks.rig)
            self._f.attrs[name] = value
        self._ds: dict[str, dict[str, h5py.Dataset]] = {}
        for group, fields in LAYOUT.items():
            g = self._f.create_group(group)
            self._ds[group] = {}
            for name, (dtype, shape, units) in fields.items():
                d = g.create_dataset(
                    name,
                    shape=(0, *shape),
                    maxshape=(None, *shape),
                    dtype=dtype,
                    chunks=(chunk_rows, *shape),
                )
                if units:
                    d.attrs["units"] = units
                self._ds[group][name] = d
        self._f["tip/force"].attrs["frame"] = (
            "needle tip (z along the needle, x from platform x; as recorder.transform)"
        )
        self._f["netft/wrench_true"].attrs["frame"] = "sensor"
        self._f.swmr_mode = True
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-flush", daemon=True)
        self._thread.start()

    # --- appenders (any thread) ---------------------------------------------------------------
    def tip(self, t_ns: int, force_xyz, indentation_mm: float) -> None:
        f = np.asarray(force_xyz, dtype=np.float64).reshape(3)
        with self._lock:
            b = self._buf["tip"]
            b["t_ns"].append(int(t_ns))
            b["force"].append(f)
            b["indentation"].append(float(indentation_mm))

    def netft_sent(
        self,
        t_send_ns: int,
        rdt_sequence: int,
        ft_sequence: int,
        counts,
        wrench_true,
        t_emit_ns: int | None = None,
    ):
        c = np.asarray(counts, dtype=np.int32).reshape(6)
        w = np.asarray(wrench_true, dtype=np.float64).reshape(6)
        with self._lock:
            b = self._buf["netft"]
            b["t_send_ns"].append(int(t_send_ns))
            b["t_emit_ns"].append(
                int(t_send_ns if t_emit_ns is None else max(t_emit_ns, t_send_ns))
            )
            b["rdt_sequence"].append(int(rdt_sequence) & 0xFFFFFFFF)
            b["ft_sequence"].append(int(ft_sequence) & 0xFFFFFFFF)
            b["counts"].append(c)
            b["wrench_true"].append(w)

    def oct_sent(self, t_send_ns: int, frame_index: int, t_mid_ns: int) -> None:
        with self._lock:
            b = self._buf["oct"]
            b["t_send_ns"].append(int(t_send_ns))
            b["frame_index"].append(int(frame_index))
            b["t_mid_ns"].append(int(t_mid_ns))

    def hexapod_command(self, t_recv_ns: int, text: str | bytes) -> None:
        raw = text.encode("ascii", "replace") if isinstance(text, str) else bytes(text)
        with self._lock:
            if len(raw) >= COMMAND_BYTES:
                raw = raw[: COMMAND_BYTES - 1]
                self.truncated_commands += 1
            b = self._buf["hexapod"]
            b["t_recv_ns"].append(int(t_recv_ns))
            b["command"].append(raw)

    # --- I/O ----------------------------------------------------------------------------------
    def flush(self) -> None:
        """Write every buffered row and flush the file (SWMR readers see it afterwards)."""
        with self._lock:
            taken = {}
            for group, cols in self._buf.items():
                if cols[next(iter(cols))]:
                    taken[group] = cols
                    self._buf[group] = {n: [] for n in cols}
        with self._io:
            if self._closed:
                return
            for group, cols in taken.items():
                for name, rows in cols.items():
                    dtype, shape, _ = LAYOUT[group][name]
                    arr = np.asarray(rows, dtype=dtype).reshape(len(rows), *shape)
                    d = self._ds[group][name]
                    n = d.shape[0]
                    d.resize(n + len(arr), axis=0)
                    d[n:] = arr
            self._f.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            self.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._stop.set()
        self._thread.join()
        self.flush()
        with self._io:
            self._f.attrs["truncated_commands"] = self.truncated_commands
            self._f.flush()
            self._f.close()
            self._closed = True

    def __enter__(self) -> TruthWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Truth(dict):
    """`truth["tip/force"]` or `truth.tip.force`: numpy arrays, equal length within a group;
    `truth.attrs`: the file's attributes (the world's hidden truth: `tool_mass_kg`, ...)."""

    attrs: dict

    def __getattr__(self, group: str) -> SimpleNamespace:
        if group.startswith("_") or group not in LAYOUT:
            raise AttributeError(group)
        return SimpleNamespace(**{n: self[f"{group}/{n}"] for n in LAYOUT[group]})


def _plain(value):
    """An HDF5 attribute as a plain Python value (arrays as lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def open_truth(path: str | Path) -> Truth:
    """Read a truth file, finished or still being written (SWMR), into numpy arrays.

    A live file may show a group's columns at different lengths mid-flush; each group is cut to
    its shortest column so rows always line up. Commands are decoded to str.
    """
    try:
        f = h5py.File(path, "r", libver="latest", swmr=True)
    except OSError:
        f = h5py.File(path, "r")
    out = Truth()
    with f:
        out.attrs = {k: _plain(v) for k, v in f.attrs.items()}
        schema = int(f.attrs.get("schema", -1))
        if schema != SCHEMA:
            raise ValueError(f"{path}: truth schema = {schema}, expected {SCHEMA}")
        for group, fields in LAYOUT.items():
            ds = {n: f[f"{group}/{n}"] for n in fields}
            if f.swmr_mode:
                for d in ds.values():
                    d.refresh()
            n = min(d.shape[0] for d in ds.values())
            for name, d in ds.items():
                arr = d[:n]
                if name == "command":
                    arr = np.array([x.decode("ascii", "replace") for x in arr], dtype=str)
                out[f"{group}/{name}"] = arr
    return out
