"""`rig calibrate` under a signal: the hexapod is stopped first, as in a session.

The tool sweep moves the platform through a dozen orientations for a minute or two; a SIGTERM
(systemd, `kill`, a closed terminal's SIGHUP) in the middle of it must send `#24`, write no
fragment, and exit 128 + the signal's number. Judged from the mock's truth file, which logs
every command the controller received."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from mocks.truth import open_truth


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_during_the_tool_sweep_stops_the_hexapod_and_writes_no_fragment(tmp_path, sig):
    out, truth = tmp_path / "calibrate-tool.toml", tmp_path / "truth.h5"
    p = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "calibrate", "tool", "--mock", "--truth", str(truth),
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen = []
    try:
        for line in p.stdout:  # the sweep has begun once its first pose is averaged
            seen.append(line)
            if line.startswith("calibrate tool: pose 1/"):
                break
        assert seen and seen[-1].startswith("calibrate tool: pose 1/"), "".join(seen)[-2000:]
        p.send_signal(sig)
        rest, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    printed = "".join(seen) + rest
    assert p.returncode == 128 + sig, printed[-2000:] + err[-2000:]
    assert "STOP: signal" in printed, printed[-2000:]
    assert not out.exists()  # no fragment from an interrupted sweep
    t = open_truth(truth)
    commands = [c.decode() if isinstance(c, bytes) else str(c) for c in t["hexapod/command"]]
    assert "#24" in commands, commands[-20:]
    after = commands[len(commands) - 1 - commands[::-1].index("#24") + 1 :]
    assert not any(c.startswith(("MOV", "VLS", "FRF")) for c in after), after
