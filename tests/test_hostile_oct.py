"""A hostile OCT stream peer (docs/oct-stream.md): headers that claim a gigabyte, frames of another
shape, endless garbage, and random bytes. Each is rejected and counted, the decoder never holds
more than one configured frame, no call takes long, and the next good frame is read."""

from __future__ import annotations

import logging
import re
import socket
import struct
import threading
import time
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.oct import StreamGrabber
from drivers.oct.protocol import Decoder, dtype_code, encode_frame, encode_header
from drivers.oct.stream import RECV_BYTES

pytestmark = [pytest.mark.timeout(120), pytest.mark.usefixtures("no_threads_left")]

RIG = (32, 32, 430)
GIB = 1 << 30


def volume(i: int, shape=RIG, dtype=np.uint16) -> np.ndarray:
    return (np.arange(int(np.prod(shape))) * (i + 1)).astype(dtype).reshape(shape)


def header_with(frame_index: int, shape, dtype, payload_len: int) -> bytes:
    """A header whose CRC holds, with any shape and payload_len (the encoder writes only true
    ones, up to 1 GiB)."""
    head = struct.pack("<4sHHQqQBBH", b"OCTV", 1, 40 + 4 * len(shape), frame_index, 0,
                       payload_len, dtype_code(dtype), len(shape), 0)  # fmt: skip
    head += struct.pack(f"<{len(shape)}I", *shape)
    return head + struct.pack("<I", zlib.crc32(head))


class FakeOCT:
    """A TCP peer that sends the given chunks to the first client, then holds the connection
    open until closed (so the grabber sees no disconnect)."""

    def __init__(self, chunks):
        self.chunks = chunks
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.url = f"tcp://127.0.0.1:{self.srv.getsockname()[1]}"
        self.done = threading.Event()
        self.sent = threading.Event()
        self.thread = threading.Thread(target=self._serve, name="fake-oct")
        self.thread.start()

    def _serve(self):
        self.srv.settimeout(10)
        try:
            c, _ = self.srv.accept()
        except OSError:
            return
        with c:
            for chunk in self.chunks:
                c.sendall(chunk)
            self.sent.set()
            self.done.wait(30)

    def close(self):
        self.done.set()
        self.thread.join(10)
        self.srv.close()


def track_buffer(g: StreamGrabber) -> list[int]:
    """Records the decoder's buffered bytes after every feed (the most it ever holds)."""
    dec, peak = g._decoder, [0]
    real = dec.feed

    def feed(data, t_ns=None):
        out = real(data, t_ns)
        peak[0] = max(peak[0], dec.buffered)
        return out

    dec.feed = feed
    return peak


def get_frames(g: StreamGrabber, n: int, timeout_s: float = 20.0) -> list:
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        v = g.get(timeout=0.1)
        if v is not None:
            out.append(v)
    return out


@pytest.mark.parametrize(
    ("claim", "counter"),
    [
        # a valid header of a 1 GiB volume: (1024, 1024, 512) uint16, payload_len 2**30
        (lambda: header_with(0, (1024, 1024, 512), np.uint16, GIB), "wrong_shape"),
        # the configured shape, but a payload_len of 1 GiB (the header CRC holds)
        (lambda: header_with(0, RIG, np.uint16, GIB), "corrupted"),
    ],
    ids=["gib-volume-header", "gib-payload-len"],
)
def test_a_header_claiming_a_gib_payload_is_rejected_without_buffering_it(claim, counter):
    filler = bytes(24 << 20)  # the start of the claimed payload: 24 MiB
    good = [encode_frame(i, i * 16_666_667, volume(i)) for i in (1, 2, 3)]
    peer = FakeOCT([claim(), filler, *good])
    g = StreamGrabber(peer.url, shape=RIG)
    tracemalloc.start()
    try:
        peak = track_buffer(g)
        g.start()
        t0 = time.monotonic()
        vols = get_frames(g, 3)
        elapsed = time.monotonic() - t0
        traced_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        g.close()
        peer.close()
    assert [v.frame_index for v in vols] == [1, 2, 3], g.counters
    np.testing.assert_array_equal(vols[0].data, volume(1))
    assert g.counters[counter] == 1  # the one lying header, counted once
    other = "corrupted" if counter == "wrong_shape" else "wrong_shape"
    assert g.counters[other] == 0  # the filler behind it is not counted again
    # the decoder never held more than one configured frame and one received chunk
    assert peak[0] <= g._decoder.max_frame_bytes + RECV_BYTES
    assert g._decoder.max_frame_bytes == 52 + 32 * 32 * 430 * 2 + 4
    assert traced_peak < 16 << 20, traced_peak  # not the 24 MiB it was sent, nor 1 GiB
    assert elapsed < 10
    kinds = [k for _, k, _ in g.events]
    assert ("wrong_shape" if counter == "wrong_shape" else "corrupted") in kinds


def test_endless_garbage_is_one_corruption_and_the_next_frame_is_read():
    rng = np.random.default_rng(0)
    junk = rng.integers(0, 256, 16 << 20, dtype=np.uint8).tobytes().replace(b"OCTV", b"OCTX")
    peer = FakeOCT([junk, encode_frame(7, 0, volume(7))])
    g = StreamGrabber(peer.url, shape=RIG)
    try:
        peak = track_buffer(g)
        g.start()
        vols = get_frames(g, 1)
    finally:
        g.close()
        peer.close()
    assert [v.frame_index for v in vols] == [7]
    assert g.counters["corrupted"] == 1 and g._decoder.rejects == {"garbage": 1}
    assert peak[0] <= g._decoder.max_frame_bytes + RECV_BYTES


def test_wrong_shape_frames_are_counted_each_and_logged_at_most_once_a_second(caplog):
    shape = (4, 4, 4)
    n = 300
    wrong = [encode_frame(i, 0, volume(i, (4, 4, 5))) for i in range(n)]
    good = encode_frame(n, 0, volume(n, shape))
    peer = FakeOCT([b"".join(wrong), good])
    events: list[tuple[str, str]] = []
    caplog.set_level(logging.WARNING, logger="drivers.oct")
    g = StreamGrabber(peer.url, shape=shape)
    g.add_event_listener(lambda kind, detail: events.append((kind, detail)))
    try:
        g.start()
        vols = get_frames(g, 1)
    finally:
        g.close()
        peer.close()
    assert [v.frame_index for v in vols] == [n]
    assert g.counters["wrong_shape"] == n and g.counters["corrupted"] == 0
    # listeners (the session's recorder) get each one, or in a flood one event for the rest
    told = [d for k, d in events if k == "wrong_shape"]
    untold = [int(m) for d in told for m in re.findall(r"^(\d+) more frames rejected", d)]
    assert len(told) - len(untold) + sum(untold) == n and len(told) <= n
    lines = [r.getMessage() for r in caplog.records if "wrong_shape" in r.getMessage()]
    assert 1 <= len(lines) <= 3, lines  # not one line per frame
    assert lines[0].startswith("StreamGrabber: wrong_shape: ")
    assert any("shape (4, 4, 5) uint16" in d and "configured (4, 4, 4) uint16" in d for d in told)
    # every event is accounted for: the lines logged plus the counts they say were not
    logged = sum(1 for ln in lines if "more not logged (see counters)" not in ln)
    not_logged = sum(int(m) for ln in lines for m in re.findall(r"(\d+) more (?:wr|not)", ln))
    assert logged + not_logged == len(told), lines


def test_the_decoder_rejects_another_shape_or_dtype_at_the_header():
    dec = Decoder(shape=(2, 3, 5), dtype=np.uint16)
    head = encode_header(0, 0, (2, 3, 5), np.float32)
    assert dec.feed(head) == [] and dec.buffered < len(head)  # rejected before any payload
    assert dec.wrong_shape == 1 and "float32" in dec.last_error
    head = header_with(1, (2, 3, 5), np.uint16, GIB)
    assert dec.feed(head) == [] and dec.buffered < len(head)
    assert dec.rejects == {"wrong_shape": 1, "payload_len": 1}
    (f,) = dec.feed(encode_frame(2, 0, volume(2, (2, 3, 5))))
    assert f.frame_index == 2 and dec.buffered == 0
    told, untold = dec.take_rejects()
    assert [r for r, _ in told] == ["wrong_shape", "payload_len"] and untold == {}
    assert dec.take_rejects() == ([], {})
    # without a configured shape the 1 GiB ceiling still holds
    free = Decoder()
    assert free.feed(header_with(0, (1024, 1024, 1024), np.uint16, 2 * GIB)) == []
    assert free.rejects == {"too_large": 1}


# -- random bytes and mangled frames (hypothesis) ----------------------------------------------

SMALL = (2, 3, 5)


def _good(i: int) -> bytes:
    return encode_frame(i, i, volume(i, SMALL))


_pieces = st.one_of(
    st.binary(max_size=200),
    st.builds(lambda i: _good(i % 50), st.integers(0, 49)),
    st.builds(lambda: encode_frame(0, 0, volume(0, (2, 3, 6)))),  # another shape
    st.builds(lambda: encode_frame(0, 0, volume(0, SMALL, np.float32))),  # another dtype
    st.builds(lambda n: header_with(0, SMALL, np.uint16, n), st.integers(0, 2**64 - 1)),
    st.builds(lambda: b"OCTV"),
    st.builds(
        lambda f, k, b: f[:k] + bytes([b]) + f[k + 1 :],  # one byte of a good frame changed
        st.just(_good(3)),
        st.integers(0, 120),
        st.integers(0, 255),
    ),
    st.builds(lambda f, k: f[:k], st.just(_good(4)), st.integers(0, 120)),  # truncated
)


@settings(max_examples=300, deadline=500, suppress_health_check=[HealthCheck.too_slow])
@given(pieces=st.lists(_pieces, max_size=12), cuts=st.lists(st.integers(1, 97), min_size=1))
def test_random_streams_never_raise_stay_bounded_and_resync(pieces, cuts):
    dec = Decoder(shape=SMALL, dtype=np.uint16)
    stream = b"".join(pieces) + _good(100) + _good(101)
    out, pos, k = [], 0, 0
    t0 = time.monotonic()
    while pos < len(stream):
        n = cuts[k % len(cuts)]
        out += dec.feed(stream[pos : pos + n])
        pos, k = pos + n, k + 1
        assert dec.buffered < dec.max_frame_bytes  # never more than one frame waits
    assert time.monotonic() - t0 < 0.5
    assert all(f.data.shape == SMALL and f.data.dtype == np.uint16 for f in out)
    assert out[-1].frame_index == 101  # back in sync: the last good frame is read
    assert sum(dec.rejects.values()) == dec.corrupted + dec.wrong_shape
    assert dec.frames == len(out)


def _timed(frames, shape=(4, 4, 8)) -> tuple[list, StreamGrabber]:
    peer = FakeOCT([encode_frame(i, td, volume(i, shape)) for i, td in frames])
    g = StreamGrabber(peer.url, shape=shape)
    try:
        g.start()
        vols = get_frames(g, len(frames), 10)
    finally:
        g.close()
        peer.close()
    return vols, g


PERIOD = 16_666_667  # 60 Hz


def test_crafted_device_times_are_clock_faults_and_every_frame_keeps_a_sane_time():
    """Headers whose t_device_ns no clock gives (+-2**62, the int64 ends): counted, not fitted,
    timed by the stream's clock; the frames after them keep the stream's times (before, one such
    header restarted the fit on itself and every later frame's t_ns lay 292 years off)."""
    bogus = {3: 1 << 62, 4: -(1 << 62), 5: (1 << 63) - 1, 6: -(1 << 63)}
    vols, g = _timed([(i, bogus.get(i, i * PERIOD)) for i in range(10)])
    assert [v.frame_index for v in vols] == list(range(10))
    assert all(abs(v.t_ns - v.t_recv_ns) < 1_000_000_000 for v in vols), [
        (v.frame_index, v.t_ns - v.t_recv_ns) for v in vols
    ]
    assert g.counters["clock_faults"] == 4 and g.counters["clock_resyncs"] == 0
    assert any(k == "clock" and "frame_index 3" in d for _, k, d in g.events)


def test_a_device_clock_that_was_set_is_followed_after_three_frames():
    jump = 100_000_000_000  # the OCT computer's clock set 100 s ahead
    frames = [(i, i * PERIOD + (jump if i >= 5 else 0)) for i in range(12)]
    vols, g = _timed(frames)
    assert [v.frame_index for v in vols] == list(range(12))
    assert g.counters["clock_faults"] == 3 and g.counters["clock_resyncs"] == 1  # 5, 6, 7
    assert all(abs(v.t_ns - v.t_recv_ns) < 1_000_000_000 for v in vols)
    assert [v.t_device_ns for v in vols] == [td for _, td in frames]  # as the device sent them


def _sent(payloads: list[np.ndarray], shape=(4, 4, 8)) -> tuple[list, StreamGrabber]:
    """The grabber's volumes for frames 0..n-1 carrying these payloads under fresh headers."""
    peer = FakeOCT([encode_frame(i, i * PERIOD, p) for i, p in enumerate(payloads)])
    g = StreamGrabber(peer.url, shape=shape)
    try:
        g.start()
        vols = get_frames(g, len(payloads), 10)
    finally:
        g.close()
        peer.close()
    assert [v.frame_index for v in vols] == list(range(len(payloads)))
    return vols, g


def test_one_payload_under_fresh_headers_is_counted_and_flagged_run_by_run():
    """Frames 3..7 carry frame 2's payload and 9..10 frame 8's: every header and CRC is good,
    only the payloads repeat (issue #21: 365 of 482 identical volumes went unnoticed)."""
    source = {3: 2, 4: 2, 5: 2, 6: 2, 7: 2, 9: 8, 10: 8}
    vols, g = _sent([volume(source.get(i, i), (4, 4, 8)) for i in range(12)])
    assert [v.repeated for v in vols] == [0, 0, 0, 1, 2, 3, 4, 5, 0, 1, 2, 0]
    assert g.counters["repeated"] == 7 and g.counters["corrupted"] == 0
    runs = [d for _, k, d in g.events if k == "repeated"]
    assert len(runs) == 4  # each run's start and end
    assert "frame_index 3 repeats the payload of frame_index 2" in runs[0]
    assert "frame_index 8: a fresh payload after 5 repeats" in runs[1]


def crc_twin(payload: bytes) -> bytes:
    """Another payload of the same length and CRC32. CRC32 is affine over GF(2), so flipping a
    set of bits changes it by a linear map of the flips: 64 bits into 32 have a kernel."""
    n = len(payload)
    zero = zlib.crc32(bytes(n))
    basis: dict[int, tuple[int, int]] = {}  # leading bit -> (CRC change, flipped bits)
    for j in range(64):
        d = bytearray(n)
        d[n - 8 + j // 8] = 1 << (j % 8)
        s, m = zlib.crc32(d) ^ zero, 1 << j
        while s:
            top = s.bit_length() - 1
            if top not in basis:
                basis[top] = (s, m)
                break
            s, m = s ^ basis[top][0], m ^ basis[top][1]
        else:  # these flips leave the CRC as it is
            tail = bytes(a ^ b for a, b in zip(payload[-8:], m.to_bytes(8, "little"), strict=True))
            return payload[:-8] + tail
    raise AssertionError("64 bit flips always hold a dependency")


def test_a_payload_that_only_shares_the_previous_ones_crc_is_not_a_repeat():
    """The CRC decides nothing alone: a different volume with the same CRC is compared whole."""
    first = volume(0, (4, 4, 8))
    twin = np.frombuffer(crc_twin(first.tobytes()), np.uint16).reshape(first.shape)
    assert zlib.crc32(twin.tobytes()) == zlib.crc32(first.tobytes())
    assert not np.array_equal(twin, first)
    vols, g = _sent([first, twin, twin])
    assert [v.repeated for v in vols] == [0, 0, 1]
    assert g.counters["repeated"] == 1
