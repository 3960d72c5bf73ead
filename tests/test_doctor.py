"""`rig doctor` against the mock rig: each device checked without a move, and each fault the
mock can inject failing its own check, naming what to do."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import tomli_w

from rig.doctor import FAIL, OK, failed, run_checks
from tests._session_helpers import LIGHT_OCT, ControlledMockRig, merged


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = ControlledMockRig(tmp_path_factory.mktemp("doctor"), merged(LIGHT_OCT))
    try:
        yield r
    finally:
        r.close()


def _by_check(checks) -> dict:
    return {(c.device, c.check): c for c in checks}


def test_a_healthy_mock_passes_the_checks_of_what_it_is_and_nothing_moves(rig, tmp_path):
    before = len(rig.hexapod.command_log)
    checks = _by_check(run_checks(rig.config(), seconds=1.0, out_dir=tmp_path))
    assert ("hexapod", "checks") not in checks and ("oct", "checks") not in checks
    for key in [("hexapod", "identity"), ("hexapod", "error code (ERR?)"),
                ("ftsensor", "calibration TCP = HTTP"), ("oct", "shape and dtype")]:  # fmt: skip
        assert checks[key].verdict == OK, checks[key]
    assert "C-887" in checks[("hexapod", "identity")].measured
    sent = [c for _, c in rig.hexapod.command_log[before:]]
    moves = [c for c in sent if c.split(" ")[0] in ("MOV", "MVR", "FRF", "SVO", "VLS", "#24")]
    assert sent and not moves, sent  # queries only


def test_datagrams_lost_on_the_way_fail_the_loss_check(rig, tmp_path):
    rig.netft.set_faults(loss=0.2)
    try:
        checks = _by_check(run_checks(rig.config(), seconds=1.0, out_dir=tmp_path))
    finally:
        rig.netft.set_faults(loss=0.0)
    lost = checks[("ftsensor", "records lost")]
    assert lost.verdict == FAIL and "point-to-point cable" in lost.fix, lost


def test_an_oct_shape_other_than_the_configured_one_fails_and_says_which(rig, tmp_path):
    cfg = rig.config().replace(oct={"shape": [32, 32, 430]})  # the mock sends 32 x 32 x 108
    checks = _by_check(run_checks(cfg, seconds=1.0, out_dir=tmp_path))
    shape = checks[("oct", "shape and dtype")]
    assert shape.verdict == FAIL and "(32, 32, 108)" in shape.measured, shape
    assert "[oct] shape" in shape.fix


def test_a_hexapod_that_does_not_answer_fails_its_connect_and_the_others_are_still_checked(
    rig, tmp_path
):
    from rig.bench.session import free_port

    cfg = rig.config().replace(hexapod={"url": f"tcp://127.0.0.1:{free_port()}",
                                        "connect_timeout_s": 0.5})  # fmt: skip
    checks = run_checks(cfg, seconds=1.0, out_dir=tmp_path)
    by = _by_check(checks)
    assert by[("hexapod", "connect")].verdict == FAIL
    assert "hexapod.url" in by[("hexapod", "connect")].fix
    assert by[("ftsensor", "calibration TCP = HTTP")].verdict == OK  # not hidden by it
    assert [c.device for c in failed(checks)].count("hexapod") == 1


def test_rig_doctor_with_no_rig_there_exits_4_naming_each_device_in_json(tmp_path):
    from rig.bench.session import free_port

    ports = [free_port() for _ in range(4)]  # nothing listens on any of them
    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps({
        "hexapod": {"url": f"tcp://127.0.0.1:{ports[0]}", "connect_timeout_s": 0.5},
        "ftsensor": {"host": "127.0.0.1", "udp_port": ports[1], "tcp_port": ports[2]},
        "oct": {"url": f"tcp://127.0.0.1:{ports[3]}", "connect_timeout_s": 0.5},
    }))  # fmt: skip
    r = subprocess.run(
        [sys.executable, "-m", "rig.cli", "doctor", "--config", str(cfg), "--seconds", "1",
         "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode == 4, r.stdout[-2000:] + r.stderr[-2000:]
    bad = {c["device"] for c in json.loads(r.stdout) if c["verdict"] == FAIL}
    assert bad == {"hexapod", "ftsensor", "oct"}, r.stdout[-3000:]
    assert "Traceback" not in r.stderr
