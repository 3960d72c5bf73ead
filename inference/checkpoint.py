"""Checkpoint files of `rig train`: written atomically, read without running anything they hold.

Two kinds, each a `torch.save` zip archive of a dict of tensors and plain Python values (str, int,
float, bool, None, lists, tuples, dicts) and nothing else:

- the model checkpoint (`--out ckpt.pt`, format `octforce-checkpoint/1`): model name and args,
  EMA weights, p, f, representation, preprocessing, provenance; read by `rig evaluate`,
  `rig serve`, `rig session --estimate` (through `load_model` / `load_checkpoint`);
- the training state (`<out>.last.pt`, format `octforce-train-state/1`): raw weights, optimizer,
  EMA, epoch, step, best score, history; read by `rig train --resume` (`load_state`).

Before anything is loaded, the sizes the archive declares (what torch.load would allocate and
inflate) are checked against MAX_ARCHIVE_BYTES, so a small file of compressed zeros declaring
gigabytes is refused without allocating them. Reading uses `torch.load(weights_only=True)`: a pickle that names any other global (a crafted
file's `os.system`, a `__reduce__` calling a function) is refused before it is called. Whatever is
wrong with a file (missing, not a zip archive, a pickle of other objects, a bare state dict, wrong
keys or types, another format version, an unknown model, weights that do not fit the model) is one
`CheckpointError` whose message names the file and the problem.

Writing goes to a temporary file in the same folder, is flushed and fsynced, and then replaces the
old file with `os.replace`: a crash (or a full disk) while saving leaves the previous checkpoint
intact, never half a file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any

import numpy as np
import torch

from inference.archive import (  # noqa: F401  (re-exported: the names this module always had)
    MAX_ARCHIVE_BYTES,
    CheckpointError,
    _mib,
)
from inference.archive import check_archive as _check_archive

FORMAT = "octforce-checkpoint/1"
STATE_FORMAT = "octforce-train-state/1"
MAX_HISTORY = 1000  # p and f beyond this are not a model of ours (and would allocate p frames)
MAX_DEPTH = 4096  # preprocessing depth samples

# keys every model checkpoint has, with the type each must hold
_CHECKPOINT_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str,
    "model": str,
    "model_args": dict,
    "p": int,
    "f": int,
    "representation": str,
    "preprocessing": dict,
    "state_dict": dict,
}
_STATE_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str,
    "model_name": str,
    "model": dict,
    "optimizer": dict,
    "ema": dict,
    "epoch": int,
    "step": int,
    "best": (float, int),
    "history": list,
}


# ------------------------------------------------------------------------------------- writing


def to_plain(obj: Any, where: str = "checkpoint") -> Any:
    """`obj` with only what `torch.load(weights_only=True)` reads back: tensors, str, int, float,
    bool, None, and dicts, lists and tuples of them. Paths become str, numpy scalars Python
    numbers, numpy arrays tensors, dataclasses dicts; anything else is a TypeError naming where."""
    if obj is None or type(obj) in (bool, int, float, str):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, str):  # str subclasses (torch.__version__ is a TorchVersion)
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj))
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, int):  # int subclasses (IntEnum, ...)
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj), where)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise TypeError(f"{where}: key {k!r} ({type(k).__name__}) must be str or int")
            out[k] = to_plain(v, f"{where}[{k!r}]")
        return out
    if isinstance(obj, tuple):
        return tuple(to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, list):
        return [to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(
        f"{where}: {type(obj).__module__}.{type(obj).__qualname__} cannot go into a checkpoint "
        "(only tensors and plain Python values load without running code)"
    )


def save(obj: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write `obj` (made plain by `to_plain`) to `path` atomically: a temporary file in the same
    folder, fsynced, then `os.replace`. On any failure the old file is left as it was."""
    path = Path(path)
    plain = to_plain(obj)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(plain, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # the rename itself reaches the disk
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return path


# ------------------------------------------------------------------------------------- reading


def _unpickle_reason(e: BaseException) -> str:
    """What torch's weights-only refusal says the pickle wanted (`GLOBAL posix.system`), without
    its advice to allow-list it."""
    text = str(e)
    m = re.search(r"GLOBAL ([\w.]+)", text)
    if m:
        return f"it names GLOBAL {m.group(1)}"
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("WeightsUnpickler error:"):
            return s.removeprefix("WeightsUnpickler error:").strip()[:200]
    first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
    return first[:200]


def read(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The dict a checkpoint file holds, read with `weights_only=True`; CheckpointError for a
    file that is missing, not a torch zip archive, or holds anything but tensors and plain
    values (its code is never run)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(path, "no such file")
    if not path.is_file():
        raise CheckpointError(path, "not a file")
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror or e})") from None
    if not is_zip:
        raise CheckpointError(
            path, "not a checkpoint written by rig train (not a torch.save zip archive)"
        )
    _check_archive(path)
    from torch.torch_version import TorchVersion  # a str subclass older checkpoints hold

    try:
        with torch.serialization.safe_globals([TorchVersion]):
            obj = torch.load(path, map_location=device, weights_only=True)
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror or e})") from None
    except Exception as e:
        if "weights only" in str(e).lower() or "weightsunpickler" in str(e).lower():
            raise CheckpointError(
                path,
                "refused: it holds Python objects other than tensors and plain values, which "
                f"loading would have to run ({_unpickle_reason(e)})",
            ) from None
        raise CheckpointError(
            path, f"not a readable torch checkpoint ({type(e).__name__}: {_unpickle_reason(e)})"
        ) from None
    if not isinstance(obj, dict):
        raise CheckpointError(path, f"holds a {type(obj).__name__}, not a checkpoint dict")
    return obj


def _is_tensor_dict(d: Any) -> bool:
    return isinstance(d, dict) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in d.items()
    )


_KINDS = {FORMAT: "a model checkpoint", STATE_FORMAT: "a training state (<out>.last.pt)"}


def _check_format(path: Path, obj: dict, want: str) -> None:
    fmt = obj.get("format")
    if fmt == want:
        return
    kind = _KINDS[want]
    if fmt is None:
        if obj and _is_tensor_dict(obj):
            raise CheckpointError(
                path,
                "holds only a state dict (weights without the model name, p, f, representation "
                f"and preprocessing), not {kind} written by rig train",
            )
        raise CheckpointError(path, f"no 'format' field: not {kind} written by rig train")
    if fmt in _KINDS:
        raise CheckpointError(path, f"is {_KINDS[fmt]}, not {kind}")
    raise CheckpointError(path, f"format {fmt!r}: this version of rig reads {want!r}")


def _check_types(path: Path, obj: dict, keys: Mapping[str, Any]) -> None:
    missing = [k for k in keys if k not in obj]
    if missing:
        raise CheckpointError(path, f"missing {', '.join(map(repr, missing))}")
    for k, t in keys.items():
        v = obj[k]
        if isinstance(v, bool) or not isinstance(v, t):
            want = " or ".join(x.__name__ for x in (t if isinstance(t, tuple) else (t,)))
            raise CheckpointError(path, f"{k!r} is {type(v).__name__}, must be {want}")


def _check_int(path: Path, key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise CheckpointError(path, f"{key} = {v!r}: must be an integer {lo}..{hi}")
    return v


def validate_checkpoint(path: str | os.PathLike, ckpt: dict) -> dict:
    """`ckpt` if it is a model checkpoint of ours (format, keys, types, ranges); else
    CheckpointError naming what is wrong."""
    from inference import models
    from inference.data import REPRESENTATIONS, Preprocessing

    path = Path(path)
    _check_format(path, ckpt, FORMAT)
    _check_types(path, ckpt, _CHECKPOINT_KEYS)
    if ckpt["model"] not in models.NAMES:
        raise CheckpointError(
            path, f"model {ckpt['model']!r} is not one of the zoo ({', '.join(models.NAMES)})"
        )
    _check_int(path, "p", ckpt["p"], 1, MAX_HISTORY)
    _check_int(path, "f", ckpt["f"], 0, MAX_HISTORY)
    args = ckpt["model_args"]
    if set(args) - {"history"}:
        raise CheckpointError(path, f"model_args {sorted(args)}: only 'history' is known")
    if "history" in args:
        _check_int(path, "model_args.history", args["history"], 1, MAX_HISTORY)
    if ckpt["representation"] not in REPRESENTATIONS:
        raise CheckpointError(
            path,
            f"representation {ckpt['representation']!r}: must be one of "
            f"{', '.join(REPRESENTATIONS)}",
        )
    prep = ckpt["preprocessing"]
    known = {f.name for f in dataclasses.fields(Preprocessing)}
    if set(prep) - known:
        raise CheckpointError(
            path, f"preprocessing {sorted(prep)}: known fields are {sorted(known)}"
        )
    if "depth" in prep:
        _check_int(path, "preprocessing.depth", prep["depth"], 1, MAX_DEPTH)
    if not _is_tensor_dict(ckpt["state_dict"]):
        raise CheckpointError(path, "'state_dict' must map parameter names to tensors")
    return ckpt


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The validated model checkpoint dict (see module docstring)."""
    return validate_checkpoint(path, read(path, device))


def _fit(path: Path, what: str, load) -> None:
    try:
        load()
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        text = " ".join(str(e).split()) or type(e).__name__  # one line
        raise CheckpointError(
            path, f"{what}: {text[:240]}{'...' if len(text) > 240 else ''}"
        ) from None


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu"):
    """(model, checkpoint dict): the estimator a checkpoint describes, EMA weights, eval mode."""
    from inference import models

    path = Path(path)
    ckpt = load_checkpoint(path, device)
    model = models.build(ckpt["model"], **ckpt["model_args"])
    _fit(
        path,
        f"its weights do not fit a {ckpt['model']}",
        lambda: model.load_state_dict(ckpt["state_dict"]),
    )
    return model.to(device).eval(), ckpt


def load_state(
    path: str | os.PathLike, device: str | torch.device = "cpu", model_name: str | None = None
) -> dict:
    """The validated training state dict of `<out>.last.pt` (for resume); with `model_name`, it
    must be that model's."""
    path = Path(path)
    st = read(path, device)
    _check_format(path, st, STATE_FORMAT)
    _check_types(path, st, _STATE_KEYS)
    if model_name is not None and st["model_name"] != model_name:
        raise CheckpointError(
            path, f"a training state of {st['model_name']!r}, not of {model_name!r}"
        )
    if not _is_tensor_dict(st["model"]):
        raise CheckpointError(path, "'model' must map parameter names to tensors")
    ema = st["ema"]
    if not {"decay", "updates", "shadow"} <= set(ema) or not _is_tensor_dict(ema["shadow"]):
        raise CheckpointError(path, "'ema' must hold decay, updates and a tensor 'shadow'")
    _check_int(path, "epoch", st["epoch"], 0, 2**62)
    _check_int(path, "step", st["step"], 0, 2**62)
    _check_int(path, "ema.updates", ema["updates"], 0, 2**62)
    if isinstance(ema["decay"], bool) or not isinstance(ema["decay"], float | int):
        raise CheckpointError(path, f"ema.decay = {ema['decay']!r}: must be a number")
    if not (math.isfinite(st["best"]) or st["best"] == math.inf):
        raise CheckpointError(path, f"best = {st['best']!r}: must be a number or inf")
    return st


def apply_state(path: str | os.PathLike, st: dict, model, optimizer, ema) -> None:
    """Load a validated training state into model, optimizer and EMA (CheckpointError when its
    tensors do not fit them)."""
    path = Path(path)
    _fit(path, "its weights do not fit the model", lambda: model.load_state_dict(st["model"]))
    _fit(
        path, "its optimizer state does not fit", lambda: optimizer.load_state_dict(st["optimizer"])
    )
    _fit(path, "its EMA does not fit the model", lambda: _load_ema(ema, st["ema"], model))


def _load_ema(ema, state: dict, model) -> None:
    want = model.state_dict()
    shadow = state["shadow"]
    if set(shadow) != set(want):
        raise ValueError(f"EMA keys differ from the model's ({len(shadow)} vs {len(want)})")
    for k, v in shadow.items():
        if v.shape != want[k].shape:
            raise ValueError(f"EMA {k}: shape {tuple(v.shape)}, model {tuple(want[k].shape)}")
    ema.load_state_dict(state)
