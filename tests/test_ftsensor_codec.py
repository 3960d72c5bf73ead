"""Byte-exact checks of every Net F/T wire format (RDT, TCP 49151, CAN)."""

from __future__ import annotations

import struct

import pytest

from drivers.ftsensor import codec
from drivers.ftsensor.calibration import Calibration, parse_netftapi2
from drivers.ftsensor.stream import FTSensorError, SequenceTracker


def test_start_realtime_request_is_8_bytes_big_endian():
    assert codec.pack_request(codec.CMD_REALTIME, 0) == bytes.fromhex("1234000200000000")
    assert codec.pack_request(codec.CMD_BUFFERED, 1000) == bytes.fromhex("12340003000003e8")
    assert codec.pack_request(codec.CMD_STOP) == bytes.fromhex("1234000000000000")
    assert codec.pack_request(codec.CMD_BIAS) == bytes.fromhex("1234004200000000")
    assert codec.pack_request(codec.CMD_CLEAR_LATCH) == bytes.fromhex("1234004100000000")


def test_extended_request_matches_the_manual_example():
    # ATI manual: 12 34 80 02 00 00 00 00 E0 00 05 80 6E 5A streams to 224.0.5.128:28250
    data = codec.pack_extended_request(codec.CMD_REALTIME, 0, "224.0.5.128", 28250)
    assert data == bytes.fromhex("12 34 80 02 00 00 00 00 E0 00 05 80 6E 5A")
    req = codec.unpack_request(data)
    assert req == codec.Request(codec.CMD_REALTIME, 0, ("224.0.5.128", 28250))


def test_request_round_trip_and_rejections_name_the_field():
    assert codec.unpack_request(bytes.fromhex("12340003000000ff")) == codec.Request(3, 255)
    with pytest.raises(codec.CodecError, match="command_header = 0x4321"):
        codec.unpack_request(bytes.fromhex("4321000200000000"))
    with pytest.raises(codec.CodecError, match="request length = 7"):
        codec.unpack_request(bytes.fromhex("12340002000000"))
    with pytest.raises(codec.CodecError, match="command = 0x0001"):
        codec.unpack_request(bytes.fromhex("1234000100000000"))
    with pytest.raises(codec.CodecError, match="sample_count"):
        codec.pack_request(codec.CMD_REALTIME, 1 << 32)


def test_record_is_36_bytes_three_uint32_then_six_int32():
    counts = (1, -1, 1_000_000, -2_000_000, 0x7FFFFFFF, -0x80000000)
    data = codec.pack_record(7, 0xFFFFFFFF, 0x80010000, counts)
    expected = (
        bytes.fromhex("00000007ffffffff80010000")
        + bytes.fromhex("00000001ffffffff000f4240ffe17b80")
        + bytes.fromhex("7fffffff80000000")
    )
    assert data == expected
    assert codec.unpack_record(data) == codec.Record(7, 0xFFFFFFFF, 0x80010000, counts)


def test_buffered_datagram_holds_n_consecutive_records():
    recs = [codec.Record(i, 100 + i, 0, (i, 0, 0, 0, 0, -i)) for i in range(1, 6)]
    data = codec.pack_records(recs)
    assert len(data) == 5 * 36
    assert data[36:40] == struct.pack(">I", 2)
    assert codec.unpack_records(data) == recs
    for bad in (b"", data[:-1], bytes(36 * 41)):
        with pytest.raises(codec.CodecError, match="datagram length"):
            codec.unpack_records(bad)


def test_status_word_decodes_saturation_latch_and_errors():
    ok = codec.decode_status(0)
    assert not (ok.saturated or ok.latched or ok.error) and ok.flags == ()
    latch = codec.decode_status(0x80010000)
    assert latch.latched and not latch.error and not latch.saturated
    assert latch.flags == ("error", "threshold latched")
    sat = codec.decode_status(0x80020000)
    assert sat.saturated and sat.error
    temp = codec.decode_status(0x80000004)
    assert temp.error and "temperature" in temp.flags


def test_readcalinfo_request_and_24_byte_answer():
    assert codec.pack_read_calinfo() == b"\x01" + bytes(19)
    info = codec.CalInfo(2, 3, 1_000_000, 1_000_000, (1648, 1648, 1648, 23, 23, 23))
    data = codec.pack_calinfo(info)
    assert data == (
        bytes.fromhex("12340203000f4240000f4240") + bytes.fromhex("067006700670001700170017")
    )
    assert len(data) == 24
    assert codec.unpack_calinfo(data) == info
    with pytest.raises(codec.CodecError, match="length = 23"):
        codec.unpack_calinfo(data[:-1])
    with pytest.raises(codec.CodecError, match="forceUnits = 9"):
        codec.unpack_calinfo(data[:2] + b"\x09" + data[3:])
    cal = Calibration.from_calinfo(info)
    assert cal.to_si == (1e-6,) * 6


def test_readft_command_carries_bias_and_latch_bits():
    assert codec.pack_readft(bias=True) == bytes(18) + b"\x00\x01"
    assert codec.pack_readft(clear_latch=True) == bytes(18) + b"\x00\x02"
    assert codec.unpack_tcp_command(codec.pack_readft()) == codec.TCP_READFT


def test_calibration_units_convert_to_si():
    cal = Calibration(1e6, 1e3, "N", "N-mm")
    assert cal.to_si[0] == pytest.approx(1e-6)
    assert cal.to_si[3] == pytest.approx(1e-6)  # 1000 counts per N·mm = 1e6 per N·m
    lb = Calibration(1.0, 1.0, "lbf", "lbf-in")
    assert lb.to_si[0] == pytest.approx(4.4482216152605)


def test_netftapi2_parse_reads_cpf_cpt_and_units():
    xml = "<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000</cfgcpt><cfgfu>2</cfgfu><cfgtu>4</cfgtu></netft>"
    cal = parse_netftapi2(xml)
    assert (cal.counts_per_force, cal.counts_per_torque) == (1e6, 1e3)
    assert (cal.force_unit, cal.torque_unit) == ("N", "N-mm")
    with pytest.raises(FTSensorError, match="cfgcpt"):
        parse_netftapi2("<netft><cfgcpf>1</cfgcpf></netft>")


def test_can_requests_are_one_byte():
    assert [codec.can_request(c) for c in (1, 2, 4, 8)] == [b"\x01", b"\x02", b"\x04", b"\x08"]
    with pytest.raises(codec.CodecError, match="0x03"):
        codec.can_request(3)


def test_can_long_frames_are_little_endian_pairs():
    # the manual's example: bytes 0F CF DA FD = 0xFDDACF0F = -35991793
    counts = (-35991793, 2, 3, 10, 20, 30)
    frames = codec.pack_can_long(counts, 0x80010000, 0xFFFFFFFE)
    assert frames[0] == (1, bytes.fromhex("0fcfdafd") + bytes.fromhex("0a000000"))
    assert frames[1] == (2, bytes.fromhex("0200000014000000"))
    assert frames[2] == (3, bytes.fromhex("030000001e000000"))
    assert frames[3] == (4, bytes.fromhex("00000180feffffff"))
    assert codec.unpack_can_long(dict(frames)) == (counts, 0x80010000, 0xFFFFFFFE)
    with pytest.raises(codec.CodecError, match=r"base\+4: missing"):
        codec.unpack_can_long(dict(frames[:3]))


def test_can_short_frames_pack_fx_tx_fy_ty_then_fz_tz_status_sample():
    frames = codec.pack_can_short((1, 2, 3, -1, -2, -3), 0x8002, 0xFFFF)
    assert frames[0] == (5, bytes.fromhex("0100ffff0200feff"))
    assert frames[1] == (6, bytes.fromhex("0300fdff0280ffff"))
    assert codec.unpack_can_short(dict(frames)) == ((1, 2, 3, -1, -2, -3), 0x80020000, 0xFFFF)
    with pytest.raises(codec.CodecError, match="int16"):
        codec.pack_can_short((40000, 0, 0, 0, 0, 0), 0, 0)


def test_sequence_tracker_counts_lost_across_the_2_32_wrap():
    t = SequenceTracker()
    for s in (0xFFFFFFFD, 0xFFFFFFFE, 1, 2):  # 0xFFFFFFFF and 0 are missing
        assert t.accept(s)
    assert (t.lost, t.duplicates, t.out_of_order) == (2, 0, 0)


def test_sequence_tracker_drops_late_and_repeated_records():
    t = SequenceTracker()
    assert [t.accept(s) for s in (1, 2, 4, 3, 4, 5, 2)] == [1, 1, 1, 0, 0, 1, 0]
    assert (t.lost, t.out_of_order, t.duplicates) == (0, 1, 2)


def test_sequence_tracker_faults_implausible_numbers_without_moving():
    t = SequenceTracker(history=100, max_jump=50, period_ns=2e6)
    ms = 1_000_000
    assert t.accept(10, 0)
    assert not t.accept(10 + 1000, 2 * ms)  # 1000 ahead 2 ms later: no loss burst does that
    assert t.fault["diff"] == 1000 and "ahead" in t.fault["why"] and not t.fault["resync"]
    assert not t.accept(10 - 500, 4 * ms)  # 500 behind, past the 100 of history
    assert "behind" in t.fault["why"]
    assert [t.accept(s, (6 + k) * ms) for k, s in enumerate((11, 12, 14))] == [1, 1, 1]
    assert (t.faults, t.lost, t.duplicates, t.last) == (2, 1, 0, 14)  # the real stream went on


def test_sequence_tracker_takes_a_jump_the_elapsed_time_explains_as_loss():
    t = SequenceTracker(max_jump=50, period_ns=2e6)
    assert t.accept(1, 0)
    assert t.accept(1 + 5000, 10_000_000_000)  # 10 s of silence (a stall): 4999 really lost
    assert (t.faults, t.lost) == (0, 4999)


def test_sequence_tracker_follows_a_consistent_new_numbering_after_resync_after_records():
    t = SequenceTracker(max_jump=50, period_ns=2e6, resync_after=4)
    ms = 1_000_000
    assert t.accept(100, 0)
    got = [t.accept(10**6 + k, (k + 1) * 2 * ms) for k in range(6)]
    assert got == [0, 0, 0, 1, 1, 1] and (t.faults, t.resyncs, t.last) == (3, 1, 10**6 + 5)
    # interleaved with the real stream, a consistent bogus numbering never takes over
    t = SequenceTracker(max_jump=50, period_ns=2e6, resync_after=4)
    assert t.accept(100, 0)
    for k in range(10):
        assert not t.accept(10**6 + k, (2 * k + 1) * ms)
        assert t.accept(101 + k, (2 * k + 2) * ms)
    assert (t.faults, t.resyncs, t.last) == (10, 0, 110)
