"""Our Hexapod driver against the C-887 mock: the whole command set, stops, faults, fuzzing."""

import socket
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.hexapod import (
    GcsError,
    Hexapod,
    HexapodConnectionLost,
    HexapodError,
    Pose,
    WorkspaceError,
)
from mocks.hexapod import HexapodMock
from mocks.hexapod.server import HELP
from tests._hexapod_helpers import wait_until

COMMAND_PERIOD_S = 0.01  # 100 Hz, hexapod.command_rate_hz


@pytest.fixture
def mock():
    m = HexapodMock(serial=True, velocity=10.0, reference_time_s=0.2)
    m.start()
    yield m
    m.close()


def _connect(mock, url=None, **kw):
    kw.setdefault("workspace_min", [-20.0] * 6)
    kw.setdefault("workspace_max", [20.0] * 6)
    kw.setdefault("read_timeout_s", 0.5)
    hx = Hexapod(url or f"tcp://127.0.0.1:{mock.port}", max_velocity=20.0, **kw)
    hx.connect()
    return hx


@pytest.fixture
def hx(mock):
    h = _connect(mock)
    yield h
    h.close()


@pytest.fixture
def ready(hx):
    hx.reference(timeout=5)
    hx.servo(True)
    return hx


def test_identify_reads_gcs2_idn_axes_and_every_supported_command(mock, hx):
    info = hx.info
    assert info["csv"] == 2.0
    assert info["idn"].split(",")[1].strip() == "C-887.52"
    assert info["axes"] == ["X", "Y", "Z", "U", "V", "W"]
    assert info["commands"] == [name for name, _ in HELP]
    assert set(info["commands"]) == set(mock._handlers)  # HLP? lists exactly what is served
    assert info["missing_commands"] == []


def test_every_received_command_goes_to_the_truth_recorder_with_its_receive_time():
    class Truth:
        def __init__(self):
            self.rows = []

        def hexapod_command(self, t_recv_ns, text):
            self.rows.append((t_recv_ns, text))

    truth = Truth()
    m = HexapodMock(serial=False, truth=truth, reference_time_s=0.0)
    m.start()
    try:
        h = _connect(m)
        h.is_moving()
        h.stop_now()  # returns once #24 is handed to the OS: the mock reads it a moment later
        assert wait_until(lambda: any(c == "#24" for _, c in truth.rows), 5.0)
        h.close()
    finally:
        m.close()
    assert truth.rows == m.command_log
    texts = [c for _, c in truth.rows]
    assert texts[:2] == ["CSV?", "ERR?"] and "#5" in texts and "#24" in texts
    assert all(a <= b for (a, _), (b, _) in zip(truth.rows, truth.rows[1:], strict=False))


def test_reference_is_busy_then_ready_and_referenced(mock, hx):
    assert not any(hx.referenced().values())
    t = threading.Thread(target=hx.reference, kwargs={"timeout": 5})
    t.start()
    assert wait_until(
        lambda: not mock.motion.is_referenced(time.monotonic_ns()) and not hx.is_ready()
    )
    t.join()
    assert hx.is_ready() and all(hx.referenced().values())
    assert "#7" in [c for _, c in mock.command_log]


def test_move_before_reference_raises_error_5(hx):
    with pytest.raises(GcsError) as e:
        hx.move({"X": 1.0})
    assert e.value.code == 5 and e.value.command == "MOV X 1"


def test_move_wait_and_position_equal_target(ready):
    target = Pose(1.5, -2.0, 3.25, 0.5, -0.25, 1.0)
    ready.move(target)
    assert ready.is_moving()
    ready.wait_on_target(timeout=5)
    assert not ready.is_moving()
    assert ready.position() == pytest.approx(target, abs=1e-6)
    ready.move_relative({"X": 0.5})
    ready.wait_on_target(timeout=5)
    assert ready.position().x == pytest.approx(2.0, abs=1e-6)


def test_moves_outside_the_workspace_are_refused_before_sending(mock, ready):
    with pytest.raises(WorkspaceError) as e:
        ready.move({"Y": 25.0})
    assert (e.value.axis, e.value.value, e.value.limit) == ("Y", 25.0, 20.0)
    assert "Y = 25" in str(e.value) and "20" in str(e.value)
    ready.move(Pose(19.0))
    ready.wait_on_target(5)
    n = len(mock.command_log)
    with pytest.raises(WorkspaceError, match="X = 20.5"):
        ready.move_relative({"X": 1.5})
    sent = [c for _, c in mock.command_log[n:]]
    assert not any(c.startswith(("MOV ", "MVR")) for c in sent)


def test_controller_travel_narrows_the_configured_workspace(mock):
    hx = _connect(mock, workspace_min=[-100.0] * 6, workspace_max=[100.0] * 6)
    try:
        lo, hi = hx.limits()
        assert lo == Pose(-50.0, -50.0, -25.0, -15.0, -15.0, -30.0)
        with pytest.raises(WorkspaceError, match="Z = 30"):
            hx.move({"Z": 30.0})
    finally:
        hx.close()


def test_controller_errors_surface_with_code_and_command(ready):
    c = ready.client
    with pytest.raises(GcsError) as e:
        c.command(b"MOV X 1000\n")  # bypasses the workspace check: the controller refuses
    assert e.value.code == 7
    with pytest.raises(GcsError) as e:
        c.command(b"FOO\n")
    assert e.value.code == 2
    with pytest.raises(GcsError) as e:  # a failed query is silent: the real code comes from ERR?
        c.query(b"POS? Q\n", timeout_s=0.1)
    assert e.value.code == 15 and e.value.command == "POS? Q"
    with pytest.raises(GcsError) as e:
        c.command(b"STP\n")
    assert e.value.code == 10
    assert ready.error() == 0


def test_velocity_is_set_only_at_rest(ready):
    ready.set_velocity(5.0)
    assert ready.velocity() == 5.0
    ready.move({"X": 5.0})
    with pytest.raises(HexapodError, match="moving"):
        ready.set_velocity(2.0)
    with pytest.raises(ValueError, match="<= 20"):
        ready.set_velocity(30.0)


def test_pivot_only_when_untilted(ready):
    ready.set_pivot(1.0, 2.0, 3.0)
    assert ready.pivot() == (1.0, 2.0, 3.0)
    ready.move({"U": 1.0})
    ready.wait_on_target(5)
    with pytest.raises(HexapodError, match="U=V=W=0"):
        ready.set_pivot(0.0, 0.0, 0.0)
    with pytest.raises(GcsError) as e:  # and the controller agrees
        ready.client.command(b"SPI R 0 S 0 T 0\n")
    assert e.value.code == 9


def test_halt_stops_motion_and_leaves_no_error(mock, ready):
    ready.move({"X": 10.0})
    time.sleep(0.05)
    ready.halt()
    p = ready.position()
    time.sleep(0.05)
    assert ready.position() == p and not ready.is_moving()
    assert 0 < p.x < 10.0
    assert ready.error() == 0


def test_stop_now_from_another_thread_stops_while_a_query_waits(mock, ready):
    ready.client.read_timeout_s = 1.0
    ready.move({"X": 15.0})  # 1.5 s at 10 mm/s
    time.sleep(0.05)
    outcome = {}

    def waiter():
        t = time.monotonic_ns()
        try:
            ready.client.query(b"POS? Q\n")  # silent: this thread waits the full read timeout
        except HexapodError as e:
            outcome["error"] = e
        outcome["t"] = (t, time.monotonic_ns())

    a = threading.Thread(target=waiter)
    a.start()
    time.sleep(0.1)
    t_call = time.monotonic_ns()

    def stopper():
        ready.stop_now()
        outcome["stop_returned"] = time.monotonic_ns()

    b = threading.Thread(target=stopper)
    b.start()
    assert wait_until(lambda: any(c == "#24" for _, c in mock.command_log), 2.0)
    t_stop = next(t for t, c in mock.command_log if c == "#24")
    a.join()
    b.join()
    # #24 reached the controller while the query was still pending, not after it
    assert outcome["t"][0] < t_stop < outcome["t"][1]
    assert t_stop - t_call < 0.5e9
    # and stop_now() itself did not wait for the query (a safety thread is never held up)
    assert outcome["stop_returned"] < outcome["t"][1]
    # the pose stopped changing within one command period of #24's arrival
    p_stop = mock.pose_at(t_stop + int(COMMAND_PERIOD_S * 1e9))
    assert (mock.pose_at(time.monotonic_ns()) == p_stop).all()
    assert 0 < p_stop[0] < 15.0
    assert isinstance(outcome["error"], HexapodError)
    assert ready.error() == 0  # error 10 was cleared in order


def test_dropped_connection_mid_move_is_a_clear_error_until_reconnect(mock, ready):
    ready.move({"X": 10.0})
    mock.drop_clients()
    with pytest.raises(HexapodConnectionLost, match="not safe to move until reconnect"):
        ready.position()
    assert not ready.safe_to_move
    n = len(mock.command_log)
    with pytest.raises(HexapodConnectionLost):
        ready.move({"X": 1.0})
    assert len(mock.command_log) == n
    ready.reconnect()
    assert ready.safe_to_move
    assert ready.position().x > 0


def test_serial_link_through_the_pty(mock):
    hx = _connect(mock, url=f"serial://{mock.serial_path}?baud=115200")
    try:
        hx.reference(timeout=5)
        hx.servo(True)
        hx.move({"Z": -1.0})
        hx.wait_on_target(5)
        assert hx.position().z == pytest.approx(-1.0)
    finally:
        hx.close()


@pytest.fixture(scope="module")
def fuzz_mock():
    m = HexapodMock(serial=False, reference_time_s=0.0)
    m.start()
    yield m
    m.close()


def _ask(sock: socket.socket, data: bytes, marker: bytes, timeout_s: float = 2.0) -> bytes:
    sock.sendall(data)
    buf = b""
    deadline = time.monotonic() + timeout_s
    while marker not in buf and time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        if not chunk:
            break
        buf += chunk
    return buf


@settings(max_examples=60, deadline=None)
@given(garbage=st.binary(max_size=600))
def test_random_bytes_never_crash_the_mock_and_it_still_answers(fuzz_mock, garbage):
    with socket.create_connection(("127.0.0.1", fuzz_mock.port), timeout=2) as s:
        s.sendall(garbage + b"\n")
        answer = _ask(s, b"*IDN?\n", b"C-887.52")
        assert b"Physik Instrumente, C-887.52" in answer
    assert fuzz_mock.counters["internal_errors"] == 0
    assert fuzz_mock._thread is not None and fuzz_mock._thread.is_alive()
