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

A stateful (`*-stream`) checkpoint can instead be exported as its recurrent step (`form="step"`):
inputs `frame` (batch, *frame) and `state` (batch, hidden, *spatial; zeros for a fresh stream),
outputs `force_n` (batch,) and `state_out`, the state to feed with the next frame. That is what the
live estimator runs per volume; the caller owns the resets (a new experiment, more than
`max_gap` missing frames) and publishes nothing before `warmup` frames were stepped. Its check
runs four steps at batch 1 and 3, each side carrying its own state.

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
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
FORMS = ("window", "step")
STEP_INPUTS, STEP_OUTPUTS = ("frame", "state"), ("force_n", "state_out")
STEP_CHECKS = 4  # steps the check of a step file runs, each side carrying its own state
DEFAULT_XY = (32, 32)  # [oct] shape's default x, y
_JSON_KEYS = ("p", "f", "window", "input_shape", "preprocessing", "opset", "tolerance_n", "inputs",
              "outputs", "state_shape", "warmup", "max_gap")  # fmt: skip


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


class StreamStep(nn.Module):
    """A stateful model's one recurrent step, as the live estimator runs it per frame:
    (frame (batch, *frame), state (batch, hidden, *spatial)) -> (force_n (batch,), state_out).
    Zeros are a fresh stream's state (the same as the model's zero initial state)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, frame: torch.Tensor, state: torch.Tensor):
        z = self.model.encode_frames(frame.unsqueeze(1))[:, 0]
        state = self.model.rnn.step(z, state)
        return self.model.trunk(state).reshape(-1), state

    def state_shape(self, frame: tuple) -> tuple:
        """(hidden, *spatial) of the state for frames of this shape."""
        with torch.no_grad():
            z = self.model.encode_frames(torch.zeros((1, 1, *frame)))[:, 0]
            return tuple(self.model.rnn.step(z, None).shape[1:])


@dataclass(frozen=True)
class Signature:
    """What an exported graph takes and gives: `examples(n, seed)` makes a check batch of n;
    `carry[k] = j`: output j is fed back as input k at the next of `steps` check steps."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    examples: Callable[[int, int], tuple]
    steps: int = 1
    carry: dict | None = None


def window_signature(t: int, shape: tuple) -> Signature:
    return Signature((INPUT,), (OUTPUT,), lambda n, seed: (check_input(n, t, shape, seed),))


def step_signature(shape: tuple, state: tuple) -> Signature:
    def make(n: int, seed: int) -> tuple:
        return check_input(n, 1, shape, seed)[:, 0], torch.zeros((n, *state))

    return Signature(STEP_INPUTS, STEP_OUTPUTS, make, STEP_CHECKS, {1: 1})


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


def onnx_model(module: nn.Module, example, name: str, opset: int = OPSET,
               sig: Signature | None = None):  # fmt: skip
    """`module` as an ONNX model (torch.onnx's dynamo exporter, one dynamic batch axis shared by
    every input), checked by onnx.checker; ExportError naming `name` and the reason when the
    exporter cannot. `example`: one input tensor, or a tuple of them (then `sig` names them)."""
    onnx = _require("onnx", "--format onnx")
    _require("onnxscript", "--format onnx")
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    examples = example if isinstance(example, tuple) else (example,)
    inputs, outputs = (sig.inputs, sig.outputs) if sig else ((INPUT,), (OUTPUT,))
    buf = io.StringIO()
    try:
        with _quiet(buf), torch.no_grad():
            prog = torch.onnx.export(
                module, examples, dynamo=True, opset_version=opset, input_names=list(inputs),
                output_names=list(outputs), dynamic_shapes=tuple({0: batch} for _ in examples),
                external_data=False, verbose=False,
            )  # fmt: skip
        proto = prog.model_proto
        onnx.checker.check_model(proto)
    except ExportUnavailable:
        raise
    except Exception as e:
        raise ExportError(f"model {name} cannot be exported to ONNX: {_onnx_reason(e)}") from None
    return proto


def torchscript_module(module: nn.Module, example, name: str):
    """`module` traced to TorchScript (the time loop unrolled to the fixed T); ExportError naming
    `name` and the reason when tracing fails. `example`: a tensor or a tuple of them."""
    examples = example if isinstance(example, tuple) else (example,)
    buf = io.StringIO()
    try:
        with _quiet(buf), torch.no_grad():
            return torch.jit.trace(module, examples, check_trace=True)
    except Exception as e:
        raise ExportError(f"model {name} cannot be traced to TorchScript: {_reason(e)}") from None


def _onnx_run(data: bytes, sig: Signature):
    ort = _require("onnxruntime", "checking the ONNX file")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])

    def run(*xs):
        return sess.run(
            list(sig.outputs), {k: x.numpy() for k, x in zip(sig.inputs, xs, strict=True)}
        )

    return run


def _torchscript_run(data: bytes, sig: Signature):
    ts = torch.jit.load(io.BytesIO(data), map_location="cpu")

    def run(*xs):
        with torch.no_grad():
            out = ts(*xs)
        return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]

    return run


def _outputs(module: nn.Module, xs: tuple) -> list[np.ndarray]:
    with torch.no_grad():
        out = module(*xs)
    return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]


def _verify(name: str, fmt: str, data: bytes, module: nn.Module, sig: Signature) -> float:
    """The max |difference| between the exported file, loaded back, and `module` at batch 1 and
    3 (over `sig.steps` steps, each side fed its own carried outputs); ExportError beyond
    TOLERANCE_N (N for the force, the state's own units for a carried state)."""
    try:
        run = (_onnx_run if fmt == "onnx" else _torchscript_run)(data, sig)
    except ExportUnavailable:
        raise
    except Exception as e:
        raise ExportError(f"model {name}: the {fmt} file does not load: {_reason(e)}") from None
    worst = 0.0
    for n in (1, 3):
        mine = theirs = sig.examples(n, seed=n)
        for step in range(sig.steps):
            want = _outputs(module, mine)
            got = [np.asarray(g, dtype=np.float64) for g in run(*theirs)]
            at = f"batch {n}" + (f", step {step + 1}" if sig.steps > 1 else "")
            for out, w, g in zip(sig.outputs, want, got, strict=True):
                if g.shape != w.shape:
                    raise ExportError(f"model {name}: the {fmt} file gives {out} of shape "
                                      f"{g.shape} at {at}, the checkpoint {w.shape}")  # fmt: skip
                diff = float(np.max(np.abs(g - w)))
                if not np.isfinite(diff) or diff > TOLERANCE_N:
                    unit = " N" if out == OUTPUT else ""
                    raise ExportError(
                        f"model {name}: the {fmt} file's {out} differs from the checkpoint's "
                        f"forward by {diff:.3g}{unit} at {at} (limit {TOLERANCE_N:g}{unit})"
                    )
                worst = max(worst, diff) if out == OUTPUT else worst
            if sig.carry:
                nxt = sig.examples(n, seed=100 * n + step + 1)
                mine = tuple(torch.from_numpy(want[sig.carry[k]]) if k in sig.carry else x
                             for k, x in enumerate(nxt))  # fmt: skip
                theirs = tuple(torch.from_numpy(got[sig.carry[k]].astype(np.float32))
                               if k in sig.carry else x for k, x in enumerate(nxt))  # fmt: skip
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
    example,
    force: bool = False,
    sig: Signature | None = None,
) -> dict:
    """Export a module, check it, write it with `meta` (str, numbers, dicts); returns the
    metadata written. Without `sig` a window module (`example` (batch, T, *frame) -> (batch,) N);
    with one, `example` is the tuple of its inputs. `meta["model"]` names it in errors."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: must be one of {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and not force:  # refused before the (slow) export
        raise _exists(out)
    module = module.eval()
    name = str(meta.get("model", type(module).__name__))
    if sig is None:
        t, shape = int(example.shape[1]), tuple(int(s) for s in example.shape[2:])
        sig = window_signature(t, shape)
        form = {"form": "window", "window": t, "input": INPUT, "output": OUTPUT,
                "input_shape": ["batch", t, *shape]}  # fmt: skip
        what = f"window model {name}: {INPUT} -> {OUTPUT} (N)"
    else:
        shapes = [["batch", *(int(s) for s in x.shape[1:])] for x in example]
        form = {"form": "step", "input": sig.inputs[0], "output": sig.outputs[0],
                "inputs": list(sig.inputs), "outputs": list(sig.outputs),
                "input_shape": shapes[0], "state_shape": shapes[1]}  # fmt: skip
        what = f"stream step {name}: {', '.join(sig.inputs)} -> {', '.join(sig.outputs)}"
    meta = {
        "format": EXPORT_FORMAT, **meta, **form, "units": "N", "tolerance_n": TOLERANCE_N,
        "exporter": f"torch {torch.__version__}",
    }  # fmt: skip
    if fmt == "onnx":
        proto = onnx_model(module, example, name, sig=sig)
        opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), OPSET)
        meta["opset"] = int(opset)
        proto.doc_string = f"octforce-rig {what}"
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
    meta["max_diff_n"] = _verify(name, fmt, data, module, sig)
    _write_atomically(data, out, force)
    return meta


def export_checkpoint(
    checkpoint: str | os.PathLike,
    fmt: str,
    out: str | os.PathLike,
    force: bool = False,
    volume_xy: Sequence[int] = DEFAULT_XY,
    form: str = "window",
) -> dict:
    """Export a checkpoint of `rig train` (read by inference.checkpoint: a bad file is a
    CheckpointError) in `form` "window" or, for a stateful model, "step"; returns the metadata
    written (plus `max_diff_n`, the check's result)."""
    from inference import models
    from inference.checkpoint import load_model
    from inference.runtime import MAX_GAP

    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if form not in FORMS:
        raise ValueError(f"form {form!r}: must be one of {', '.join(FORMS)}")
    if fmt == "onnx":  # the missing extra is said before anything is read
        for mod in ("onnx", "onnxscript", "onnxruntime"):
            _require(mod, "--format onnx")
    out = Path(out)
    if out.exists() and not force:
        raise _exists(out)
    model, ckpt = load_model(checkpoint, "cpu")
    model = model.float()
    info = models.info(ckpt["model"])
    if form == "step" and not info.stateful:
        stream = ", ".join(n for n in models.NAMES if models.info(n).stateful)
        raise ExportError(f"model {ckpt['model']} is not stateful: the step form is the "
                          f"recurrent step of a stream model ({stream})")  # fmt: skip
    single = not info.temporal
    t = 1 if single else int(ckpt["p"])
    prep = dict(ckpt["preprocessing"])
    shape = frame_shape(ckpt["representation"], int(prep.get("depth", 32)), volume_xy)
    meta = {
        "model": ckpt["model"], "p": int(ckpt["p"]), "f": int(ckpt["f"]),
        "representation": ckpt["representation"], "preprocessing": prep,
        "checkpoint": Path(checkpoint).name, "checkpoint_sha256": file_digest(checkpoint),
        "stack_version": stack_version(),
    }  # fmt: skip
    if form == "step":
        step = StreamStep(model).eval()
        sig = step_signature(shape, step.state_shape(shape))
        meta.update(warmup=int(ckpt["p"]), max_gap=MAX_GAP)
        return export_module(step, fmt, out, meta, sig.examples(2, 0), force, sig)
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
