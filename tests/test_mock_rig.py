"""The composed mock rig: `rig mock`'s ready line and shutdown, the MockRig faces, the fixture."""

from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mocks.rig import SECTIONS, config_overrides
from rig.config import load
from rig.testing import MockRig

PORT_ARGS = ["--hexapod-port", "0", "--netft-udp-port", "0", "--netft-tcp-port", "0",
             "--netft-http-port", "0", "--oct-port", "0"]  # fmt: skip


def _start_mock(*extra: str, stdin=subprocess.DEVNULL) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "rig.cli", "mock", *PORT_ARGS, *extra]
    p = subprocess.Popen(
        cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    r, _, _ = select.select([p.stdout], [], [], 30)
    assert r, "rig mock printed no ready line within 30 s"
    return p, p.stdout.readline()


def _gcs_query(hostport: str, text: bytes) -> bytes:
    host, port = hostport.rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=3) as s:
        s.sendall(text)
        return s.recv(4096)


def test_rig_mock_prints_one_ready_line_serves_and_exits_0_on_sigterm():
    p, line = _start_mock()
    try:
        ready = json.loads(line)
        assert ready["ready"] is True
        assert set(ready) >= {"hexapod", "netft", "oct"}
        assert ready["hexapod"]["serial"].startswith("/dev/")
        for hp in (ready["hexapod"]["tcp"], ready["netft"]["tcp"], ready["netft"]["http"],
                   ready["oct"]):  # fmt: skip
            host, port = hp.rsplit(":", 1)
            assert host == "127.0.0.1" and int(port) > 0
        assert _gcs_query(ready["hexapod"]["tcp"], b"*IDN?\n").startswith(b"Physik Instrumente")
        time.sleep(0.3)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    assert out == ""  # exactly one line on stdout: the ready line, already read


def test_rig_mock_exits_when_its_parent_closes_stdin():
    p, line = _start_mock("--no-serial", "--exit-on-stdin-eof", stdin=subprocess.PIPE)
    try:
        assert json.loads(line)["hexapod"]["serial"] is None
        p.stdin.close()
        assert p.wait(20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
        p.stderr.close()


def test_rig_mock_refuses_a_bad_port_and_a_half_can_option():
    base = [sys.executable, "-m", "rig.cli", "mock", "--no-serial"]
    p = subprocess.run(base + ["--oct-port", "70000"], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "--oct-port = 70000" in (p.stderr + p.stdout)
    p = subprocess.run(base + ["--can-channel", "x"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--can-interface" in p.stderr


def test_each_device_keeps_its_own_clock_from_the_mock_section(mock_rig):
    m = mock_rig.cfg["mock"]
    ft, oc = mock_rig.netft.clock, mock_rig.oct.clock
    assert (ft.offset_ns, ft.drift_ppm) == (m["clock_offset_ns"][0], m["clock_drift_ppm"][0])
    assert (oc.offset_ns, oc.drift_ppm) == (m["clock_offset_ns"][1], m["clock_drift_ppm"][1])
    assert ft.jitter_ns == oc.jitter_ns == m["jitter_ns"] == 1_000_000
    assert ft.offset_ns != 0 and oc.offset_ns != 0 and ft is not oc


def test_config_points_every_device_at_the_mock(mock_rig):
    cfg, ep = mock_rig.config(), mock_rig.endpoints
    assert cfg["hexapod"]["url"] == f"tcp://{ep['hexapod']['tcp']}"
    assert cfg["oct"]["url"] == f"tcp://{ep['oct']}"
    assert f"{cfg['ftsensor']['host']}:{cfg['ftsensor']['udp_port']}" == ep["netft"]["udp"]
    assert f"127.0.0.1:{cfg['ftsensor']['tcp_port']}" == ep["netft"]["tcp"]
    assert cfg["session"] == load()["session"]  # nothing else changed


def test_world_pressing_shows_up_at_the_force_sensor_and_in_the_truth(mock_rig):
    """The hexapod moves the needle into the phantom: the Net F/T mock serves that force."""
    from drivers.hexapod import Hexapod

    cfg = mock_rig.config()
    hx = Hexapod.from_config(cfg["hexapod"])
    hx.connect()
    try:
        hx.servo(True)
        hx.reference(10)
        t_ref = time.monotonic_ns()
        f_free = mock_rig.world.tip_force_at(t_ref)
        hx.move([0, 0, cfg["mock"]["surface_z_mm"] - 1.0, 0, 0, 0])  # 1 mm past the surface
        hx.wait_on_target(10)
        time.sleep(0.2)
        now = time.monotonic_ns()
        f_in = np.linalg.norm(mock_rig.world.tip_force_at(now))
        w = mock_rig.netft.provider(now)
    finally:
        hx.close()
    assert np.linalg.norm(f_free) == 0.0
    assert 0.1 < f_in < 1.0  # the phantom: about 0.3 N at 1 mm
    assert abs(np.linalg.norm(w[:3]) - f_in) < 0.2  # plus the tool's weight (0.12 N)


@pytest.mark.parametrize(
    "mock_rig", [{"overrides": {"safety": {"wrench_stale_periods": 40}}}], indirect=True
)
def test_the_driver_judges_stalls_on_the_one_wrench_stale_setting(mock_rig):
    """[safety] wrench_stale_periods is the watchdog's period and the force sensor driver's."""
    from rig.devices import RigDevices

    cfg = mock_rig.config()
    devices = RigDevices.open(cfg)
    try:
        stale_ns = devices.sensor.source.stale_ns
    finally:
        devices.close()
    assert stale_ns == int(40 * 1e9 / cfg["ftsensor"]["rate_hz"])


@pytest.mark.parametrize(
    "mock_rig", [{"overrides": {"mock": {"material": "tissue"}}}], indirect=True
)
def test_the_fixture_takes_overrides_by_indirect_parametrisation(mock_rig):
    assert mock_rig.cfg["mock"]["material"] == "tissue"
    assert mock_rig.world.material.name == "tissue"


def test_config_overrides_maps_a_ready_line():
    ready = {"hexapod": {"tcp": "127.0.0.1:1"}, "netft": {"udp": "127.0.0.1:2", "tcp":
             "127.0.0.1:3", "http": "127.0.0.1:4", "can": None}, "oct": "127.0.0.1:5"}  # fmt: skip
    assert config_overrides(ready) == {
        "hexapod": {"url": "tcp://127.0.0.1:1"},
        "ftsensor": {"host": "127.0.0.1", "udp_port": 2, "tcp_port": 3, "http_port": 4},
        "oct": {"url": "tcp://127.0.0.1:5"},
    }


def test_close_stops_every_thread_and_frees_the_ports(tmp_path):
    before = {t.ident for t in threading.enumerate()}
    rig = MockRig(load(), tmp_path / "t.h5", serial=True)
    ep = rig.start()
    rig.close()
    time.sleep(0.2)
    left = [t.name for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    assert left == []
    host, port = ep["hexapod"]["tcp"].rsplit(":", 1)
    with pytest.raises(OSError):
        socket.create_connection((host, int(port)), timeout=1).close()


def test_the_mocks_take_plain_sections_and_never_import_rig(tmp_path):
    """mocks.rig.MockRig runs on plain dicts (here: read straight from rig/default.toml) in an
    interpreter that never imports rig, recorder or inference: the rig <-> mocks cycle is gone."""
    default_toml = Path(__file__).resolve().parent.parent / "rig" / "default.toml"
    code = f"""
import sys, tomllib
from mocks.rig import SECTIONS, MockRig
with open({str(default_toml)!r}, "rb") as f:
    cfg = tomllib.load(f)
cfg["mock"]["material"] = "tissue"
rig = MockRig({{name: cfg[name] for name in SECTIONS}}, None, serial=False)
ready = rig.start()
material = rig.world.material.name
rig.close()
leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("rig", "recorder", "inference"))
print(ready["ready"], material, leaked)
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "tissue", "[]"]


def test_the_fixture_hands_the_mocks_plain_copies_of_their_sections(mock_rig):
    assert set(mock_rig.sections) == set(SECTIONS)
    for name in SECTIONS:
        assert type(mock_rig.sections[name]) is dict
        assert mock_rig.sections[name] == mock_rig.cfg[name].to_dict()
    assert mock_rig.overrides() == config_overrides(mock_rig.endpoints)


def test_rig_mock_binds_the_configured_mock_host_unless_host_is_given(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[mock]\nhost = "localhost"\n')
    for extra, want in (([], "localhost"), (["--host", "127.0.0.1"], "127.0.0.1")):
        p, line = _start_mock("--no-serial", "--config", str(cfg), *extra)
        try:
            ready = json.loads(line)
            assert ready["hexapod"]["tcp"].rsplit(":", 1)[0] == want
            assert ready["netft"]["udp"].rsplit(":", 1)[0] == want
        finally:
            p.send_signal(signal.SIGTERM)
            p.communicate(timeout=20)
        assert p.returncode == 0


def test_the_mock_control_channel_refuses_what_it_does_not_know_and_goes_on_serving(tmp_path):
    """rig mock --control-stdin: an unknown name, bad arguments or a line that is not JSON get
    an error answer naming the problem; the mock rig keeps running and answers the next line."""
    from rig.commands.mock_control import CONTROLS, answer
    from tests._session_helpers import ControlledMockRig

    assert answer(None, "not json")["ok"] is False
    assert "not one of" in answer(None, '{"id": 1, "do": "os.system"}')["error"]
    assert "must be an object" in answer(None, '{"do": "truth.flush", "args": [1]}')["error"]
    assert "at most" in answer(None, "x" * 5000)["error"]
    rig = ControlledMockRig(tmp_path)
    try:
        with pytest.raises(RuntimeError, match="stall_mss"):
            rig.netft.set_faults(stall_mss=1)  # the device's own check names the fault
        with pytest.raises(RuntimeError, match="not one of"):
            rig.control("hexapod.close")
        assert rig.hexapod.command_log == []  # still serving; nothing has connected
        assert rig.hexapod.pose_at(0).shape == (6,)
        assert set(CONTROLS) >= {"netft.set_faults", "oct.close", "truth.flush"}
    finally:
        rig.close()
    assert rig._proc.returncode == 0  # stdin closed: it shut down cleanly
