"""Read an experiment file: finished, still being written (SWMR), or left by a killed writer.

A file being written (or cut off mid-flush) can show a stream's columns at different lengths;
each stream is cut to its shortest column so rows line up, and /label to the volumes it labels.
Volumes stay on disk (`exp.volume(i)`, `exp.volumes[a:b]`); everything else is numpy.

    open_experiment(path) -> Experiment   (a context manager)
        .schema .session_id .experiment_index .software_version .created_utc .status
        .config_text .trajectory (dict) .counters (dict) .estimator (dict) .attrs (all root attrs)
        exp["force/tip"] ... any dataset path -> ndarray;  .n_volumes .n_wrench .n_poses
        .n_estimates (rows of /estimate/*: empty in sessions run without an estimator)
        .volume(i) -> (32, 32, 430) uint16;  .volumes (h5py dataset, cut to n_volumes)
        .events -> list of (t_ns, kind, detail);  .refresh() (re-read a live file);  .close()
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from recorder.writer import LAYOUT, SCHEMA, STREAMS

try:  # registers the Blosc filters, for files written with compression "blosc-*"
    import hdf5plugin  # noqa: F401
except ImportError:
    pass


def _text(v: Any) -> str:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


class Experiment:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r", libver="latest", swmr=True)
        except OSError:
            self._f = h5py.File(self.path, "r")
        schema = int(self._f.attrs.get("schema", -1))
        if schema != SCHEMA:
            self._f.close()
            raise ValueError(f"{self.path}: schema = {schema}, expected {SCHEMA}")
        self.schema = schema
        self.refresh()

    def refresh(self) -> None:
        """Re-read lengths and attributes (a live file grows between calls)."""
        f = self._f
        if f.swmr_mode:
            for name in LAYOUT:
                if name in f:
                    f[name].refresh()
        self.attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
        self._len = {}
        for stream, names in STREAMS.items():
            # a stream missing from the file (older writers had no /estimate) reads as empty
            self._len[stream] = min(f[n].shape[0] if n in f else 0 for n in names)
        self._len["label"] = min(self._len["label"], self._len["volume"])
        self._cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ metadata
    @property
    def status(self) -> str:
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
                self._cache[name] = self._f[name][:n]
            else:
                row = LAYOUT[name][1] or ()
                self._cache[name] = np.zeros((0, *row), dtype=LAYOUT[name][0])
        return self._cache[name]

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
    def volumes(self) -> h5py.Dataset:
        return _Cut(self._f["oct/volume"], self._len["volume"])

    def volume(self, i: int) -> np.ndarray:
        n = self._len["volume"]
        if not -n <= i < n:
            raise IndexError(f"volume {i}: the file holds {n} volumes")
        return self._f["oct/volume"][i % n]

    @property
    def events(self) -> list[tuple[int, str, str]]:
        ev = self["events"]
        return [(int(e["t_ns"]), _text(e["kind"]), _text(e["detail"])) for e in ev]

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Experiment:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Experiment({str(self.path)!r}, status={self.status!r}, volumes={self.n_volumes}, "
            f"wrench={self.n_wrench}, poses={self.n_poses}, events={self._len['event']})"
        )


class _Cut:
    """An h5py dataset seen only up to n rows (the consistent part of a live file)."""

    def __init__(self, ds: h5py.Dataset, n: int):
        self._ds, self.n = ds, n
        self.shape = (n, *ds.shape[1:])
        self.dtype = ds.dtype

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key):
        if isinstance(key, slice):
            return self._ds[slice(*key.indices(self.n))]
        if isinstance(key, int | np.integer):
            if not -self.n <= key < self.n:
                raise IndexError(f"volume {key}: the file holds {self.n} volumes")
            return self._ds[int(key) % self.n]
        return self._ds[: self.n][key]


def open_experiment(path: str | Path) -> Experiment:
    return Experiment(path)
