"""What travels on the bus, and how a received message is checked before anyone reads it.

Receiving trusts nothing (`decode_message`): the part count is exact per topic (`PARTS`), the
header is a JSON object of at most `MAX_HEADER_BYTES` with finite numbers only, each topic's
required fields have their types and int64 ranges (`frame_index` of a volume, `force` of an
estimate, ...), a payload's dtype is a plain numeric one and its shape at most 8 dimensions whose
product times the item size is exactly the payload's length, and a topic can be pinned to one
shape and dtype (`expect`). A message that fails raises MalformedMessage with its reject reason;
`rig.bus.Subscriber` counts those and never raises them to its caller. The topic helpers at the
end build each topic's header (docs/design.md, The bus).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np


class BusError(RuntimeError):
    """A malformed bus message or a bad endpoint; the message says which field and why."""


class MalformedMessage(BusError):
    """A received message that breaks the bus format; `reason` is its reject class (one of
    REJECT_REASONS). Subscribers count these, they never raise them to their caller."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(detail)


# parts per topic: [topic, header] or [topic, header, payload]; wrench and pose may go without a
# payload (header-only readers such as the display); any other topic has 2 or 3
PARTS: dict[str, tuple[int, ...]] = {
    "volume": (3,),
    "wrench": (2, 3),
    "pose": (2, 3),
    "event": (2,),
    "estimate": (2,),
    "image": (3,),
}
MAX_HEADER_BYTES = 64 * 1024
MAX_NDIM = 8
REJECT_REASONS = ("parts", "header", "field", "dtype", "shape", "payload_size")
_INT64 = (-(1 << 63), (1 << 63) - 1)
_DTYPE_KINDS = "biuf"  # bool, signed, unsigned, float: nothing a buffer cannot simply hold


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text[:20]} is not finite")
    return v


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number the bus carries")


def _int_field(header: dict, key: str, lo: int = _INT64[0], required: bool = True) -> None:
    if key not in header:
        if required:
            raise MalformedMessage("field", f"header has no {key!r}")
        return
    v = header[key]
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= _INT64[1]:
        raise MalformedMessage(
            "field", f"header {key} = {str(v)[:40]!r}: must be an integer {lo}..2**63-1"
        )


def _number_field(header: dict, key: str) -> None:
    v = header.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise MalformedMessage("field", f"header {key} = {str(v)[:40]!r}: must be a number")
    if isinstance(v, int) and not _INT64[0] <= v <= _INT64[1]:
        raise MalformedMessage("field", f"header {key}: integer out of range")


def _str_field(header: dict, key: str, required: bool = True) -> None:
    if key not in header and not required:
        return
    if not isinstance(header.get(key), str):
        raise MalformedMessage(
            "field", f"header {key} = {str(header.get(key))[:40]!r}: must be text"
        )


def _check_fields(topic: str, header: dict) -> None:
    """The fields the topic's readers use, with their types (docs/design.md, The bus)."""
    if topic not in PARTS:
        return
    _int_field(header, "t_ns")
    _int_field(header, "seq", 0, required=False)
    _int_field(header, "t_pub_ns", required=False)
    _str_field(header, "src", required=False)
    if topic == "volume":
        _int_field(header, "frame_index", 0)
        _int_field(header, "experiment", 0, required=False)
    elif topic == "estimate":
        _int_field(header, "frame_index")
        _int_field(header, "horizon", 0)
        _number_field(header, "force")
    elif topic == "wrench":
        _number_field(header, "force_n")
    elif topic == "event":
        _str_field(header, "kind")
    elif topic == "image":
        _int_field(header, "frame_index", 0)
        _int_field(header, "needle_y", 0)
        _int_field(header, "bscan_width", 1)
        if "dip_samples" in header:
            _number_field(header, "dip_samples")


MAX_IMAGE_VALUES = 1 << 20  # nx * (nz + ny) of an image (the rig's: 32 * (430 + 32))


def _reader_int(h: Mapping, key: str, lo: int | None = None) -> None:
    v = h.get(key)
    if key in h and (isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo)):
        rule = "an integer" if lo is None else f"an integer >= {lo}"
        raise MalformedMessage("field", f"header {key} = {str(v)[:40]!r}: must be {rule}")


def _reader_number(h: Mapping, key: str) -> None:
    v = h.get(key)
    ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    if key in h and not ok:
        raise MalformedMessage("field", f"header {key} = {str(v)[:40]!r}: must be a finite number")


def check_display_fields(topic: str, h: Mapping) -> None:
    """MalformedMessage unless every field a reader of this topic may use has its type (those
    decode_message leaves optional included), so that a display applying it never fails
    half-way through (rig.display counts the reject and goes on)."""
    _reader_int(h, "t_ns")
    if topic == "wrench":
        _reader_number(h, "force_n")
        tip = h.get("tip")
        if h.get("force_n") is None and tip is not None:
            ok = isinstance(tip, list) and len(tip) == 3
            if ok:
                ok = all(not isinstance(x, bool) and isinstance(x, int | float) for x in tip)
            if not ok or not all(math.isfinite(x) for x in tip):
                raise MalformedMessage(
                    "field", f"header tip = {str(tip)[:40]!r}: must be 3 finite numbers"
                )
    elif topic == "estimate":
        _reader_int(h, "horizon", 0)
        _reader_number(h, "force")
        if "force" not in h:
            raise MalformedMessage("field", "header has no 'force'")
        _reader_int(h, "latency_ns")
        _reader_int(h, "skipped", 0)
        _reader_int(h, "frame_index")
        if "model" in h and not isinstance(h["model"], str):
            raise MalformedMessage(
                "field", f"header model = {str(h['model'])[:40]!r}: must be text"
            )
    elif topic == "volume":
        _reader_int(h, "frame_index")


def _check_image(header: dict, dtype: np.dtype, shape: tuple[int, ...]) -> None:
    """An image payload: uint16 (x, B-scan depth + depth map y), its needle row within y."""
    if dtype != np.dtype("<u2"):
        raise MalformedMessage("dtype", f"image dtype {dtype.str}: must be <u2")
    if len(shape) != 2 or not 0 < math.prod(shape) <= MAX_IMAGE_VALUES:
        raise MalformedMessage(
            "shape", f"image shape {list(shape)}: must be 2-D with 1..{MAX_IMAGE_VALUES} values"
        )
    w, y = header["bscan_width"], header["needle_y"]
    if not w < shape[1]:
        raise MalformedMessage(
            "field", f"image bscan_width = {w}: must be < the payload's {shape[1]} columns"
        )
    if not y < shape[1] - w:
        raise MalformedMessage(
            "field", f"image needle_y = {y}: must be < the depth map's {shape[1] - w} rows"
        )


def _payload_spec(header: dict) -> tuple[np.dtype, tuple[int, ...]]:
    text = header.get("dtype")
    if not isinstance(text, str) or not 0 < len(text) <= 16:
        raise MalformedMessage(
            "dtype", f"header dtype = {str(text)[:40]!r}: must be a dtype string"
        )
    try:
        dtype = np.dtype(text)
    except Exception:
        raise MalformedMessage("dtype", f"header dtype = {text!r}: not a numpy dtype") from None
    if dtype.kind not in _DTYPE_KINDS or dtype.fields is not None or dtype.shape != ():
        raise MalformedMessage("dtype", f"header dtype = {text!r}: must be a plain numeric dtype")
    shape = header.get("shape")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise MalformedMessage(
            "shape", f"header shape = {str(shape)[:60]}: must be a list of at most {MAX_NDIM} sizes"
        )
    for n in shape:
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < 1 << 31:
            raise MalformedMessage(
                "shape", f"header shape = {str(shape)[:60]}: sizes must be integers 0..2**31-1"
            )
    return dtype, tuple(shape)


def decode_message(
    parts: Sequence[Any],
    n_parts: int | None = None,
    decode: bool = True,
    expect: Mapping[str, tuple[tuple[int, ...], Any]] | None = None,
) -> Message:
    """One received multipart message (zmq Frames or bytes) as a Message, or MalformedMessage.

    `n_parts` is the number of parts received when only the first few were kept; `expect` maps a
    topic to the one (shape, dtype) its payload may have; `decode=False` checks the payload's
    length but makes no array. Never reads a payload before its header has been checked.
    """
    n = len(parts) if n_parts is None else int(n_parts)
    if n < 1:
        raise MalformedMessage("parts", "empty message")
    topic = _bytes(parts[0]).decode(errors="replace")
    allowed = PARTS.get(topic, (2, 3))
    if n not in allowed:
        want = " or ".join(map(str, allowed))
        raise MalformedMessage("parts", f"topic {topic!r}: {n} parts, must be {want}")
    raw = _bytes(parts[1])
    if len(raw) > MAX_HEADER_BYTES:
        raise MalformedMessage("header", f"header of {len(raw)} bytes > {MAX_HEADER_BYTES}")
    try:
        header = json.loads(raw, parse_float=_finite_float, parse_constant=_no_constant)
    except (ValueError, RecursionError) as e:
        raise MalformedMessage("header", f"header is not JSON: {str(e)[:80]}") from None
    if not isinstance(header, dict):
        raise MalformedMessage("header", "header is not a JSON object")
    _check_fields(topic, header)
    if n < 3:
        if "dtype" in header or "shape" in header:
            raise MalformedMessage("parts", "header names a payload (dtype, shape) that is absent")
        return Message(topic, header, None)
    dtype, shape = _payload_spec(header)
    if topic == "image":
        _check_image(header, dtype, shape)
    want = (expect or {}).get(topic)
    if want is not None:
        want_shape, want_dtype = tuple(want[0]), np.dtype(want[1])
        if shape != want_shape:
            raise MalformedMessage(
                "shape", f"{topic} shape {list(shape)}: configured {list(want_shape)}"
            )
        if dtype != want_dtype:
            raise MalformedMessage(
                "dtype", f"{topic} dtype {dtype.str}: configured {want_dtype.str}"
            )
    buf = parts[2].buffer if hasattr(parts[2], "buffer") else memoryview(parts[2])
    need = dtype.itemsize * math.prod(shape)
    if buf.nbytes != need:
        raise MalformedMessage(
            "payload_size",
            f"payload has {buf.nbytes} bytes, header dtype {dtype.str} shape {list(shape)} "
            f"needs {need}",
        )
    if not decode:
        return Message(topic, header, None)
    array = np.frombuffer(buf, dtype=dtype).reshape(shape)
    array.flags.writeable = False
    return Message(topic, header, array)


def _bytes(part: Any) -> bytes:
    return part.bytes if hasattr(part, "bytes") else bytes(part)


class Message(NamedTuple):
    topic: str
    header: dict
    array: np.ndarray | None  # read-only view on the received frame, or None without payload


# Topic headers (docs/design.md, The bus). Each returns the header dict for Publisher.publish.


def volume_header(frame_index: int, t_ns: int, experiment: int | None = None) -> dict:
    """`experiment`: the index of the session's experiment under way, from its approach on (none
    before the first): a live estimator starts its window or state afresh when it changes."""
    h = {"t_ns": int(t_ns), "frame_index": int(frame_index)}
    if experiment is not None:
        h["experiment"] = int(experiment)
    return h


def wrench_header(
    t_ns: int, ft_sequence: int, status: int, tip: Sequence[float], force_n: float | None = None
) -> dict:
    """`tip` is the tip-frame force (N); `force_n` its magnitude (computed when not given)."""
    tip3 = [float(x) for x in tip]
    if len(tip3) != 3:
        raise BusError(f"wrench header tip = {tip!r}: must be 3 values (N, tip frame)")
    if force_n is None:
        force_n = math.sqrt(sum(x * x for x in tip3))
    return {
        "t_ns": int(t_ns),
        "ft_sequence": int(ft_sequence),
        "status": int(status),
        "tip": tip3,
        "force_n": float(force_n),
    }


def pose_header(t_ns: int) -> dict:
    return {"t_ns": int(t_ns)}


def event_header(kind: str, detail: str | Mapping[str, Any] = "", t_ns: int | None = None) -> dict:
    """`detail` is text; a mapping is stored as JSON text (e.g. the "limits" event)."""
    if not isinstance(detail, str):
        detail = json.dumps(dict(detail), separators=(",", ":"))
    return {
        "t_ns": int(time.monotonic_ns() if t_ns is None else t_ns),
        "kind": str(kind),
        "detail": detail,
    }


def estimate_header(
    seq: int,
    t_ns: int,
    frame_index: int,
    horizon: int,
    force: float,
    latency_ns: int,
    model: str,
    skipped: int = 0,
) -> dict:
    """`t_ns` and `frame_index` are the newest volume's; `horizon` f > 0 marks a prediction."""
    return {
        "seq": int(seq),
        "t_ns": int(t_ns),
        "frame_index": int(frame_index),
        "horizon": int(horizon),
        "force": float(force),
        "latency_ns": int(latency_ns),
        "model": str(model),
        "skipped": int(skipped),
    }
