"""The ZeroMQ bus: PUB/SUB multipart messages `[topic, header JSON, payload bytes]`.

Acquisition must never wait for a viewer, so the publisher sends without blocking and ZeroMQ drops
whole messages at the high-water mark; every header carries a per-topic sequence number (and the
publisher's id), so each subscriber sees those drops as counted gaps. Volumes travel zero-copy
(`copy=False`): the publisher hands ZeroMQ the array's buffer, so the caller must not write into a
published array afterwards (grabbers deliver a fresh array per volume).

Header fields added by `Publisher.publish`: `seq` and `t_ns` (when absent), `t_pub_ns` (the host
`monotonic_ns` at publish, used for end-to-end latencies), `src` (the publisher's id), and `dtype`,
`shape` for a payload. The topic helpers below build the rest of each topic's header (DESIGN.md, Bus).
"""

from __future__ import annotations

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
    """

    def __init__(
        self,
        endpoint: str,
        topics: Iterable[str] | None = None,
        hwm: int = 1000,
        conflate: bool = False,
        bind: bool = False,
        decode: bool = True,
    ):
        _check_endpoint(endpoint)
        self.endpoint = endpoint
        self.topics = None if topics is None else tuple(topics)
        self.conflate = conflate
        self.decode = decode
        self._sock = _context().socket(zmq.SUB)
        self._sock.setsockopt(zmq.RCVHWM, int(hwm))
        self._sock.setsockopt(zmq.LINGER, 0)
        if self.topics is None:
            self._sock.setsockopt(zmq.SUBSCRIBE, b"")
        else:
            for t in (*self.topics, PROBE):
                self._sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        try:
            self._sock.bind(endpoint) if bind else self._sock.connect(endpoint)
        except zmq.ZMQError as e:
            self._sock.close(0)
            raise BusError(
                f"bus endpoint {endpoint!r}: cannot {'bind' if bind else 'connect'}: {e}"
            ) from e
        self._last: dict[tuple[str, str], int] = {}
        self.gaps: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.malformed = 0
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
            "conflated": self.conflated,
        }

    def _parse(self, frames: Sequence[zmq.Frame]) -> Message | None:
        topic = frames[0].bytes.decode(errors="replace")
        if topic == PROBE:
            self.probed = True
            return None
        if self.topics is not None and topic not in self.topics:
            return None  # a longer topic that shares a subscribed prefix
        try:
            header = json.loads(frames[1].bytes) if len(frames) > 1 else None
            if not isinstance(header, dict):
                raise ValueError("header is not a JSON object")
            array = None
            if self.decode and len(frames) > 2 and "dtype" in header:
                dtype = np.dtype(header["dtype"])
                shape = tuple(int(n) for n in header["shape"])
                buf = frames[2].buffer
                if len(buf) != dtype.itemsize * math.prod(shape):
                    raise ValueError(
                        f"payload has {len(buf)} bytes, header dtype {dtype.str} shape "
                        f"{list(shape)} needs {dtype.itemsize * math.prod(shape)}"
                    )
                array = np.frombuffer(buf, dtype=dtype).reshape(shape)
                array.flags.writeable = False
        except (ValueError, TypeError, KeyError) as e:
            self.malformed += 1
            self._last_error = f"topic {topic!r}: {e}"
            return None
        self._count(topic, header)
        return Message(topic, header, array)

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
        deadline = None if timeout_ms is None else time.monotonic() + timeout_ms / 1000
        while True:
            wait = None if deadline is None else max(0, int((deadline - time.monotonic()) * 1000))
            if not self._sock.poll(wait):
                return None
            msg = self._parse(self._sock.recv_multipart(copy=False))
            if msg is not None:
                return msg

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


# Topic headers (DESIGN.md, Bus). Each returns the header dict for Publisher.publish.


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
