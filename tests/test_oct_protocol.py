"""The OCT stream codec: byte-exact layout, round trips, rejection of corrupted frames, resync."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from drivers.oct.protocol import (
    Decoder,
    ProtocolError,
    encode_frame,
    encode_header,
    header_len,
)


def small(seed: int = 0, shape=(2, 3, 5)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 65535, size=shape, dtype=np.uint16)


def test_header_layout_is_byte_exact():
    head = encode_header(7, -5, (32, 32, 430), np.uint16)
    body = (
        b"OCTV"
        + struct.pack("<HH", 1, 52)
        + struct.pack("<Q", 7)
        + struct.pack("<q", -5)
        + struct.pack("<Q", 32 * 32 * 430 * 2)
        + bytes([2, 3])
        + b"\x00\x00"
        + struct.pack("<III", 32, 32, 430)
    )
    assert head == body + struct.pack("<I", zlib.crc32(body))
    assert len(head) == header_len(3) == 52


def test_frame_is_header_payload_and_payload_crc():
    data = small()
    frame = encode_frame(3, 123456789, data)
    head = encode_header(3, 123456789, data.shape, data.dtype)
    payload = data.astype("<u2").tobytes()
    assert frame == head + payload + struct.pack("<I", zlib.crc32(payload))


def test_round_trip_keeps_index_time_shape_dtype_and_values():
    for dtype in (np.uint8, np.uint16, np.float32, np.float64, np.int16):
        data = (np.arange(60).reshape(3, 4, 5) * 3).astype(dtype)
        (f,) = Decoder().feed(encode_frame(2**40, -(2**62), data))
        assert (f.frame_index, f.t_device_ns) == (2**40, -(2**62))
        assert f.data.dtype == np.dtype(dtype) and f.data.shape == (3, 4, 5)
        np.testing.assert_array_equal(f.data, data)
        assert not f.data.flags.writeable


def test_decoder_accepts_a_stream_cut_into_arbitrary_pieces():
    frames = [encode_frame(i, i * 1000, small(i)) for i in range(5)]
    stream = b"".join(frames)
    dec = Decoder()
    got = []
    rng = np.random.default_rng(1)
    pos = 0
    while pos < len(stream):
        n = int(rng.integers(1, 40))
        got += dec.feed(stream[pos : pos + n])
        pos += n
    assert [f.frame_index for f in got] == list(range(5))
    assert dec.corrupted == 0 and dec.skipped_bytes == 0 and dec.buffered == 0


def test_corrupted_payload_is_rejected_counted_once_and_the_next_frame_read():
    a, b, c = (bytearray(encode_frame(i, 0, small(i))) for i in range(3))
    b[60] ^= 0x01
    dec = Decoder()
    got = dec.feed(bytes(a + b + c))
    assert [f.frame_index for f in got] == [0, 2]
    assert dec.corrupted == 1
    assert "payload CRC32" in dec.last_error
    assert dec.skipped_bytes == len(b)


def test_corrupted_header_field_is_caught_by_the_header_crc():
    a, b, c = (bytearray(encode_frame(i, 0, small(i))) for i in range(3))
    b[9] ^= 0xFF  # frame_index
    dec = Decoder()
    got = dec.feed(bytes(a + b + c))
    assert [f.frame_index for f in got] == [0, 2]
    assert dec.corrupted == 1 and "header CRC32" in dec.last_error


def test_corrupted_length_field_cannot_swallow_the_following_frames():
    frames = [bytearray(encode_frame(i, 0, small(i))) for i in range(4)]
    frames[1][24:32] = struct.pack("<Q", 10**8)  # payload_len
    dec = Decoder()
    got = dec.feed(b"".join(frames))
    assert [f.frame_index for f in got] == [0, 2, 3]
    assert dec.corrupted == 1


def test_corrupted_magic_and_garbage_between_frames_count_once_each():
    a, b, c = (bytearray(encode_frame(i, 0, small(i))) for i in range(3))
    b[0:4] = b"XXXX"
    dec = Decoder()
    got = dec.feed(bytes(a + b + c) + b"junk" + encode_frame(3, 0, small(3)))
    assert [f.frame_index for f in got] == [0, 2, 3]
    assert dec.corrupted == 2
    assert dec.skipped_bytes == len(b) + 4


def test_wrong_version_and_impossible_header_len_are_rejected():
    good = encode_frame(1, 0, small())
    bad_version = bytearray(encode_frame(0, 0, small()))
    bad_version[4] = 9
    bad_hlen = bytearray(encode_frame(0, 0, small()))
    bad_hlen[6:8] = struct.pack("<H", 41)
    for bad, why in ((bad_version, "version = 9"), (bad_hlen, "header_len = 41")):
        dec = Decoder()
        got = dec.feed(bytes(bad) + good)
        assert [f.frame_index for f in got] == [1]
        assert dec.corrupted == 1 and why in dec.last_error


def test_payload_larger_than_the_limit_is_rejected_before_waiting_for_it():
    dec = Decoder(max_payload=100)
    got = dec.feed(
        encode_frame(0, 0, small(shape=(10, 10))) + encode_frame(1, 0, small(shape=(5,)))
    )
    assert [f.frame_index for f in got] == [1]
    assert "payload_len = 200" in dec.last_error


def test_partial_magic_at_the_end_of_a_chunk_is_kept():
    frame = encode_frame(0, 0, small())
    dec = Decoder()
    assert dec.feed(b"zz" + frame[:2]) == []
    (f,) = dec.feed(frame[2:])
    assert f.frame_index == 0 and dec.corrupted == 1  # the two stray bytes


def test_reset_discards_a_partial_frame():
    frame = encode_frame(0, 0, small())
    dec = Decoder()
    dec.feed(frame[:30])
    assert dec.buffered == 30
    dec.reset()
    (f,) = dec.feed(encode_frame(1, 0, small()))
    assert f.frame_index == 1 and dec.corrupted == 0


def test_encoder_refuses_values_the_header_cannot_hold():
    with pytest.raises(ProtocolError, match="dtype"):
        encode_header(0, 0, (2,), np.complex64)
    with pytest.raises(ProtocolError, match="frame_index = -1"):
        encode_header(-1, 0, (2,), np.uint16)
    with pytest.raises(ProtocolError, match="ndim = 9"):
        encode_header(0, 0, (1,) * 9, np.uint16)
    with pytest.raises(ProtocolError, match=r"shape\[1\] = 0"):
        encode_header(0, 0, (2, 0), np.uint16)


def test_big_endian_input_goes_out_little_endian():
    data = np.arange(6, dtype=">u2").reshape(2, 3)
    (f,) = Decoder().feed(encode_frame(0, 0, data))
    np.testing.assert_array_equal(f.data, data)
    assert encode_frame(0, 0, data) == encode_frame(0, 0, data.astype("<u2"))


def test_each_frame_carries_the_receive_tag_of_the_chunk_that_held_its_first_byte():
    a, b, c = (encode_frame(i, 0, small(i)) for i in range(3))
    dec = Decoder()
    assert dec.feed(b"xy" + a[:10], t_ns=100) == []  # two stray bytes, then a's header starts
    (f,) = dec.feed(a[10:] + b[:5], t_ns=200)
    assert (f.frame_index, f.t_start_ns) == (0, 100)
    got = dec.feed(b[5:] + c, t_ns=300)
    assert [(f.frame_index, f.t_start_ns) for f in got] == [(1, 200), (2, 300)]
    # a rejected frame's bytes do not shift the tags of the frame found after it
    bad = bytearray(encode_frame(3, 0, small(3)))
    bad[-10] ^= 0xFF
    dec.feed(bytes(bad), t_ns=400)
    (f,) = dec.feed(encode_frame(4, 0, small(4)), t_ns=500)
    assert (f.frame_index, f.t_start_ns) == (4, 500)
    assert Decoder().feed(a)[0].t_start_ns is None  # untagged bytes: no time
