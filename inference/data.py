"""Datasets over experiment files: windows of preprocessed OCT frames and their force labels.

An experiment file (schema 1, docs/design.md) is read through the recorder's reader
(`recorder.reader.open_experiment`: bounded, SWMR for a live file, refuses a foreign or truncated
one); the dataset paths come from the recorder's layout table (`recorder.writer.STREAMS`): the
volume stream's volumes and the label stream's force and valid columns. A sample of history p and
horizon f ends at frame i and is labelled with the force of frame i + f: windows never cross
experiments and skip invalid labels. Representations: "volume" (downsampled, min-max normalised
volumes), "pseudo" (pseudo volumes from full-depth depth maps), "depth" (depth maps), and
single-frame "volume1", "pseudo1", "depth1" (the newest frame of the same windows, as the paper's
3D-S/2D-S models).

The preprocessing is `inference.preprocess.model_frame`, the very function the streaming
estimator runs per volume. It runs once per experiment and parameter set; its result is cached in
a sidecar HDF5 file (`exp-000.h5` -> `exp-000.cache-<key>.h5`, or in `cache_dir`) whose key
hashes the parameters and the source file's identity (name, size, mtime).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from inference.preprocess import REPRESENTATIONS, base_representation, model_frame, windows  # noqa: F401
from recorder.writer import STREAMS

# 2: volumes downsampled one at a time (model_frame), bit-identical to the estimator's frames
CACHE_VERSION = 2
_CHUNK = 32  # raw volumes read at a time (about 28 MB)


def _stream_path(stream: str, leaf: str) -> str:
    """The dataset path of column `leaf` of `stream` in the recorder's layout table."""
    for name in STREAMS[stream]:
        if name.rsplit("/", 1)[-1] == leaf:
            return name
    raise KeyError(f"recorder.writer.STREAMS[{stream!r}] has no column {leaf!r}")


LABEL_FORCE = _stream_path("label", "force")  # (N,) float32 N, NaN where invalid
LABEL_VALID = _stream_path("label", "valid")  # (N,) bool


@dataclass(frozen=True)
class Preprocessing:
    """Parameters of the preprocessing; stored in checkpoints, part of the cache key."""

    depth: int = 32  # depth samples after downsampling (volumes and pseudo volumes)

    def to_dict(self) -> dict:
        return asdict(self)


def representation_for(input_kind: str, pseudo: bool = False) -> str:
    """The dataset representation that feeds a model whose `input_kind` is given."""
    base, single = input_kind.removesuffix("1"), input_kind.endswith("1")
    if pseudo:
        if base != "volume":
            raise ValueError(f"pseudo volumes feed volume models, not {input_kind!r} models")
        base = "pseudo"
    return base + ("1" if single else "")


def find_experiments(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Experiment files: each path is a file, a folder of `*.h5` (a session's folder), or a
    folder of such folders (`rig session --out DIR` writes `DIR/<session-id>/exp-NNN.h5`);
    cache sidecars excluded."""
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found += sorted(q for q in p.glob("*.h5") if ".cache-" not in q.name)
            found += sorted(q for q in p.glob("*/*.h5") if ".cache-" not in q.name)
        elif p.is_file():
            found.append(p)
        else:
            raise FileNotFoundError(f"no experiment file or folder at {p}")
    if not found:
        raise FileNotFoundError(f"no experiment files (*.h5) in {', '.join(map(str, paths))}")
    return found


def experiment_name(path: Path) -> str:
    return Path(path).stem


def _open(path: Path):
    """Through the recorder's reader: bounded (never hangs), and a truncated, foreign or damaged
    file raises recorder.reader.ExperimentFileError naming it; data never written never comes."""
    from recorder.reader import open_experiment

    return open_experiment(path)


def cache_path(source: Path, base: str, prep: Preprocessing, cache_dir: Path | None = None) -> Path:
    st = source.stat()
    ident = {"name": source.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    blob = json.dumps([CACHE_VERSION, base, prep.to_dict(), ident], sort_keys=True)
    key = hashlib.sha1(blob.encode()).hexdigest()[:12]
    folder = Path(cache_dir) if cache_dir is not None else source.parent
    return folder / f"{source.stem}.cache-{base}-{key}.h5"


@dataclass
class Experiment:
    name: str
    path: Path
    frames: np.ndarray  # (N, ...) float32, preprocessed
    force: np.ndarray  # (N,) float32, N
    valid: np.ndarray  # (N,) bool


def load_experiment(
    path: Path, base: str, prep: Preprocessing = Preprocessing(), cache_dir: Path | None = None
) -> Experiment:
    """Preprocessed frames and labels of one experiment, from the sidecar cache when it is fresh."""
    path = Path(path)
    cpath = cache_path(path, base, prep, cache_dir)
    with _open(path) as f:
        n = f.n_labels  # the reader cuts the label stream to its columns and to the volumes
        force = np.asarray(f[LABEL_FORCE][:n], dtype=np.float32)
        valid = np.asarray(f[LABEL_VALID][:n], dtype=bool)
        if cpath.exists():
            with h5py.File(cpath, "r") as c:
                frames = c["frames"][()]
            if len(frames) >= n:
                return Experiment(experiment_name(path), path, frames[:n], force[:n], valid[:n])
        vol = f.volumes
        parts = [model_frame(vol[i : i + _CHUNK], base, prep.depth) for i in range(0, n, _CHUNK)]
    frames = np.concatenate(parts) if parts else np.zeros((0,), np.float32)
    cpath.parent.mkdir(parents=True, exist_ok=True)
    tmp = cpath.with_name(f"{cpath.name}.{os.getpid()}.tmp")
    with h5py.File(tmp, "w") as c:  # written aside and renamed: parallel ranks never see halves
        c.create_dataset("frames", data=frames, chunks=(1, *frames.shape[1:]) if n else None)
        c.attrs["source"] = path.name
        c.attrs["representation"] = base
        c.attrs["preprocessing"] = json.dumps(prep.to_dict())
    os.replace(tmp, cpath)
    return Experiment(experiment_name(path), path, frames, force[:n], valid[:n])


def window_ends(valid: np.ndarray, p: int, f: int) -> np.ndarray:
    """Newest-frame indices i of the windows [i-p+1, i] inside one experiment whose label i+f is
    valid (`inference.preprocess.windows`, filtered by the labels)."""
    w = windows(len(valid), p, f)
    return w.inputs[valid[w.targets], -1] if len(w.targets) else w.targets


class ForceDataset(Dataset):
    """(x, y) samples: x float32 shaped for the model's input, y the force (N) at frame i + f."""

    def __init__(
        self,
        experiments: Sequence[str | os.PathLike],
        representation: str = "volume",
        p: int = 6,
        f: int = 0,
        prep: Preprocessing = Preprocessing(),
        cache_dir: str | os.PathLike | None = None,
    ) -> None:
        if p < 1 or f < 0:
            raise ValueError(f"history p must be >= 1 and horizon f >= 0, got p={p}, f={f}")
        self.base = base_representation(representation)
        self.single = representation.endswith("1")
        self.representation, self.p, self.f, self.prep = representation, p, f, prep
        cdir = Path(cache_dir) if cache_dir is not None else None
        self.experiments = [load_experiment(Path(e), self.base, prep, cdir) for e in experiments]
        index = []
        for k, exp in enumerate(self.experiments):
            ok = exp.valid & np.isfinite(exp.force)
            ends = window_ends(ok, p, f)
            index.append(np.stack([np.full_like(ends, k), ends], axis=1))
        self.index = np.concatenate(index) if index else np.zeros((0, 2), np.int64)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.experiments]

    def __len__(self) -> int:
        return len(self.index)

    def key(self, item: int) -> tuple[str, int]:
        """(experiment, labelled frame index): aligns samples of models with different p."""
        k, i = self.index[item]
        return self.experiments[k].name, int(i) + self.f

    def targets(self) -> np.ndarray:
        return np.array([self.experiments[k].force[i + self.f] for k, i in self.index], np.float32)

    def __getitem__(self, item: int) -> tuple[torch.Tensor, torch.Tensor]:
        k, i = self.index[item]
        exp = self.experiments[k]
        x = exp.frames[i] if self.single else exp.frames[i - self.p + 1 : i + 1]
        return torch.from_numpy(np.ascontiguousarray(x)), torch.tensor(exp.force[i + self.f])


def kfold(names: Sequence[str], k: int, fold: int) -> tuple[list[str], list[str]]:
    """Split experiments into (train, test) for fold `fold` of k (sorted names, round robin), as
    the paper's cross-validation by experiment."""
    if not 0 <= fold < k or k < 2 or k > len(names):
        raise ValueError(
            f"k-fold: need 2 <= k <= {len(names)} and 0 <= fold < k, got k={k}, {fold=}"
        )
    order = sorted(names)
    test = order[fold::k]
    return [n for n in order if n not in test], test


def qualified_name(path: Path) -> str:
    """`<session-id>/exp-NNN`: unambiguous over sessions, which all number from exp-000."""
    return f"{Path(path).parent.name}/{Path(path).stem}"


def split(paths: Sequence[Path], val: Sequence[str]) -> tuple[list[Path], list[Path]]:
    """(train, val) files; each val names one experiment: its stem (`exp-002`), its session
    and stem (`S01/exp-002`, needed when several sessions have an exp-002), or its file. A name
    that matches none, or more than one, is a ValueError naming the candidates."""
    chosen: list[Path] = []
    for v in val:
        key = str(v).removesuffix(".h5")
        hits = [p for p in paths
                if key in (p.stem, qualified_name(p)) or Path(v).resolve() == p.resolve()]  # fmt: skip
        if not hits:
            names = sorted({qualified_name(p) for p in paths})
            shown = ", ".join(names[:12]) + (
                f", ... ({len(names)} in all)" if len(names) > 12 else ""
            )
            raise ValueError(f"--val {v}: no such experiment among {shown}")
        if len(hits) > 1:
            raise ValueError(
                f"--val {v}: {len(hits)} experiments have that name "
                f"({', '.join(qualified_name(p) for p in hits[:6])}); name one as SESSION/{key}"
            )
        chosen.append(hits[0])
    held = set(chosen)
    return [p for p in paths if p not in held], sorted(held, key=experiment_name)
