"""GCS 2.0 wire format (pure: bytes <-> values, no I/O), shared by the client and the C-887 mock.

Framing follows what PIPython sends and accepts (docs/protocols.md, Framing): commands end in LF,
single-character commands (#5, #7, #24 ...) go bare, answers end in LF and every line of a
multi-line answer but the last ends in space+LF.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence

from .errors import ProtocolError

ENCODING = "cp1252"  # PIPython's PI_CONTROLLER_CODEPAGE

# Bounds on what the client buffers for one answer. A GCS answer line is short (an axis value, an
# error code, one HLP? entry: well under 200 bytes); the longest answer the driver asks for is HLP?
# (a few KiB on a C-887). Past either bound the controller is not speaking GCS, and the client
# raises ProtocolError instead of buffering until its read timeout.
MAX_LINE_BYTES = 4096  # one line without its LF
MAX_ANSWER_BYTES = 65536  # one whole answer, every line of a multi-line answer included
AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
PIVOT_AXES: tuple[str, ...] = ("R", "S", "T")

# Single-character commands by their conventional names; the byte is the command.
SINGLE_CHAR: dict[str, bytes] = {
    "#3": b"\x03",
    "#4": b"\x04",
    "#5": b"\x05",
    "#6": b"\x06",
    "#7": b"\x07",
    "#8": b"\x08",
    "#9": b"\x09",
    "#24": b"\x18",
    "#27": b"\x1b",
}
SINGLE_CHAR_NAME: dict[int, str] = {v[0]: k for k, v in SINGLE_CHAR.items()}
READY, BUSY = 0xB1, 0xB0

# The GCS error table: code -> (name, text), from PIPython's gcserror.py (docs/protocols.md, Errors).
ERRORS: dict[int, tuple[str, str]] = {
    0: ("E0_PI_CNTR_NO_ERROR", "No error"),
    1: ("E1_PI_CNTR_PARAM_SYNTAX", "Parameter syntax error"),
    2: ("E2_PI_CNTR_UNKNOWN_COMMAND", "Unknown command"),
    3: (
        "E3_PI_CNTR_COMMAND_TOO_LONG",
        "Command length out of limits or command buffer overrun",
    ),
    5: (
        "E5_PI_CNTR_MOVE_WITHOUT_REF_OR_NO_SERVO",
        "Unallowable move attempted on unreferenced axis, or move attempted with servo off",
    ),
    7: ("E7_PI_CNTR_POS_OUT_OF_LIMITS", "Position out of limits"),
    8: ("E8_PI_CNTR_VEL_OUT_OF_LIMITS", "Velocity out of limits"),
    9: (
        "E9_PI_CNTR_SET_PIVOT_NOT_POSSIBLE",
        "Attempt to set pivot point while U,V and W not all 0",
    ),
    10: ("E10_PI_CNTR_STOP", "Controller was stopped by command"),
    15: ("E15_PI_CNTR_INVALID_AXIS_IDENTIFIER", "Invalid axis identifier"),
    17: ("E17_PI_CNTR_PARAM_OUT_OF_RANGE", "Parameter out of range"),
    23: ("E23_PI_CNTR_ILLEGAL_AXIS", "Illegal axis or channel"),
    24: ("E24_PI_CNTR_INVALID_PARAM_NR", "Incorrect number of parameters"),
    25: ("E25_PI_CNTR_INVALID_REAL_NR", "Invalid floating point number"),
    26: ("E26_PI_CNTR_MISSING_PARAM", "Parameter missing"),
    27: ("E27_PI_CNTR_SOFT_LIMIT_OUT_OF_RANGE", "Soft limit out of range"),
    34: ("E34_PI_CNTR_CMD_NOT_ALLOWED_FOR_STAGE", "Command not allowed for selected stage(s)"),
    54: ("E54_PI_CNTR_UNKNOWN_PARAMETER", "Unknown parameter"),
    60: (
        "E60_PI_CNTR_PARAM_PROTECTION",
        "Protected Param: current Command Level (CCL) too low",
    ),
    73: (
        "E73_PI_CNTR_MOTION_WAVE_GENERATOR_ACTIVE",
        "Motion commands are not allowed when wave generator output is active; "
        "use WGO to disable generator output",
    ),
    89: (
        "E89_PI_CNTR_NOT_ALLOWED_IN_CURRENT_MOTION_MODE",
        "Command not allowed in current motion mode",
    ),
    91: ("E91_PI_CNTR_COLLISION", "Move not possible, would cause collision"),
    93: (
        "E93_PI_CNTR_CMD_NOT_ALLOWED_WHILE_AXIS_IN_MOTION",
        "This command is not allowed while the affected axis or its master is in motion.",
    ),
    214: ("E214_PI_CNTR_POSITION_UNKNOWN", "Position calculations failed"),
    217: (
        "E217_PI_CNTR_UNEXPECTED_STRUT_STOP",
        "Strut test command failed because of an unexpected strut stop",
    ),
    218: (
        "E218_PI_CNTR_POSITION_BASED_ON_ESTIMATION",
        "While MOV! is running position can only be estimated!",
    ),
    -7: ("E_7_COM_TIMEOUT", "Timeout error"),
    -1004: ("E_1004_PI_UNEXPECTED_RESPONSE", "Controller sent unexpected response"),
    -1008: (
        "E_1008_PI_CONTROLLER_BUSY",
        "Controller is busy with some lengthy operation (e.g. reference move, fast scan algorithm)",
    ),
    1024: (
        "E_1024_PI_MOTION_ERROR",
        "Motion error: position error too large, servo is switched off automatically",
    ),
}


def error_info(code: int) -> tuple[str, str]:
    """(name, text) of a GCS error code; unknown codes still get a readable name."""
    return ERRORS.get(code, (f"E{code}_UNKNOWN", f"Unknown GCS error {code}"))


# ---------------------------------------------------------------- formatting (client side)

_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INT = re.compile(r"[+-]?[0-9]{1,18}")  # int64 range; int() of a 5000-digit token is a ValueError


def format_value(v: object) -> str:
    """A parameter as PIPython writes it: bools 1/0, floats '.12g', everything else str()."""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return format(v, ".12g")
    return str(v)


def encode_command(name: str, *args: object) -> bytes:
    """`MOV`, 'X', 1.5 -> b'MOV X 1.5\\n'; '#24' -> b'\\x18' (single-character commands are bare)."""
    if name in SINGLE_CHAR:
        if args:
            raise ValueError(f"single-character command {name} takes no arguments")
        return SINGLE_CHAR[name]
    text = " ".join([name, *(format_value(a) for a in args)])
    if "\n" in text or "\r" in text:
        raise ValueError(f"command {text!r} contains a line break")
    return text.encode(ENCODING) + b"\n"


def encode_pairs(name: str, pairs: Mapping[str, object]) -> bytes:
    """`MOV`, {'X': 1, 'Z': 2.5} -> b'MOV X 1 Z 2.5\\n'."""
    args: list[object] = []
    for axis, value in pairs.items():
        args += [axis, value]
    return encode_command(name, *args)


# ---------------------------------------------------------------- answers (client side)


def answer_complete(buf: bytes) -> bool:
    """PIPython's eol(): a full answer ends in LF not preceded by a space."""
    return len(buf) >= 1 and buf.endswith(b"\n") and (len(buf) == 1 or buf[-2:-1] != b" ")


def split_answer(buf: bytes, start: int = 0) -> tuple[bytes | None, bytes]:
    """(first complete answer, rest) of a receive buffer; (None, buf) while incomplete.

    `start`: where to resume looking for the answer's end (the length of the buffer the last
    time it was incomplete), so feeding an answer in small pieces stays linear.
    """
    while True:
        i = buf.find(b"\n", start)
        if i < 0:
            return None, buf
        if i == 0 or buf[i - 1 : i] != b" ":
            return buf[: i + 1], buf[i + 1 :]
        start = i + 1


def answer_lines(answer: bytes) -> list[str]:
    """The lines of one complete answer, without the space+LF continuation marks."""
    if not answer_complete(answer):
        raise ProtocolError(f"incomplete answer {answer[:80]!r}")
    try:
        text = answer.decode(ENCODING)[:-1]
    except UnicodeDecodeError as e:
        raise ProtocolError(
            f"answer {answer[:80]!r} is not {ENCODING} text (byte {answer[e.start]:#04x} at {e.start})"
        ) from None
    if "\r" in text:
        raise ProtocolError(f"CR in answer {answer[:80]!r}")
    lines = text.split("\n")
    for line in lines[:-1]:
        if not line.endswith(" "):
            raise ProtocolError(
                f"line {line[:80]!r} of a multi-line answer lacks the space before LF"
            )
    return [line[:-1] for line in lines[:-1]] + [lines[-1]]


def parse_number(token: str) -> float:
    """A finite GCS number: int, decimal or exponent; nothing else (no 'nan', 'inf', '1_0', and
    no '1e999', which float() would make infinite)."""
    t = token.strip()
    if not _NUMBER.fullmatch(t):
        raise ProtocolError(f"{token[:80]!r} is not a number")
    value = float(t)
    if not math.isfinite(value):
        raise ProtocolError(f"{token[:80]!r} is not a finite number")
    return value


def parse_float(answer: bytes) -> float:
    """A bare-number answer (VLS?, CSV?)."""
    lines = answer_lines(answer)
    if len(lines) != 1:
        raise ProtocolError(f"expected one number, got {answer[:80]!r}")
    return parse_number(lines[0])


def parse_int(answer: bytes) -> int:
    """A bare-integer answer (ERR?)."""
    lines = answer_lines(answer)
    t = lines[0].strip()
    if len(lines) != 1 or not _INT.fullmatch(t):
        raise ProtocolError(f"expected one integer, got {answer[:80]!r}")
    return int(t)


def parse_bool_token(token: str) -> bool:
    t = token.strip()
    if t in ("1", "True"):
        return True
    if t in ("0", "False"):
        return False
    raise ProtocolError(f"{token[:80]!r} is not a GCS boolean (0/1)")


def parse_axis_values(
    answer: bytes, axes: Sequence[str] | None = None, kind: type = float
) -> dict[str, float | bool]:
    """`X=1 \\nY=2\\n` -> {'X': 1.0, 'Y': 2.0}, keyed by the name each row carries.

    With `axes` (what was asked for), the rows must name exactly those axes, each once, in any
    order: a controller that answers in another order than it was asked has each value read
    as its own axis, never as the one asked for in that row's place (pairing by position read
    such a controller's Z as X). A missing, repeated or unasked axis is a ProtocolError naming
    the answer. The result is in the order of `axes`.
    """
    rows = answer_lines(answer)
    out: dict[str, float | bool] = {}
    for row in rows:
        name, sep, value = row.partition("=")
        if not sep:
            raise ProtocolError(f"row {row[:80]!r} is not AXIS=value")
        key = name.strip()
        if axes is not None and key not in axes:
            raise ProtocolError(
                f"axis {key[:20]!r} was not asked for {list(axes)} in {answer[:80]!r}"
            )
        if key in out:
            raise ProtocolError(f"axis {key[:20]!r} answered twice in {answer[:80]!r}")
        out[key] = parse_bool_token(value) if kind is bool else parse_number(value)
    if axes is None:
        return out
    missing = [ax for ax in axes if ax not in out]
    if missing:
        raise ProtocolError(
            f"axis {missing[0]!r} missing from {answer[:80]!r} (asked for {len(axes)} axes "
            f"{' '.join(axes)})"
        )
    return {ax: out[ax] for ax in axes}


def parse_mask(answer: bytes, axes: Sequence[str] = AXES) -> dict[str, bool]:
    """`#5`: hex bit mask, bit i = axis i of SAI? ALL."""
    lines = answer_lines(answer)
    t = lines[0].strip()
    if len(lines) != 1 or not re.fullmatch(r"(0[xX])?[0-9A-Fa-f]{1,16}", t):
        raise ProtocolError(f"expected a hex bit mask, got {answer[:80]!r}")
    value = int(t, 16)
    return {ax: bool(value >> i & 1) for i, ax in enumerate(axes)}


def parse_ready(answer: bytes) -> bool:
    """`#7`: 0xB1 ready, 0xB0 busy; anything else is a protocol error."""
    body = answer.rstrip(b"\n").strip(b" ")
    if body == bytes([READY]):
        return True
    if body == bytes([BUSY]):
        return False
    raise ProtocolError(f"#7 answer {answer[:80]!r} is neither 0xB1 nor 0xB0")


def parse_words(answer: bytes) -> list[str]:
    """SAI?: one name per line."""
    return [line.strip() for line in answer_lines(answer) if line.strip()]


def parse_help(answer: bytes) -> list[str]:
    """HLP?: the first token of each line between the header and the trailer, as PIPython does."""
    lines = answer_lines(answer)
    return [line.split()[0] for line in lines[1:-1] if line.split()]


# ---------------------------------------------------------------- server side (the mock)


def format_answer(lines: Iterable[str]) -> bytes:
    """Lines -> one answer with space+LF between lines and a bare LF at the end."""
    lines = list(lines)
    if not lines:
        raise ValueError("an answer has at least one line")
    return (" \n".join(lines) + "\n").encode(ENCODING)


def format_axis_answer(pairs: Iterable[tuple[str, object]], fmt: str = ".6f") -> bytes:
    def one(v: object) -> str:
        if isinstance(v, bool):
            return "1" if v else "0"
        if isinstance(v, float):
            return format(v, fmt)
        return str(v)

    return format_answer(f"{ax}={one(v)}" for ax, v in pairs)


def split_commands(buf: bytes) -> tuple[list[bytes], bytes]:
    """Complete commands in a receive buffer and the incomplete rest.

    A command ends at LF; any other byte below 0x20 is a complete single-character command
    (PIPython sends #5, #7, #24 bare and pipelines them, e.g. b'\\x18ERR?\\n'). CR is dropped.
    """
    out: list[bytes] = []
    start = 0
    for i, b in enumerate(buf):
        if b == 0x0A:
            out.append(buf[start:i])
            start = i + 1
        elif b == 0x0D:
            continue
        elif b < 0x20:
            if buf[start:i].replace(b"\r", b"").strip():
                out.append(buf[start:i])  # a partial line cut by a control byte: still a command
            out.append(buf[i : i + 1])
            start = i + 1
    rest = buf[start:]
    return [c.replace(b"\r", b"") for c in out], rest


def command_text(raw: bytes) -> str:
    """The logged form of a command: single-character commands as '#5', others decoded text."""
    if len(raw) == 1 and raw[0] in SINGLE_CHAR_NAME:
        return SINGLE_CHAR_NAME[raw[0]]
    return raw.decode(ENCODING, errors="replace")


def tokenize(text: str) -> tuple[str, list[str]]:
    """'MOV X 1 Y 2' -> ('MOV', ['X', '1', 'Y', '2']); names are upper-cased."""
    parts = text.split()
    if not parts:
        return "", []
    return parts[0].upper(), parts[1:]
