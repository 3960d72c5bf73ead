"""An experiment file announced to a RunEngine as ophyd-async's HDF writers announce theirs.

One `FileStream` per group of datasets that share a row count (the wrench records, the volumes):
it is Collectable and WritesStreamAssets, so `declare_stream(s, name=..., collect=True)` makes its
descriptor (every key `external: "STREAM:"`) and `collect(s, name=...)` emits one StreamResource
per dataset (`mimetype` application/x-hdf5, the file's `uri`, `parameters.dataset` its path in the
file, `chunk_shape`) and one StreamDatum over all its rows. A Tiled or databroker consumer finds
the data from these alone.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from pathlib import Path
from typing import Any

import h5py

from rig.bluesky import INSTALL_HINT

try:
    from event_model import ComposeStreamResource, DataKey
except ImportError as e:  # the extra is not installed (event-model comes with bluesky)
    raise ImportError(f"rig.bluesky needs event-model ({e}): {INSTALL_HINT}") from e

MIMETYPE = "application/x-hdf5"

# stream name (after the rig's name) -> (data key, dataset in the experiment file)
STREAMS: dict[str, tuple[tuple[str, str], ...]] = {
    "force": (
        ("force_t_ns", "force/t_ns"),
        ("force_tip", "force/tip"),
        ("force_tip_magnitude", "force/tip_magnitude"),
        ("force_ft_sequence", "force/ft_sequence"),
    ),
    "oct": (
        ("oct_t_ns", "oct/t_ns"),
        ("oct_frame_index", "oct/frame_index"),
        ("oct_volume", "oct/volume"),
        ("label_force", "label/force"),
        ("label_valid", "label/valid"),
    ),
}


class FileStream:
    """Datasets of one file with the same number of rows, as one collectable stream."""

    parent = None

    def __init__(self, name: str, path: Path, datasets: Sequence[tuple[str, str]]):
        self.name = name
        self.path = Path(path).resolve()
        self.uri = self.path.as_uri()
        self.rows = 0
        self._keys: dict[str, DataKey] = {}
        self._bundles = []
        compose = ComposeStreamResource()
        with h5py.File(self.path, "r") as f:
            rows = {f[ds].shape[0] for _, ds in datasets}
            if len(rows) != 1:
                raise ValueError(f"{self.path}: datasets {datasets} have row counts {rows}")
            self.rows = rows.pop()
            for key, ds in datasets:
                d = f[ds]
                shape = tuple(int(n) for n in d.shape[1:])
                chunks = tuple(int(n) for n in (d.chunks or d.shape))
                self._keys[key] = DataKey(
                    source=f"{self.uri}#/{ds}",
                    shape=[1, *shape],
                    dtype="array" if shape else "number",
                    dtype_numpy=d.dtype.str,
                    external="STREAM:",
                    units=_units(d),
                )
                self._bundles.append(
                    compose(
                        mimetype=MIMETYPE,
                        uri=self.uri,
                        data_key=key,
                        parameters={"dataset": f"/{ds}", "chunk_shape": chunks},
                    )
                )

    def describe_collect(self) -> dict[str, DataKey]:
        return dict(self._keys)

    def get_index(self) -> int:
        return self.rows

    async def collect_asset_docs(self, index: int | None = None) -> AsyncIterator[Any]:
        stop = self.rows if index is None else min(int(index), self.rows)
        for b in self._bundles:
            yield "stream_resource", b.stream_resource_doc
        if stop > 0:
            for b in self._bundles:
                yield "stream_datum", b.compose_stream_datum({"start": 0, "stop": stop})


def _units(d: h5py.Dataset) -> str:
    u = d.attrs.get("units", "")
    if isinstance(u, bytes):
        u = u.decode()
    if not isinstance(u, str):  # one unit per column: "N, N, N" is still one string
        u = ", ".join(x.decode() if isinstance(x, bytes) else str(x) for x in u)
    return u


def file_streams(prefix: str, path: Path) -> list[FileStream]:
    """The experiment file's streams, named `<prefix>_force` and `<prefix>_oct`."""
    return [FileStream(f"{prefix}_{s}", path, ds) for s, ds in STREAMS.items()]
