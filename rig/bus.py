"""The ZeroMQ bus: PUB/SUB multipart messages `[topic, header JSON, payload bytes]`.

Acquisition must never wait for a viewer, so the publisher sends without blocking and ZeroMQ drops
whole messages at the high-water mark; every header carries a per-topic sequence number (and the
publisher's id), so each subscriber sees those drops as counted gaps. Volumes travel zero-copy
(`copy=False`): the publisher hands ZeroMQ the array's buffer, so the caller must not write into a
published array afterwards (grabbers deliver a fresh array per volume).

Header fields added by `Publisher.publish`: `seq` and `t_ns` (when absent), `t_pub_ns` (the host
`monotonic_ns` at publish, used for end-to-end latencies), `src` (the publisher's id), and `dtype`,
`shape` for a payload. The topic helpers below build the rest of each topic's header (docs/design.md, The bus).

Receiving trusts nothing (`decode_message`): the part count is exact per topic (`PARTS`), the
header is a JSON object of at most `MAX_HEADER_BYTES` with finite numbers only, each topic's
required fields have their types and int64 ranges (`frame_index` of a volume, `force` of an
estimate, ...), a payload's dtype is a plain numeric one and its shape at most 8 dimensions whose
product times the item size is exactly the payload's length, and a Subscriber can pin a topic to
one shape and dtype (`expect`, e.g. the configured OCT volume) and bound every message part
(`max_msg_bytes`, ZMQ_MAXMSGSIZE: a larger part makes ZeroMQ drop the connection, which then
reconnects). A message that fails is rejected, never raised: counted in `malformed` and by
reason in `rejects`, its text in `last_error`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import zmq

TOPICS = ("volume", "wrench", "pose", "event", "estimate")
PROBE = "_probe"  # connection probe (see connect()); never counted, never returned by recv()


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
    elif topic == "estimate":
        _int_field(header, "frame_index")
        _int_field(header, "horizon", 0)
        _number_field(header, "force")
    elif topic == "wrench":
        _number_field(header, "force_n")
    elif topic == "event":
        _str_field(header, "kind")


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


def _json_scalar(v: Any) -> Any:
    if isinstance(v, np.generic | np.ndarray):
        return v.tolist()
    raise TypeError(f"bus header value {v!r} ({type(v).__name__}) is not JSON-serialisable")


def _context() -> zmq.Context:
    return zmq.Context.instance()


def _check_endpoint(endpoint: str) -> str:
    if not isinstance(endpoint, str) or "://" not in endpoint:
        raise BusError(
            f"bus endpoint {endpoint!r}: must be tcp://host:port, ipc://path or inproc://"
        )
    return endpoint


class Publisher:
    """A PUB socket that binds (or connects) to `endpoint`; thread-safe `publish`.

    `hwm` bounds the messages queued per subscriber; beyond it ZeroMQ drops, the publisher never
    blocks. `tcp://127.0.0.1:0` binds an ephemeral port; `endpoint` then holds the real one.
    """

    def __init__(self, endpoint: str, hwm: int = 1000, bind: bool = True):
        _check_endpoint(endpoint)
        if not 1 <= int(hwm) <= 10_000_000:
            raise BusError(f"bus hwm = {hwm!r}: must be between 1 and 10000000")
        self._sock = _context().socket(zmq.PUB)
        self._sock.setsockopt(zmq.SNDHWM, int(hwm))
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            if bind:
                self._sock.bind(endpoint)
                endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT) or endpoint
            else:
                self._sock.connect(endpoint)
        except zmq.ZMQError as e:
            self._sock.close(0)
            raise BusError(
                f"bus endpoint {endpoint!r}: cannot {'bind' if bind else 'connect'}: {e}"
            ) from e
        self.endpoint = endpoint
        self.src = f"{os.getpid():x}-{id(self) & 0xFFFFFF:06x}"
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self.sent: dict[str, int] = {}

    @classmethod
    def from_config(cls, section: Mapping[str, Any], key: str = "endpoint") -> Publisher:
        return cls(section[key], hwm=section["hwm"])

    def publish(self, topic: str, header: Mapping[str, Any], payload: np.ndarray | None = None):
        """Send one message; returns the header as sent (with seq, t_ns, t_pub_ns, dtype, shape)."""
        if not topic or topic == PROBE:
            raise BusError(f"bus topic {topic!r}: must be a non-empty name other than {PROBE!r}")
        h = dict(header)
        frames: list[Any] = [topic.encode()]
        if payload is not None:
            arr = np.ascontiguousarray(payload)
            h["dtype"] = arr.dtype.str
            h["shape"] = list(arr.shape)
        with self._lock:
            if "seq" not in h:
                h["seq"] = self._seq.get(topic, 0)
                self._seq[topic] = h["seq"] + 1
            h.setdefault("t_ns", time.monotonic_ns())
            h["src"] = self.src
            h["t_pub_ns"] = time.monotonic_ns()
            frames.append(json.dumps(h, separators=(",", ":"), default=_json_scalar).encode())
            if payload is not None:
                frames.append(memoryview(arr).cast("B") if arr.size else b"")
            # PUB never blocks: at the HWM ZeroMQ drops the whole message for that subscriber.
            self._sock.send_multipart(frames, copy=False)
            self.sent[topic] = self.sent.get(topic, 0) + 1
        return h

    def probe(self) -> None:
        """Send a connection probe (see connect())."""
        with self._lock:
            self._sock.send_multipart([PROBE.encode(), b"{}"])

    def close(self) -> None:
        with self._lock:
            self._sock.close(0)

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Subscriber:
    """A SUB socket connected (or bound) to `endpoint`, filtered to `topics` (None: all).

    `hwm` bounds the receive queue (ZMQ RCVHWM). `gaps[topic]` counts messages missing from the
    per-publisher sequence; `received[topic]` counts the messages seen. With `conflate`, `recv`
    drains what is queued and returns only the newest message (the others count in `conflated`);
    ZMQ_CONFLATE itself is not used because it breaks multipart messages.

    Every message goes through `decode_message`; `expect` pins a topic's payload to one (shape,
    dtype), `max_msg_bytes` bounds each part (ZMQ_MAXMSGSIZE). Rejected messages are counted
    (`malformed`, `rejects` by reason, `last_error`) and skipped, never raised.
    """

    def __init__(
        self,
        endpoint: str,
        topics: Iterable[str] | None = None,
        hwm: int = 1000,
        conflate: bool = False,
        bind: bool = False,
        decode: bool = True,
        expect: Mapping[str, tuple[Sequence[int], Any]] | None = None,
        max_msg_bytes: int | None = None,
    ):
        _check_endpoint(endpoint)
        self.endpoint = endpoint
        self.topics = None if topics is None else tuple(topics)
        self.conflate = conflate
        self.decode = decode
        self.expect: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            t: (tuple(int(n) for n in shape), np.dtype(dt))
            for t, (shape, dt) in (expect or {}).items()
        }
        self._sock = _context().socket(zmq.SUB)
        self._sock.setsockopt(zmq.RCVHWM, int(hwm))
        self._sock.setsockopt(zmq.LINGER, 0)
        self.max_msg_bytes = None if max_msg_bytes is None else int(max_msg_bytes)
        if self.max_msg_bytes is not None:
            self._sock.setsockopt(zmq.MAXMSGSIZE, self.max_msg_bytes)
        if self.topics is None:
            self._sock.setsockopt(zmq.SUBSCRIBE, b"")
        else:
            for t in (*self.topics, PROBE):
                self._sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        self._bind = bind
        # A part over MAXMSGSIZE is a protocol error to ZeroMQ: it drops the connection and,
        # unlike after a network error, never reconnects. A monitor sees the disconnect and the
        # subscriber connects again at once (counted in `reconnects`).
        self._mon: zmq.Socket | None = None
        if self.max_msg_bytes is not None and not bind:
            self._mon = self._sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        try:
            self._sock.bind(endpoint) if bind else self._sock.connect(endpoint)
        except zmq.ZMQError as e:
            self._close_monitor()
            self._sock.close(0)
            raise BusError(
                f"bus endpoint {endpoint!r}: cannot {'bind' if bind else 'connect'}: {e}"
            ) from e
        self.reconnects = 0
        self._last: dict[tuple[str, str], int] = {}
        self.gaps: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.malformed = 0
        self.rejects: dict[str, int] = {}
        self.last_error: str | None = None
        self.conflated = 0
        self.probed = False

    @property
    def socket(self) -> zmq.Socket:
        """The raw socket, for a zmq.Poller over several subscribers."""
        return self._sock

    def counters(self) -> dict:
        return {
            "received": dict(self.received),
            "gaps": dict(self.gaps),
            "restarts": dict(self.restarts),
            "malformed": self.malformed,
            "rejects": dict(self.rejects),
            "conflated": self.conflated,
            "reconnects": self.reconnects,
        }

    def _check_monitor(self) -> None:
        """Reconnect after ZeroMQ dropped the connection (see __init__)."""
        mon = self._mon
        if mon is None:
            return
        from zmq.utils.monitor import recv_monitor_message

        dropped = False
        while mon.poll(0):
            if recv_monitor_message(mon)["event"] == zmq.EVENT_DISCONNECTED:
                dropped = True
        if dropped:
            with contextlib.suppress(zmq.ZMQError):
                self._sock.disconnect(self.endpoint)
            self._sock.connect(self.endpoint)
            self.reconnects += 1
            self.last_error = (
                f"connection to {self.endpoint} dropped (a message part over max_msg_bytes = "
                f"{self.max_msg_bytes}, or the publisher went away): reconnected"
            )

    def _close_monitor(self) -> None:
        if self._mon is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._sock.disable_monitor()
            self._mon.close(0)
            self._mon = None

    def _parse(self, frames: Sequence[zmq.Frame], n_parts: int | None = None) -> Message | None:
        topic = frames[0].bytes.decode(errors="replace") if frames else ""
        if topic == PROBE:
            self.probed = True
            return None
        if self.topics is not None and topic not in self.topics:
            return None  # a longer topic that shares a subscribed prefix
        try:
            msg = decode_message(frames, n_parts, self.decode, self.expect)
        except MalformedMessage as e:
            self.malformed += 1
            self.rejects[e.reason] = self.rejects.get(e.reason, 0) + 1
            self.last_error = f"topic {topic[:40]!r}: {e}"
            return None
        self._count(topic, msg.header)
        return msg

    def _recv_parts(self) -> tuple[list[zmq.Frame], int]:
        """The first parts of the next message (at most 4 are kept: enough to know it has too
        many) and how many it had; the rest are read and dropped, so a message of a million
        parts costs no memory here."""
        keep: list[zmq.Frame] = []
        n = 0
        while True:
            part = self._sock.recv(copy=False)
            n += 1
            if len(keep) < 4:
                keep.append(part)
            if not part.more:
                return keep, n

    def _count(self, topic: str, header: dict) -> None:
        self.received[topic] = self.received.get(topic, 0) + 1
        seq = header.get("seq")
        if not isinstance(seq, int):
            return
        key = (topic, str(header.get("src", "")))
        last = self._last.get(key)
        if last is not None:
            if seq > last + 1:
                self.gaps[topic] = self.gaps.get(topic, 0) + (seq - last - 1)
            elif seq <= last:
                self.restarts[topic] = self.restarts.get(topic, 0) + 1
        self._last[key] = seq

    def _recv_one(self, timeout_ms: int | None) -> Message | None:
        """The next valid message within `timeout_ms`. A stream of messages that are rejected
        (or probes) cannot hold the caller past its deadline: after it, at most 64 more are
        read before returning None."""
        deadline = None if timeout_ms is None else time.monotonic() + timeout_ms / 1000
        late = 0
        while True:
            wait = None if deadline is None else max(0, int((deadline - time.monotonic()) * 1000))
            if self._mon is not None:
                self._check_monitor()
                # never block past a disconnect: look at the monitor at least every 100 ms
                if wait is None or wait > 100:
                    if not self._sock.poll(100):
                        continue
                elif not self._sock.poll(wait):
                    return None
            elif not self._sock.poll(wait):
                return None
            msg = self._parse(*self._recv_parts())
            if msg is not None:
                return msg
            if deadline is not None and time.monotonic() >= deadline:
                late += 1
                if late > 64:
                    return None

    def recv(self, timeout_ms: int | None = None) -> Message | None:
        """The next message (newest queued one with `conflate`), or None after `timeout_ms`."""
        msg = self._recv_one(timeout_ms)
        if msg is None or not self.conflate:
            return msg
        while (newer := self._recv_one(0)) is not None:
            self.conflated += 1
            msg = newer
        return msg

    def drain(self, limit: int | None = None) -> list[Message]:
        """Every message queued now (at most `limit`), without waiting."""
        out: list[Message] = []
        while limit is None or len(out) < limit:
            msg = self._recv_one(0)
            if msg is None:
                break
            out.append(msg)
        return out

    def close(self) -> None:
        self._close_monitor()
        self._sock.close(0)

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(
    publisher: Publisher, *subscribers: Subscriber, timeout_s: float = 5.0, read: bool = True
) -> None:
    """Wait until every subscriber receives from `publisher` (ZeroMQ's slow joiner), by probing.

    With `read=False` another thread is reading the subscribers (a socket must never be used by
    two threads): this only probes and watches for that thread to see a probe.
    """
    pending = list(subscribers)
    for s in pending:
        s.probed = False
    deadline = time.monotonic() + timeout_s
    while pending:
        publisher.probe()
        if not read:
            time.sleep(0.02)
        for s in list(pending):
            if read:
                s._recv_one(20)
            if s.probed:
                pending.remove(s)
        if pending and time.monotonic() > deadline:
            names = ", ".join(s.endpoint for s in pending)
            raise BusError(
                f"bus: no connection from {publisher.endpoint} to {names} in {timeout_s} s"
            )


# Topic headers (docs/design.md, The bus). Each returns the header dict for Publisher.publish.


def volume_header(frame_index: int, t_ns: int) -> dict:
    return {"t_ns": int(t_ns), "frame_index": int(frame_index)}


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
