"""`rig doctor --confirm FACT` against the mock controller and the mock Net F/T box, through real
sockets: each probe sends exactly what it announces (the controller's own command log says so),
never a motion command, stops before anything else on a moving platform, and reports what came
back; --dry-run sends nothing; an absent device is exit 4 with its reason."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest

from drivers.hexapod import Hexapod
from mocks.hexapod import HexapodMock
from mocks.netft import NetFTMock
from rig.config import load
from rig.doctor.probes import PROBES, run_probe

pytestmark = pytest.mark.timeout(60)

MOTION = ("MOV", "MVR", "FRF", "SVO", "VLS", "STP", "HLT")


@pytest.fixture
def controller():
    m = HexapodMock(serial=False, reference_time_s=0.05)
    m.start()
    yield m
    m.close()


def _cfg_for(mock: HexapodMock):
    return load(overrides={"hexapod": {"url": f"tcp://127.0.0.1:{mock.port}"}})


def _sent(mock: HexapodMock) -> list[str]:
    return [c for _, c in mock.command_log]


def _wait_logged(mock: HexapodMock, n: int, timeout_s: float = 5.0) -> None:
    """The controller logs a command when it reads it: an answerless last byte may trail."""
    deadline = time.monotonic() + timeout_s
    while len(mock.command_log) < n and time.monotonic() < deadline:
        time.sleep(0.01)


def _run(cfg, name, dry_run=False):
    lines: list[str] = []
    code = run_probe(cfg, name, lines.append, dry_run=dry_run)
    return code, lines


def test_the_stop_mid_line_probe_sends_what_it_announces_and_reports_the_stop(controller):
    code, lines = _run(_cfg_for(controller), "hexapod-stop-mid-line")
    assert code == 0, lines
    _wait_logged(controller, 5)
    # the mock runs a line cut by a control byte, then the #24; the empty line after is nothing
    assert _sent(controller) == ["#5", "POS? X", "#24", "ERR?", "#5"]
    text = "\n".join(lines)
    assert lines[1].startswith("will send to the hexapod at tcp://127.0.0.1:")
    assert "'POS? X' with no line feed, #24 (0x18" in lines[1]
    assert "b'X=0.000000\\n': the partial line was run" in text
    assert "b'10\\n': #24 acted (error 10" in text


def test_on_a_moving_platform_the_stop_mid_line_probe_sends_nothing_after_its_5(controller):
    hx = Hexapod(f"tcp://127.0.0.1:{controller.port}", read_timeout_s=1.0)
    hx.connect()
    hx.reference(5)
    hx.servo(True)
    hx.set_velocity(0.5)
    hx.move({"Z": 5.0})  # 10 s of travel at 0.5 mm/s
    before = len(controller.command_log)
    try:
        code, lines = _run(_cfg_for(controller), "hexapod-stop-mid-line")
    finally:
        hx.stop_now()
        hx.close()
    assert code == 0
    assert _sent(controller)[before : before + 1] == ["#5"]
    assert "POS? X" not in _sent(controller)[before:]
    assert any("the platform is not at rest" in line for line in lines), lines


@pytest.mark.parametrize("name", ["hexapod-identity", "hexapod-clients", "hexapod-latency"])
def test_the_hexapod_probes_only_query_and_report_each_answer(controller, name):
    code, lines = _run(_cfg_for(controller), name)
    assert code == 0, lines
    sent = _sent(controller)
    assert sent and not [c for c in sent if c.split(" ")[0] in MOTION], sent
    text = "\n".join(lines)
    if name == "hexapod-identity":
        _wait_logged(controller, 5)
        assert sent == ["*IDN?", "VER?", "HLP?", "#4", "#7"]
        assert "*IDN?: b'Physik Instrumente, C-887" in text
    elif name == "hexapod-clients":
        assert sent == ["*IDN?"] * 3
        assert "both connections are served at once" in text  # what the mock does
    else:
        assert sent.count("#5") == sent.count("POS?") == sent.count("ERR?") == 100
        assert "#5: 100 round trips, p50" in text and "0 unanswered" in text


def test_the_netft_page_probe_lists_the_fields_the_box_serves():
    mock = NetFTMock(http_port=0)
    ready = mock.start()
    try:
        host, port = ready["http"].rsplit(":", 1)
        cfg = load(overrides={"ftsensor": {"host": host, "http_port": int(port)}})
        code, lines = _run(cfg, "netft-http-page")
    finally:
        mock.close()
    assert code == 0, lines
    text = "\n".join(lines)
    assert "cfgcpf = '1000000'  (read by the stack)" in text
    assert "fields the stack needs and did not find: none" in text
    assert mock.stats["http_requests"] == 1


def test_dry_run_sends_nothing_and_says_what_it_would_have_sent(controller):
    for name in PROBES:
        code, lines = _run(_cfg_for(controller), name, dry_run=True)
        assert code == 0 and lines[-1] == "--dry-run: nothing was sent"
        assert lines[1].startswith(f"will send to the {PROBES[name].device} at ")
    assert controller.command_log == []


def test_an_absent_controller_is_exit_4_naming_why():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load(overrides={"hexapod": {"url": f"tcp://127.0.0.1:{port}", "connect_timeout_s": 0.5}})
    code, lines = _run(cfg, "hexapod-identity")
    assert code == 4
    assert lines[-1].startswith("the hexapod could not be probed: ")


def test_rig_doctor_confirm_runs_on_the_mock_and_refuses_options_that_do_not_go_together():
    r = subprocess.run([sys.executable, "-m", "rig.cli", "doctor", "--mock", "--confirm",
                        "hexapod-stop-mid-line"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "#24 acted (error 10" in r.stdout
    for args, says in ((["--dry-run"], "--dry-run goes with --confirm"),
                       (["--confirm", "hexapod-identity", "--json"], "--json is for the checks"),
                       (["--confirm", "vls-while-moving"], "invalid choice")):  # fmt: skip
        r = subprocess.run([sys.executable, "-m", "rig.cli", "doctor", *args],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 2 and says in r.stderr, (args, r.stderr)
