"""`rig jog` as a person drives it: in tmux (send-keys, capture-pane) against the mock rig. The
steps go through the armed safety path: a jog into the phantom past the force limit is stopped by
the limit (`#24` in the mock controller's own log, no MOV after it), the operator's clear backs
the tip out by the retraction, a named position is saved, and `q` ends it with exit 0."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import tomli_w

from mocks.truth import open_truth

pytestmark = pytest.mark.timeout(180)  # tmux: `make test` installs it (Makefile, tmux)

ROOT = Path(__file__).resolve().parents[1]


class Tmux:
    def __init__(self, name: str, command: str):
        self.name = name
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)
        subprocess.run(["tmux", "new-session", "-d", "-s", name, "-x", "170", "-y", "30", command],
                       check=True)  # fmt: skip

    def screen(self) -> str:
        r = subprocess.run(["tmux", "capture-pane", "-p", "-t", self.name], capture_output=True,
                           text=True)  # fmt: skip
        return r.stdout

    def keys(self, *keys: str) -> None:
        subprocess.run(["tmux", "send-keys", "-t", self.name, *keys], check=True)

    def wait_for(self, pred, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.screen()
            if pred(text):
                return text
            time.sleep(0.1)
        raise AssertionError(f"screen never matched; it shows:\n{self.screen()}")

    def close(self) -> None:
        subprocess.run(["tmux", "kill-session", "-t", self.name], capture_output=True)


def _finished(text: str) -> int:
    """The number the screen puts before its last message: the moves finished so far."""
    for line in text.splitlines():
        if " last  [" in line:
            return int(line.split(" last  [", 1)[1].split("]", 1)[0])
    return -1


def test_a_jog_into_the_phantom_is_stopped_by_the_force_limit_then_cleared_and_retracted(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps({"session": {"approach_speed": 1.0}}))
    truth, positions, done = tmp_path / "truth.h5", tmp_path / "positions.toml", tmp_path / "rc"
    cmd = (f"cd {ROOT} && {sys.executable} -m rig.cli jog --mock --config {cfg} --truth {truth} "
           f"--positions {positions} --force-limit 0.3; echo $? > {done}; sleep 60")  # fmt: skip
    tm = Tmux(f"rig-jog-test-{os.getpid()}", cmd)
    try:
        tm.wait_for(lambda s: "ready: nothing moves but by your keys" in s, 90)
        tm.keys("a")
        tm.wait_for(lambda s: "moved to the approach height" in s)
        assert "+1.500 mm above the expected surface" in tm.screen()
        tm.keys("s", "over-phantom", "Enter")
        tm.wait_for(lambda s: "saved position 'over-phantom'" in s)
        tm.keys("]")  # 0.1 -> 0.5 mm steps
        tm.wait_for(lambda s: "step  0.5 mm" in s)
        for _ in range(20):  # in along the needle until something stops it
            n = _finished(tm.screen())
            tm.keys("i")
            text = tm.wait_for(lambda s, n=n: _finished(s) > n, 30)
            if "STOPPED" in text:
                break
        text = tm.screen()
        assert "STOPPED: force limit: |F_tip|" in text, text
        after_stop = _commands_after_stop(truth)
        assert not [c for c in after_stop if c.startswith(("MOV ", "MVR "))], after_stop
        height = _height(text)
        n = _finished(text)
        tm.keys("c")  # the operator clears the stop: the tip backs out retract_mm
        text = tm.wait_for(lambda s: _finished(s) > n, 60)
        assert "stop cleared by" in text and "latch  clear" in text, text
        assert _height(text) == pytest.approx(height + 2.0, abs=0.05)  # session.retract_mm
        tm.keys("q")
        deadline = time.monotonic() + 30
        while not done.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert done.read_text().strip() == "0", tm.screen()
    finally:
        tm.close()
    saved = tomllib.loads(positions.read_text())["positions"]["over-phantom"]
    assert saved["above_surface_mm"] == pytest.approx(1.5, abs=1e-3)
    assert len(saved["pose"]) == 6


def _commands_after_stop(truth: Path, n: int = 5, timeout_s: float = 30.0) -> list[str]:
    """What the mock controller received after the first #24, once `n` commands have followed
    it (the screen's POS? polls, 10 a second): the live truth file, read as it is written."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            cmds = list(open_truth(truth)["hexapod/command"])
        except (OSError, KeyError):  # not flushed yet
            cmds = []
        if "#24" in cmds and len(cmds) - cmds.index("#24") > n:
            return cmds[cmds.index("#24") + 1 :]
        time.sleep(0.1)
    raise AssertionError("no #24, or nothing after it, in the mock controller's truth")


def _height(text: str) -> float:
    for line in text.splitlines():
        if " tip  " in line:
            return float(line.split(" tip  ", 1)[1].split(" mm", 1)[0])
    raise AssertionError(f"no tip line on the screen:\n{text}")


def test_rig_jog_off_a_terminal_refuses_with_exit_2():
    r = subprocess.run([sys.executable, "-m", "rig.cli", "jog", "--mock"], cwd=ROOT,
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "run it in a terminal" in r.stderr, r.stderr
