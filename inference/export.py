"""A checkpoint as a file other runtimes can run: ONNX (onnxruntime, TensorRT, OpenVINO, ...) or
TorchScript (libtorch, without this stack's code).

What is exported is the window model: input `window`, float32 `(batch, T, *frame)`, the
preprocessed frames oldest first exactly as `inference.preprocess.model_frame` yields them (T = p
for temporal models, 1 for the single-frame ones, which take the newest frame); output `force_n`,
float32 `(batch,)`, the force in N for the newest frame + f. The zoo's models output N directly
(training regresses the labels in N, no scale or offset is stored), so the exported graph is the
checkpoint's own forward, EMA weights, eval mode: the number the live estimator publishes for the
same window. The batch axis is dynamic; the frame shape is fixed at export (`volume_xy`).

Every file is checked before it is kept: it is loaded back (onnxruntime for ONNX, torch.jit.load
for TorchScript) and run at batch 1 and 3 against the checkpoint's forward; more than `TOLERANCE_N`
apart is an ExportError and nothing is written. The file goes to a temporary name in the output
folder and is renamed into place; an existing output is refused unless `force`.

Metadata (`read_metadata`): ONNX `metadata_props`, one key per field (strings; numbers and dicts as
JSON); TorchScript the same fields as one JSON in `_extra_files["octforce.json"]`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import logging
import os
import re
import tempfile
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

FORMATS = ("onnx", "torchscript")
EXPORT_FORMAT = "octforce-export/1"
OPSET = 18  # ONNX opset: onnxruntime >= 1.14, TensorRT 8.6+, OpenVINO 2023+ all run it
TOLERANCE_N = 1e-4  # exported file vs the checkpoint's forward, max over a check batch
EXTRA_HINT = "pip install 'octforce-rig[export]'"
TS_EXTRA = "octforce.json"  # TorchScript _extra_files entry
INPUT, OUTPUT = "window", "force_n"
DEFAULT_XY = (32, 32)  # [oct] shape's default x, y
_JSON_KEYS = ("p", "f", "window", "input_shape", "preprocessing", "opset", "tolerance_n")


class ExportError(RuntimeError):
    """The model could not be exported, or the exported file disagrees with the checkpoint;
    names the model and the reason. Nothing was written. Exit status 1."""

    exit_code = 1


class ExportUnavailable(RuntimeError):
    """The 'export' extra (onnx, onnxscript, onnxruntime) is not installed: exit status 2."""

    exit_code = 2


class ExportFileError(ValueError):
    """A file that is not an export of ours (read_metadata): exit status 3."""

    exit_code = 3

    def __init__(self, path, problem: str) -> None:
        self.path, self.problem = str(path), problem
        super().__init__(f"export {path}: {problem}")


def _require(module: str, why: str):
    """Import an optional module of the 'export' extra, or say which extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ExportUnavailable(
            f"{why} needs the 'export' extra ({e.name or module} is missing): {EXTRA_HINT}"
        ) from None


class WindowModel(nn.Module):
    """The checkpoint's model behind one input shape: (batch, T, *frame) -> (batch,) N."""

    def __init__(self, model: nn.Module, single: bool) -> None:
        super().__init__()
        self.model = model
        self.single = single

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        x = window[:, -1] if self.single else window
        return self.model(x).reshape(-1)


def frame_shape(representation: str, depth: int, volume_xy: Sequence[int] = DEFAULT_XY) -> tuple:
    """One preprocessed frame's shape: (x, y, depth) for volumes and pseudo volumes, (x, y) for
    depth maps (`model_frame`)."""
    from inference.preprocess import base_representation

    x, y = (int(v) for v in volume_xy)
    if x < 1 or y < 1:
        raise ValueError(f"volume_xy = {tuple(volume_xy)}: both must be >= 1")
    base = base_representation(representation)
    return (x, y) if base == "depth" else (x, y, int(depth))


def file_digest(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (the checkpoint an export came from)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def stack_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("octforce-rig")
    except PackageNotFoundError:
        return "unknown"


def check_input(n: int, t: int, shape: tuple, seed: int = 0) -> torch.Tensor:
    """A deterministic (n, t, *shape) window in [0, 1] (the range min-max normalised frames and
    depth maps take)."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, t, *shape), generator=g, dtype=torch.float32)


# ------------------------------------------------------------------------------- exporting


@contextlib.contextmanager
def _quiet(buf: io.StringIO):
    """The exporters' progress prints, log lines and deprecation warnings into `buf`, off the
    command's output (a failure is said by the exception)."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with (
            warnings.catch_warnings(),
            contextlib.redirect_stdout(buf),
            contextlib.redirect_stderr(buf),
        ):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    if len(text) > 300:
        text = text[:300] + "..."
    return f"{type(e).__name__}: {text}"


def _onnx_reason(e: BaseException) -> str:
    """The exporter's cause in one line: the op without an ONNX translation when that is it,
    else the first line of its exception summary."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    m = re.search(r"No ONNX function found for <OpOverload\(op='([^']+)'", text)
    if m:
        return (
            f"op {m.group(1)} has no ONNX translation (a custom op; --format torchscript keeps it)"
        )
    _, _, summary = text.partition("## Exception summary")
    for line in summary.splitlines():
        line = line.strip()
        m = re.match(r"<class '(?:[\w.]+\.)?(\w+)'>: (.*)", line)
        if m:
            cause = f"{m.group(1)}: {m.group(2)}"
            return cause[:300] + ("..." if len(cause) > 300 else "")
    return _reason(e)


def onnx_model(module: nn.Module, example: torch.Tensor, name: str, opset: int = OPSET):
    """`module` as an ONNX model (torch.onnx's dynamo exporter, dynamic batch axis), checked by
    onnx.checker; ExportError naming `name` and the reason when the exporter cannot."""
    onnx = _require("onnx", "--format onnx")
    _require("onnxscript", "--format onnx")
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    buf = io.StringIO()
    try:
        with _quiet(buf), torch.no_grad():
            prog = torch.onnx.export(
                module, (example,), dynamo=True, opset_version=opset, input_names=[INPUT],
                output_names=[OUTPUT], dynamic_shapes=({0: batch},), external_data=False,
                verbose=False,
            )  # fmt: skip
        proto = prog.model_proto
        onnx.checker.check_model(proto)
    except ExportUnavailable:
        raise
    except Exception as e:
        raise ExportError(f"model {name} cannot be exported to ONNX: {_onnx_reason(e)}") from None
    return proto


def torchscript_module(module: nn.Module, example: torch.Tensor, name: str):
    """`module` traced to TorchScript (the time loop unrolled to the fixed T); ExportError naming
    `name` and the reason when tracing fails."""
    buf = io.StringIO()
    try:
        with _quiet(buf), torch.no_grad():
            return torch.jit.trace(module, (example,), check_trace=True)
    except Exception as e:
        raise ExportError(f"model {name} cannot be traced to TorchScript: {_reason(e)}") from None


def _onnx_run(data: bytes):
    ort = _require("onnxruntime", "checking the ONNX file")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    return lambda x: sess.run([OUTPUT], {INPUT: x.numpy()})[0]


def _torchscript_run(data: bytes):
    ts = torch.jit.load(io.BytesIO(data), map_location="cpu")

    def run(x):
        with torch.no_grad():
            return ts(x).numpy()

    return run


def _verify(name: str, fmt: str, data: bytes, module: nn.Module, t: int, shape: tuple) -> float:
    """The max |difference| (N) between the exported file, loaded back, and `module` at batch 1
    and 3; ExportError beyond TOLERANCE_N."""
    try:
        run = _onnx_run(data) if fmt == "onnx" else _torchscript_run(data)
    except ExportUnavailable:
        raise
    except Exception as e:
        raise ExportError(f"model {name}: the {fmt} file does not load: {_reason(e)}") from None
    worst = 0.0
    for n in (1, 3):
        x = check_input(n, t, shape, seed=n)
        with torch.no_grad():
            want = module(x).numpy()
        got = np.asarray(run(x), dtype=np.float64)
        if got.shape != want.shape:
            raise ExportError(
                f"model {name}: the {fmt} file gives shape {got.shape} at batch {n}, "
                f"the checkpoint {want.shape}"
            )
        diff = float(np.max(np.abs(got - want)))
        if not np.isfinite(diff) or diff > TOLERANCE_N:
            raise ExportError(
                f"model {name}: the {fmt} file differs from the checkpoint's forward by {diff:.3g} "
                f"N at batch {n} (limit {TOLERANCE_N:g} N)"
            )
        worst = max(worst, diff)
    return worst


def _exists(out: Path) -> FileExistsError:
    return FileExistsError(errno.EEXIST, "exists (--force replaces it)", str(out))


def _write_atomically(data: bytes, out: Path, force: bool) -> None:
    """`data` to `out` through a temporary file in its folder (fsynced, then renamed); an
    existing `out` is FileExistsError unless `force` (the no-clobber rename is a hard link)."""
    folder = out.parent if str(out.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    if out.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not an output file", str(out))
    if out.exists() and not force:
        raise _exists(out)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # a file to share, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if force:
            os.replace(tmp, out)
        else:
            try:
                os.link(tmp, out)  # fails if out appeared meanwhile: never clobbered
            except FileExistsError:
                raise _exists(out) from None
            except OSError:  # a file system without hard links
                if out.exists():
                    raise _exists(out) from None
                os.replace(tmp, out)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    with contextlib.suppress(OSError):  # the rename itself reaches the disk
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def export_module(
    module: nn.Module,
    fmt: str,
    out: str | os.PathLike,
    meta: dict,
    example: torch.Tensor,
    force: bool = False,
) -> dict:
    """Export a window module (input (batch, T, *frame) -> (batch,) N), check it, write it with
    `meta` (str, numbers, dicts); returns the metadata written. `meta["model"]` names it in
    errors."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: must be one of {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and not force:  # refused before the (slow) export
        raise _exists(out)
    module = module.eval()
    name = str(meta.get("model", type(module).__name__))
    t, shape = int(example.shape[1]), tuple(int(s) for s in example.shape[2:])
    meta = {
        "format": EXPORT_FORMAT, **meta, "window": t, "input": INPUT, "output": OUTPUT,
        "input_shape": ["batch", t, *shape], "units": "N", "tolerance_n": TOLERANCE_N,
        "exporter": f"torch {torch.__version__}",
    }  # fmt: skip
    if fmt == "onnx":
        proto = onnx_model(module, example, name)
        opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), OPSET)
        meta["opset"] = int(opset)
        proto.doc_string = f"octforce-rig window model {name}: {INPUT} -> {OUTPUT} (N)"
        del proto.metadata_props[:]
        for k, v in meta.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v if isinstance(v, str) else json.dumps(v)
        data = proto.SerializeToString()
    else:
        ts = torchscript_module(module, example, name)
        buf = io.BytesIO()
        torch.jit.save(ts, buf, _extra_files={TS_EXTRA: json.dumps(meta, indent=1)})
        data = buf.getvalue()
    meta["max_diff_n"] = _verify(name, fmt, data, module, t, shape)
    _write_atomically(data, out, force)
    return meta


def export_checkpoint(
    checkpoint: str | os.PathLike,
    fmt: str,
    out: str | os.PathLike,
    force: bool = False,
    volume_xy: Sequence[int] = DEFAULT_XY,
) -> dict:
    """Export a checkpoint of `rig train` (read by inference.checkpoint: a bad file is a
    CheckpointError); returns the metadata written (plus `max_diff_n`, the check's result)."""
    from inference import models
    from inference.checkpoint import load_model

    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if fmt == "onnx":  # the missing extra is said before anything is read
        for mod in ("onnx", "onnxscript", "onnxruntime"):
            _require(mod, "--format onnx")
    out = Path(out)
    if out.exists() and not force:
        raise _exists(out)
    model, ckpt = load_model(checkpoint, "cpu")
    model = model.float()
    single = not models.info(ckpt["model"]).temporal
    t = 1 if single else int(ckpt["p"])
    prep = dict(ckpt["preprocessing"])
    shape = frame_shape(ckpt["representation"], int(prep.get("depth", 32)), volume_xy)
    meta = {
        "model": ckpt["model"], "p": int(ckpt["p"]), "f": int(ckpt["f"]),
        "representation": ckpt["representation"], "preprocessing": prep,
        "checkpoint": Path(checkpoint).name, "checkpoint_sha256": file_digest(checkpoint),
        "stack_version": stack_version(),
    }  # fmt: skip
    return export_module(WindowModel(model, single), fmt, out, meta, check_input(2, t, shape),
                         force)  # fmt: skip


# ------------------------------------------------------------------------------- reading


def _decode(path, props: dict[str, str]) -> dict:
    meta: dict = {}
    for k, v in props.items():
        if k in _JSON_KEYS:
            try:
                meta[k] = json.loads(v)
            except ValueError:
                raise ExportFileError(path, f"metadata {k!r} = {v[:80]!r} is not JSON") from None
        else:
            meta[k] = v
    return meta


def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata of an exported file (ONNX or TorchScript), without running it; ExportFileError
    for a file that is missing or not an export of ours."""
    path = Path(path)
    if not path.is_file():
        raise ExportFileError(path, "no such file" if not path.exists() else "not a file")
    if zipfile.is_zipfile(path):  # TorchScript: a zip archive with <name>/extra/<file>
        with zipfile.ZipFile(path) as z:
            member = next((n for n in z.namelist() if n.endswith(f"/extra/{TS_EXTRA}")), None)
            if member is None:
                raise ExportFileError(path, f"a zip archive without extra/{TS_EXTRA}")
            try:
                meta = json.loads(z.read(member))
            except ValueError:
                raise ExportFileError(path, f"extra/{TS_EXTRA} is not JSON") from None
        kind = "torchscript"
    else:
        onnx = _require("onnx", "reading an ONNX file")
        try:
            proto = onnx.load(str(path), load_external_data=False)
        except Exception as e:
            raise ExportFileError(path, f"neither TorchScript nor ONNX ({_reason(e)})") from None
        meta = _decode(path, {p.key: p.value for p in proto.metadata_props})
        kind = "onnx"
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise ExportFileError(path, f"format {got!r}: not an {EXPORT_FORMAT} file")
    meta["file_format"] = kind
    return meta
