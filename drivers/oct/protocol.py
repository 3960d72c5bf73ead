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


class Decoder:
    """Incremental decoder: feed() received bytes, get whole, checked frames back.

    A frame whose header or payload fails its check is rejected and counted once in `corrupted`;
    the decoder then scans forward for the next magic (`skipped_bytes` counts what it threw away).
    Bytes that are not a frame start while the decoder is in sync count as one corruption too.

    feed(data, t_ns) may tag each chunk with its receive time; a frame then carries, as
    t_start_ns, the tag of the chunk its first byte came in (a frame grabber stamps the frame's
    start, not the end of a megabyte-long transfer).
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        self.max_payload = max_payload
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._marks: deque[tuple[int, int]] = deque()  # (stream offset after a chunk, its t_ns)
        self._in_sync = True
        self.frames = 0
        self.corrupted = 0
        self.skipped_bytes = 0
        self.last_error: str | None = None

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame (lost if the connection drops)."""
        return len(self._buf)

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

    def _reject(self, why: str) -> None:
        if self._in_sync:
            self.corrupted += 1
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
                self._reject(f"version = {version}: this decoder reads version {VERSION}")
                continue
            if not header_len(1) <= hlen <= header_len(MAX_NDIM) or (hlen - _FIXED.size) % 4:
                self._reject(f"header_len = {hlen}: must be 40 + 4*ndim, ndim 1..{MAX_NDIM}")
                continue
            if len(buf) < hlen:
                return out
            (crc,) = _U32.unpack_from(buf, hlen - 4)
            if zlib.crc32(memoryview(buf)[: hlen - 4]) != crc:
                self._reject("header CRC32 mismatch")
                continue
            _, _, _, index, t_dev, plen, code, ndim, _ = _FIXED.unpack_from(buf, 0)
            error = self._check_header(hlen, plen, code, ndim)
            if error is None:
                shape = struct.unpack_from(f"<{ndim}I", buf, _FIXED.size)
                expect = int(np.prod(shape, dtype=np.int64)) * DTYPES[code].itemsize
                if plen != expect:
                    error = f"payload_len = {plen}: shape {shape} of {DTYPES[code]} needs {expect}"
            if error is not None:
                self._reject(error)
                continue
            end = hlen + plen
            if len(buf) < end + 4:
                return out
            (pcrc,) = _U32.unpack_from(buf, end)
            payload = bytes(memoryview(buf)[hlen:end])
            if zlib.crc32(payload) != pcrc:
                self._reject(f"payload CRC32 mismatch (frame_index {index})")
                continue
            t_start = self._start_time()
            self._consume(end + 4)
            self._in_sync = True
            self.frames += 1
            data = np.frombuffer(payload, dtype=DTYPES[code]).reshape(shape)
            out.append(Frame(index, t_dev, data, t_start))

    def _check_header(self, hlen: int, plen: int, code: int, ndim: int) -> str | None:
        if not 1 <= ndim <= MAX_NDIM or hlen != header_len(ndim):
            return f"ndim = {ndim}: must be 1..{MAX_NDIM} and match header_len {hlen}"
        if code not in DTYPES:
            return f"dtype = {code}: must be one of {sorted(DTYPES)}"
        if plen > self.max_payload:
            return f"payload_len = {plen}: must be <= {self.max_payload}"
        return None

    def _garbage(self, n: int) -> None:
        if self._in_sync:
            self.corrupted += 1
            self.last_error = f"{n} bytes between frames that are not a frame"
        self._in_sync = False
        self._consume(n)
        self.skipped_bytes += n
