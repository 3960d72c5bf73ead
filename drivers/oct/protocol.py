"""The framed OCT volume stream (docs/oct-stream.md): a pure codec, bytes <-> frames, no I/O.

The OMES SDK is not public, so a small adapter on the OCT computer emits this stream over TCP and
our grabber reads it. Every frame carries its own header CRC and payload CRC, so a corrupted frame
is rejected whole and the decoder resynchronises at the next magic instead of mis-reading the rest
of the stream: a bad length field can never make the decoder swallow good frames.

Layout (little-endian), header_len = 40 + 4 * ndim bytes:

    0  magic        4s   b"OCTV"
    4  version      u16  1
    6  header_len   u16  bytes from the magic to the first payload byte
    8  frame_index  u64  the device's frame counter
    16 t_device_ns  i64  acquisition start, device clock
    24 payload_len  u64  = prod(shape) * itemsize
    32 dtype        u8   DTYPES code
    33 ndim         u8   1..8
    34 reserved     u16  0
    36 shape        ndim x u32
    .. header_crc   u32  CRC32 of the header bytes before it
    then payload (payload_len bytes, C order), then payload_crc u32 (CRC32 of the payload)
"""

from __future__ import annotations

import struct
import zlib
from collections import deque
from typing import NamedTuple

import numpy as np

MAGIC = b"OCTV"
VERSION = 1
MAX_NDIM = 8
MAX_PAYLOAD = 1 << 30  # 1 GiB: a larger length is a corrupted header, not a volume

_FIXED = struct.Struct("<4sHHQqQBBH")  # up to and including reserved: 36 bytes
_U32 = struct.Struct("<I")

# dtype code -> numpy dtype (always little-endian on the wire)
DTYPES: dict[int, np.dtype] = {
    1: np.dtype("u1"),
    2: np.dtype("<u2"),
    3: np.dtype("<u4"),
    4: np.dtype("<f4"),
    5: np.dtype("<f8"),
    6: np.dtype("<i2"),
}
_CODES = {dt: code for code, dt in DTYPES.items()}


class ProtocolError(ValueError):
    """A frame that breaks the protocol; the message names the field, the value and the limit."""


class Frame(NamedTuple):
    frame_index: int
    t_device_ns: int
    data: np.ndarray  # read-only, shape and dtype from the header
    t_start_ns: int | None = None  # the t_ns fed with the bytes that held the frame's magic
    # the payload's CRC32, checked on the way in: a grabber tells a repeated payload (a frozen
    # picture under fresh headers) by it without hashing the volume again
    payload_crc: int | None = None


def header_len(ndim: int) -> int:
    return _FIXED.size + 4 * ndim + 4


def dtype_code(dtype: np.dtype | str) -> int:
    dt = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    try:
        return _CODES[dt]
    except KeyError:
        known = ", ".join(str(d) for d in DTYPES.values())
        raise ProtocolError(f"dtype = {np.dtype(dtype)}: not in the protocol ({known})") from None


def encode_header(
    frame_index: int, t_device_ns: int, shape: tuple[int, ...], dtype: np.dtype | str
) -> bytes:
    """The header of one frame (ends with its CRC32)."""
    if not 1 <= len(shape) <= MAX_NDIM:
        raise ProtocolError(f"ndim = {len(shape)}: must be 1..{MAX_NDIM}")
    if not 0 <= frame_index < 1 << 64:
        raise ProtocolError(f"frame_index = {frame_index}: must be 0..2**64-1")
    if not -(1 << 63) <= t_device_ns < 1 << 63:
        raise ProtocolError(f"t_device_ns = {t_device_ns}: must fit int64")
    for i, n in enumerate(shape):
        if not 1 <= n < 1 << 32:
            raise ProtocolError(f"shape[{i}] = {n}: must be 1..2**32-1")
    code = dtype_code(dtype)
    payload_len = int(np.prod(shape, dtype=np.int64)) * DTYPES[code].itemsize
    if payload_len > MAX_PAYLOAD:
        raise ProtocolError(f"payload_len = {payload_len}: must be <= {MAX_PAYLOAD}")
    head = _FIXED.pack(
        MAGIC,
        VERSION,
        header_len(len(shape)),
        frame_index,
        t_device_ns,
        payload_len,
        code,
        len(shape),
        0,
    ) + struct.pack(f"<{len(shape)}I", *shape)
    return head + _U32.pack(zlib.crc32(head))


def encode_parts(
    frame_index: int, t_device_ns: int, data: np.ndarray
) -> tuple[bytes, memoryview, bytes]:
    """(header, payload view, payload CRC): lets a sender write a volume without copying it."""
    arr = np.ascontiguousarray(data)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    head = encode_header(frame_index, t_device_ns, arr.shape, arr.dtype)
    payload = memoryview(arr).cast("B")
    return head, payload, _U32.pack(zlib.crc32(payload))


def encode_frame(frame_index: int, t_device_ns: int, data: np.ndarray) -> bytes:
    """One whole frame as bytes."""
    head, payload, crc = encode_parts(frame_index, t_device_ns, data)
    return head + bytes(payload) + crc


REJECT_REASONS = (
    "garbage",  # bytes between frames that are not a frame
    "version",
    "header_len",
    "header_crc",
    "header",  # ndim or dtype code out of the protocol
    "wrong_shape",  # a valid header of another shape or dtype than the configured one
    "payload_len",  # payload_len is not prod(shape) * itemsize
    "too_large",  # payload_len over the decoder's bound
    "payload_crc",
)


class Decoder:
    """Incremental decoder: feed() received bytes, get whole, checked frames back.

    A frame whose header or payload fails its check is rejected and counted once in `corrupted`;
    the decoder then scans forward for the next magic (`skipped_bytes` counts what it threw away).
    Bytes that are not a frame start while the decoder is in sync count as one corruption too.
    A header whose CRC holds is a frame start: what is wrong with it counts anew.

    Given the configured `shape` and `dtype`, a header of any other shape or dtype is rejected
    as soon as the header is in (counted in `wrong_shape`, each one), and no payload is ever
    waited for beyond prod(shape) * itemsize: the claimed payload of a rejected header is never
    buffered, the decoder resyncs at the next magic. After each feed() the decoder holds less
    than `max_frame_bytes` (the chunk being fed comes on top while it is decoded). Every counted
    reject is in `rejects` by reason (REJECT_REASONS), and the latest ones (at most 64, with the
    count of the others) wait in take_rejects() for the caller to report.

    feed(data, t_ns) may tag each chunk with its receive time; a frame then carries, as
    t_start_ns, the tag of the chunk its first byte came in (a frame grabber stamps the frame's
    start, not the end of a megabyte-long transfer).
    """

    def __init__(
        self,
        max_payload: int = MAX_PAYLOAD,
        shape: tuple[int, ...] | None = None,
        dtype: np.dtype | str | None = None,
    ):
        self.shape = None if shape is None else tuple(int(n) for n in shape)
        self.dtype_code = None if dtype is None else dtype_code(dtype)
        if self.shape is not None:
            if not 1 <= len(self.shape) <= MAX_NDIM or min(self.shape) < 1:
                raise ProtocolError(f"shape = {self.shape}: must be 1..{MAX_NDIM} sizes >= 1")
            itemsize = max(d.itemsize for d in DTYPES.values())
            if self.dtype_code is not None:
                itemsize = DTYPES[self.dtype_code].itemsize
            max_payload = min(max_payload, int(np.prod(self.shape, dtype=np.int64)) * itemsize)
        self.max_payload = int(max_payload)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._marks: deque[tuple[int, int]] = deque()  # (stream offset after a chunk, its t_ns)
        self._in_sync = True
        self.frames = 0
        self.corrupted = 0
        self.wrong_shape = 0
        self.skipped_bytes = 0
        self.rejects: dict[str, int] = {}
        self._recent: deque[tuple[str, str]] = deque(maxlen=64)
        self._recent_more: dict[str, int] = {}
        self.last_error: str | None = None

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame (lost if the connection drops)."""
        return len(self._buf)

    @property
    def max_frame_bytes(self) -> int:
        """The longest frame this decoder waits for (header, payload bound, payload CRC)."""
        ndim = MAX_NDIM if self.shape is None else len(self.shape)
        return header_len(ndim) + self.max_payload + 4

    def take_rejects(self) -> tuple[list[tuple[str, str]], dict[str, int]]:
        """The (reason, detail) of the counted rejects since the last call (the last 64), and
        how many more there were by reason."""
        out, more = list(self._recent), self._recent_more
        self._recent.clear()
        self._recent_more = {}
        return out, more

    def _count(self, reason: str, why: str) -> None:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1
        if len(self._recent) == self._recent.maxlen:
            old = self._recent[0][0]
            self._recent_more[old] = self._recent_more.get(old, 0) + 1
        self._recent.append((reason, why))

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect the stream starts at a frame boundary)."""
        self._consume(len(self._buf))
        self._marks.clear()
        self._in_sync = True

    def _consume(self, n: int) -> None:
        del self._buf[:n]
        self._base += n
        marks = self._marks
        while marks and marks[0][0] <= self._base:
            marks.popleft()

    def _start_time(self) -> int | None:
        """The tag of the chunk that holds _buf[0]."""
        return self._marks[0][1] if self._marks else None

    def _reject(self, reason: str, why: str) -> None:
        if self._in_sync:  # once per run of bad bytes; a header whose CRC holds starts a new one
            if reason == "wrong_shape":
                self.wrong_shape += 1
            else:
                self.corrupted += 1
            self._count(reason, why)
        self._in_sync = False
        self.last_error = why
        self._consume(1)  # the magic itself; the next scan finds the following one
        self.skipped_bytes += 1

    def feed(self, data: bytes | bytearray | memoryview, t_ns: int | None = None) -> list[Frame]:
        self._buf += data
        if t_ns is not None and len(data):
            self._marks.append((self._base + len(self._buf), int(t_ns)))
        out: list[Frame] = []
        buf = self._buf
        while True:
            pos = buf.find(MAGIC)
            if pos < 0:
                keep = len(MAGIC) - 1
                drop = max(0, len(buf) - keep)
                if drop:
                    self._garbage(drop)
                return out
            if pos:
                self._garbage(pos)
            if len(buf) < 8:
                return out
            version, hlen = struct.unpack_from("<HH", buf, 4)
            if version != VERSION:
                self._reject(
                    "version", f"version = {version}: this decoder reads version {VERSION}"
                )
                continue
            if not header_len(1) <= hlen <= header_len(MAX_NDIM) or (hlen - _FIXED.size) % 4:
                self._reject(
                    "header_len", f"header_len = {hlen}: must be 40 + 4*ndim, ndim 1..{MAX_NDIM}"
                )
                continue
            if len(buf) < hlen:
                return out
            (crc,) = _U32.unpack_from(buf, hlen - 4)
            if zlib.crc32(memoryview(buf)[: hlen - 4]) != crc:
                self._reject("header_crc", "header CRC32 mismatch")
                continue
            _, _, _, index, t_dev, plen, code, ndim, _ = _FIXED.unpack_from(buf, 0)
            self._in_sync = True  # a real header: whatever is wrong with it is a new reject
            rejected = self._check_header(index, hlen, plen, code, ndim, buf)
            if rejected is not None:
                self._reject(*rejected)
                continue
            shape = struct.unpack_from(f"<{ndim}I", buf, _FIXED.size)
            end = hlen + plen
            if len(buf) < end + 4:
                return out  # at most max_frame_bytes: plen was bounded above
            (pcrc,) = _U32.unpack_from(buf, end)
            if zlib.crc32(memoryview(buf)[hlen:end]) != pcrc:
                self._reject("payload_crc", f"payload CRC32 mismatch (frame_index {index})")
                continue
            payload = bytes(memoryview(buf)[hlen:end])
            t_start = self._start_time()
            self._consume(end + 4)
            self._in_sync = True
            self.frames += 1
            data = np.frombuffer(payload, dtype=DTYPES[code]).reshape(shape)
            out.append(Frame(index, t_dev, data, t_start, pcrc))

    def _check_header(
        self, index: int, hlen: int, plen: int, code: int, ndim: int, buf: bytearray
    ) -> tuple[str, str] | None:
        """(reason, why) when a header whose CRC holds must still be rejected, before any of
        its payload is waited for."""
        if not 1 <= ndim <= MAX_NDIM or hlen != header_len(ndim):
            return "header", f"ndim = {ndim}: must be 1..{MAX_NDIM} and match header_len {hlen}"
        if code not in DTYPES:
            return "header", f"dtype = {code}: must be one of {sorted(DTYPES)}"
        shape = struct.unpack_from(f"<{ndim}I", buf, _FIXED.size)
        if (self.shape is not None and shape != self.shape) or (
            self.dtype_code is not None and code != self.dtype_code
        ):
            want = DTYPES[self.dtype_code] if self.dtype_code is not None else "any dtype"
            return "wrong_shape", (
                f"frame_index {index}: shape {shape} {DTYPES[code]} (payload_len {plen}), "
                f"configured {self.shape or 'any shape'} {want}"
            )
        expect = int(np.prod(shape, dtype=np.int64)) * DTYPES[code].itemsize
        if plen != expect:
            return (
                "payload_len",
                f"payload_len = {plen}: shape {shape} of {DTYPES[code]} needs {expect}",
            )
        if plen > self.max_payload:
            return "too_large", f"payload_len = {plen}: must be <= {self.max_payload}"
        return None

    def _garbage(self, n: int) -> None:
        if self._in_sync:
            self.corrupted += 1
            self.last_error = f"{n} bytes between frames that are not a frame"
            self._count("garbage", self.last_error)
        self._in_sync = False
        self._consume(n)
        self.skipped_bytes += n
