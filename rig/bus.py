"""The ZeroMQ bus: PUB/SUB multipart messages `[topic, header JSON, payload bytes]`.

Acquisition must never wait for a viewer, so the publisher sends without blocking and ZeroMQ drops
whole messages at the high-water mark; every header carries a per-topic sequence number (and the
publisher's id), so each subscriber sees those drops as counted gaps. Volumes travel zero-copy
(`copy=False`): the publisher hands ZeroMQ the array's buffer, so the caller must not write into a
published array afterwards (grabbers deliver a fresh array per volume).

Header fields added by `Publisher.publish`: `seq` and `t_ns` (when absent), `t_pub_ns` (the host
`monotonic_ns` at publish, used for end-to-end latencies), `src` (the publisher's id), and `dtype`,
`shape` for a payload. The topic helpers below build the rest of each topic's header (docs/design.md, The bus).

Receiving trusts nothing: every message goes through `rig.messages.decode_message` (exact part
count, header fields and types, dtype and shape), a Subscriber can pin a topic to one shape and
dtype (`expect`, e.g. the configured OCT volume) and bound every message part (`max_msg_bytes`,
ZMQ_MAXMSGSIZE: a larger part makes ZeroMQ drop the connection, which then reconnects). A message
that fails is rejected, never raised: counted in `malformed` and by reason in `rejects`, its text
in `last_error`. The topic header helpers live in `rig.messages` and are re-exported here.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import zmq

from rig.messages import (  # re-exported: the bus's face
    MAX_HEADER_BYTES,
    PARTS,
    REJECT_REASONS,
    BusError,
    MalformedMessage,
    Message,
    decode_message,
    estimate_header,
    event_header,
    pose_header,
    volume_header,
    wrench_header,
)

__all__ = [  # the bus's face; message formats and checks live in rig.messages
    "MAX_HEADER_BYTES", "PARTS", "PROBE", "REJECT_REASONS", "TOPICS", "BusError",
    "MalformedMessage", "Message", "Publisher", "Subscriber", "connect", "decode_message",
    "estimate_header", "event_header", "pose_header", "volume_header", "wrench_header",
]  # fmt: skip

TOPICS = ("volume", "wrench", "pose", "event", "estimate", "image")
PROBE = "_probe"  # connection probe (see connect()); never counted, never returned by recv()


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
    blocks. The publisher's queue only fills once the subscriber's own (its RCVHWM, filled by
    ZeroMQ's I/O thread whatever the subscriber's code does) and the TCP buffers are full, so it
    is kept short (`[bus] hwm`, 32): every message in it is one the subscriber is already behind
    on, and each volume is held in this process's memory (1000 of them were 880 MB per stuck
    subscriber). `tcp://127.0.0.1:0` binds an ephemeral port; `endpoint` then holds the real one.
    """

    def __init__(self, endpoint: str, hwm: int = 32, bind: bool = True):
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
