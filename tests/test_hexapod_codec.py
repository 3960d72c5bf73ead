"""GCS framing and parsing, byte for byte, and the client's exchanges against a scripted wire."""

import threading

import pytest

from drivers.hexapod import codec
from drivers.hexapod.client import GcsClient, GcsError, GcsTimeout
from drivers.hexapod.driver import Hexapod
from tests._hexapod_helpers import ScriptedTransport

ALL = b"X Y Z U V W"


@pytest.mark.parametrize(
    "args, wire",
    [
        (("MOV", "X", 1.0), b"MOV X 1\n"),
        (("MOV", "X", 1.5, "Y", -2e-05), b"MOV X 1.5 Y -2e-05\n"),
        (("MOV", "Z", 0.1 + 0.2), b"MOV Z 0.3\n"),
        (("SVO", "X", True, "Y", False), b"SVO X 1 Y 0\n"),
        (("VLS", 12345678.125), b"VLS 12345678.125\n"),
        (("POS?",), b"POS?\n"),
        (("#5",), b"\x05"),
        (("#7",), b"\x07"),
        (("#24",), b"\x18"),
    ],
)
def test_commands_are_formatted_like_pipython(args, wire):
    assert codec.encode_command(*args) == wire


def test_pairs_keep_axis_order():
    assert codec.encode_pairs("MOV", {"X": 1, "Z": 2.5}) == b"MOV X 1 Z 2.5\n"


def test_single_character_commands_refuse_arguments():
    with pytest.raises(ValueError, match="no arguments"):
        codec.encode_command("#24", 1)


def test_answer_completion_follows_space_lf_continuation():
    assert not codec.answer_complete(b"X=1 \n")
    assert codec.answer_complete(b"X=1 \nY=2\n")
    assert codec.split_answer(b"X=1 \nY=2\n0\n") == (b"X=1 \nY=2\n", b"0\n")
    assert codec.split_answer(b"X=1 \nY=") == (None, b"X=1 \nY=")


def test_axis_rows_are_read_by_the_name_each_row_carries():
    assert codec.parse_axis_values(b"X=1.5 \nZ=-3e-2\n", ["X", "Z"]) == {"X": 1.5, "Z": -0.03}
    assert codec.parse_axis_values(b"Z=-3e-2 \nX=1.5\n", ["X", "Z"]) == {"X": 1.5, "Z": -0.03}
    assert list(codec.parse_axis_values(b"Z=2 \nX=1\n", ["X", "Z"])) == ["X", "Z"]
    assert codec.parse_axis_values(b"X=1 \nY=0\n", None, bool) == {"X": True, "Y": False}


@pytest.mark.parametrize(
    "answer, message",
    [
        (b"A=1 \nB=2\n", "axis 'A' was not asked for"),  # paired by position, these were Y, Z
        (b"Y=1 \nY=2\n", "axis 'Y' answered twice"),
        (b"Y=1\n", "axis 'Z' missing"),
        (b"Y=1 \nZ=2 \nX=3\n", "axis 'X' was not asked for"),
    ],
)
def test_axis_rows_refuse_an_unasked_repeated_or_missing_axis_naming_the_answer(answer, message):
    with pytest.raises(codec.ProtocolError, match=message) as e:
        codec.parse_axis_values(answer, ["Y", "Z"])
    assert repr(answer) in str(e.value)


def _pos_query(reply: bytes) -> tuple[Hexapod, ScriptedTransport]:
    t = ScriptedTransport([(b"POS? " + ALL + b"\n", reply), (b"ERR?\n", b"0\n")])
    hx = Hexapod(t, read_timeout_s=0.5)
    hx.client.open()
    return hx, t


def test_pos_answered_in_another_order_reads_each_axis_by_its_name():
    hx, t = _pos_query(b"Z=3.25 \nX=1 \nW=-6 \nY=2 \nV=5.5 \nU=-4\n")
    assert hx.position() == (1.0, 2.0, 3.25, -4.0, 5.5, -6.0)  # Z was read as X by position
    assert t.done()


def test_pos_missing_z_is_refused_naming_the_answer():
    reply = b"X=1 \nY=2 \nU=4 \nV=5 \nW=6\n"
    hx, _ = _pos_query(reply)
    with pytest.raises(codec.ProtocolError) as e:
        hx.position()
    assert str(e.value) == (f"axis 'Z' missing from {reply!r} (asked for 6 axes X Y Z U V W)")


def test_axis_rows_refuse_wrong_count_bad_bool_and_bare_lf():
    with pytest.raises(codec.ProtocolError, match="'Z' missing .*asked for 3 axes"):
        codec.parse_axis_values(b"X=1 \nY=2\n", ["X", "Y", "Z"])
    with pytest.raises(codec.ProtocolError, match="boolean"):
        codec.parse_axis_values(b"X=1.0\n", ["X"], bool)
    with pytest.raises(codec.ProtocolError, match="lacks the space"):
        codec.answer_lines(b"X=1\nY=2\n")


def test_numbers_masks_and_ready_bytes():
    assert codec.parse_float(b"2.0\n") == 2.0
    assert codec.parse_int(b"10\n") == 10
    assert codec.parse_mask(b"3F\n") == dict.fromkeys(codec.AXES, True)
    assert codec.parse_mask(b"A\n") == {
        "X": False,
        "Y": True,
        "Z": False,
        "U": True,
        "V": False,
        "W": False,
    }
    assert codec.parse_ready(b"\xb1\n") is True
    assert codec.parse_ready(b"\xb0\n") is False
    for bad in (b"nan\n", b"inf\n", b"1_0\n", b"0x10\n"):
        with pytest.raises(codec.ProtocolError):
            codec.parse_float(bad)
    with pytest.raises(codec.ProtocolError, match="neither"):
        codec.parse_ready(b"1\n")


def test_error_table_has_names_and_texts():
    assert codec.error_info(10) == ("E10_PI_CNTR_STOP", "Controller was stopped by command")
    assert codec.error_info(15)[1] == "Invalid axis identifier"
    assert codec.error_info(4242)[0] == "E4242_UNKNOWN"


def test_server_side_splits_on_lf_and_control_bytes():
    cmds, rest = codec.split_commands(b"\x18ERR?\nFRF X\nERR?\n\x05POS? X")
    assert cmds == [b"\x18", b"ERR?", b"FRF X", b"ERR?", b"\x05"]
    assert rest == b"POS? X"
    assert [codec.command_text(c) for c in cmds[:1]] == ["#24"]
    assert codec.format_answer(["X=1", "Y=2"]) == b"X=1 \nY=2\n"
    assert codec.format_axis_answer([("X", 1.5), ("Y", True)]) == b"X=1.500000 \nY=1\n"


def test_client_sends_err_after_each_command_and_raises_with_code_name_command():
    t = ScriptedTransport([(b"MOV X 1\n", None), (b"ERR?\n", b"7\n")])
    c = GcsClient(t, read_timeout_s=0.5)
    c.open()
    with pytest.raises(GcsError) as e:
        c.command(codec.encode_command("MOV", "X", 1.0))
    assert (e.value.code, e.value.name, e.value.command) == (
        7,
        "E7_PI_CNTR_POS_OUT_OF_LIMITS",
        "MOV X 1",
    )
    assert "Position out of limits" in str(e.value) and t.done()


def test_failed_query_reports_the_real_error_not_a_timeout():
    t = ScriptedTransport([(b"POS? Q\n", None), (b"ERR?\n", b"15\n")])
    c = GcsClient(t, read_timeout_s=0.1)
    c.open()
    with pytest.raises(GcsError) as e:
        c.query(b"POS? Q\n")
    assert e.value.code == 15 and e.value.command == "POS? Q" and t.done()


def test_silent_query_with_no_error_is_a_timeout():
    t = ScriptedTransport([(b"POS?\n", None), (b"ERR?\n", b"0\n")])
    c = GcsClient(t, read_timeout_s=0.1)
    c.open()
    with pytest.raises(GcsTimeout, match="ERR. = 0"):
        c.query(b"POS?\n")


def test_check_errors_off_sends_no_err():
    t = ScriptedTransport([(b"MOV X 1\n", None), (b"POS? X\n", b"X=1\n")])
    c = GcsClient(t, read_timeout_s=0.5, check_errors=False)
    c.open()
    c.command(b"MOV X 1\n")
    assert c.query(b"POS? X\n") == b"X=1\n" and t.done()


def test_stop_now_writes_only_24_and_the_next_err_absorbs_its_error_10():
    t = ScriptedTransport([(b"\x18", None), (b"MOV X 1\n", None), (b"ERR?\n", b"10\n")])
    c = GcsClient(t, read_timeout_s=0.5)
    c.open()
    c.stop_now()
    assert t.written == [b"\x18"]  # nothing awaited by the thread that stopped
    c.command(b"MOV X 1\n")  # its ERR? reads the stop's 10: absorbed, not raised
    assert t.written == [b"\x18", b"MOV X 1\n", b"ERR?\n"] and t.done()


def _idn_script(tmn: bytes, tmx: bytes) -> list:
    return [
        (b"CSV?\n", b"2.0\n"),
        (b"ERR?\n", b"0\n"),
        (b"*IDN?\n", b"Physik Instrumente, C-887.52, 1, 2\n"),
        (b"ERR?\n", b"0\n"),
        (b"SAI? ALL\n", b"X \nY \nZ \nU \nV \nW\n"),
        (b"ERR?\n", b"0\n"),
        (b"HLP?\n", b"The following commands are valid: \nMOV x \nPOS? y \nend of help\n"),
        (b"ERR?\n", b"0\n"),
        (b"TMN? " + ALL + b"\n", tmn),
        (b"ERR?\n", b"0\n"),
        (b"TMX? " + ALL + b"\n", tmx),
        (b"ERR?\n", b"0\n"),
    ]


def test_driver_identifies_and_intersects_travel_with_workspace_before_sending():
    tmn = b"X=-50 \nY=-50 \nZ=-5 \nU=-15 \nV=-15 \nW=-30\n"
    tmx = b"X=50 \nY=50 \nZ=25 \nU=15 \nV=15 \nW=30\n"
    script = _idn_script(tmn, tmx) + [(b"MOV X 1.5 Z -4\n", None), (b"ERR?\n", b"0\n")]
    t = ScriptedTransport(script)
    hx = Hexapod(t, workspace_min=[-20] * 6, workspace_max=[20] * 6, read_timeout_s=0.5)
    info = hx.connect()
    assert info["commands"] == ["MOV", "POS?"] and info["idn"].startswith("Physik")
    lo, hi = hx.limits()
    assert lo.z == -5 and hi.z == 20 and lo.x == -20
    hx.move({"x": 1.5, "z": -4})
    with pytest.raises(ValueError, match=r"Z = -6 .*>= -5"):
        hx.move({"Z": -6.0})
    assert t.done()  # nothing was written for the refused move


def test_stop_while_busy_returns_at_once_and_the_next_err_absorbs_its_10():
    t = ScriptedTransport(
        [
            (b"\x18", None),
            (b"MOV X 1\n", None),
            (b"ERR?\n", b"10\n"),  # the stop's error, read in wire order: absorbed
            (b"MOV X 2\n", None),
            (b"ERR?\n", b"10\n"),  # no stop pending any more: a real error 10
        ]
    )
    c = GcsClient(t, read_timeout_s=0.5)
    c.open()
    held, release = threading.Event(), threading.Event()

    def busy():
        with c._qlock:
            held.set()
            release.wait(5)

    other = threading.Thread(target=busy)
    other.start()
    held.wait(5)
    c.stop_now()  # returns although another thread holds the query lock
    assert t.written == [b"\x18"]
    release.set()
    other.join()
    c.command(b"MOV X 1\n")
    with pytest.raises(GcsError) as e:
        c.command(b"MOV X 2\n")
    assert e.value.code == 10 and t.done()
