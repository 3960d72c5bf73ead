"""A signal or a kill of `rig session`, in every phase, against a mock rig that outlives it.

The mock rig runs in its own process (as a real controller would, it keeps the last MOV it was
given after the session is gone); the session is a `rig session` process. Each test waits for a
phase's own line on the session's output, then signals or kills it, and judges what the mock's
hexapod actually received and did: its command log and its true pose.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from recorder.reader import open_experiment
from rig import signal_stop
from tests._session_helpers import (
    LIGHT_OCT,
    NO_LIMIT,
    PATIENT,
    ControlledMockRig,
    merged,
    write_config,
)

pytestmark = pytest.mark.integration

# a contact search long enough to be caught in (1.5 mm at 1 mm/s), a retract of a second
SLOW_PHASES = {
    "session": {"approach_height_mm": 1.5, "approach_speed": 1.0, "retract_mm": 10.0},
    "bus": {"endpoint": "tcp://127.0.0.1:0", "estimate_endpoint": "tcp://127.0.0.1:0"},
}
LEASE_MM = 0.3  # safety.motion_lease_mm's default: the most a MOV lies ahead of the pose

# phase -> (the session's line that starts it, or the experiment file; seconds after it)
PHASES = {
    "referencing": ("hexapod: referencing", 0.05),
    "approach": ("above the expected surface", 0.3),
    "contact search": ("contact search:", 0.4),
    "trajectory": ("exp-000.h5", 0.7),
    "retract": ("hexapod: retracting", 0.2),
}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = ControlledMockRig(tmp_path_factory.mktemp("signal-rig"), merged(LIGHT_OCT))
    try:
        yield r
    finally:
        r.close()


def _start_session(rig: ControlledMockRig, tmp: Path, sid: str):
    cfg = write_config(tmp / "rig.toml", rig.endpoints, NO_LIMIT, PATIENT, LIGHT_OCT, SLOW_PHASES)
    out = tmp / "runs"
    log = tmp / f"{sid}.log"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--config", str(cfg), "--duration", "2",
           "--experiments", "2", "--out", str(out), "--session-id", sid, "--seed", "5",
           "--quiet"]  # fmt: skip
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return proc, log, out / sid


def _wait_for_phase(proc, log: Path, folder: Path, phase: str) -> None:
    marker, after_s = PHASES[phase]
    deadline = time.monotonic() + 90
    while True:
        text = log.read_text()
        if (folder / marker).exists() if marker.endswith(".h5") else marker in text:
            break
        assert proc.poll() is None, f"the session ended before {phase!r}:\n{text}"
        assert time.monotonic() < deadline, f"no {phase!r} within 90 s:\n{text}"
        time.sleep(0.01)
    time.sleep(after_s)  # into the phase: its motion under way
    assert proc.poll() is None, f"the session ended during {phase!r}:\n{log.read_text()}"


def _at_rest(rig: ControlledMockRig, timeout_s: float = 20.0) -> np.ndarray:
    """The platform's true pose once it has stopped moving (two readings 0.2 s apart agree)."""
    deadline = time.monotonic() + timeout_s
    last = rig.hexapod.pose_at(t_ns=time.monotonic_ns())
    while True:
        time.sleep(0.2)
        now = rig.hexapod.pose_at(t_ns=time.monotonic_ns())
        if np.abs(now - last).max() < 1e-6:
            return now
        assert time.monotonic() < deadline, f"the platform still moves: {last} -> {now}"
        last = now


def _commands_after(rig: ControlledMockRig, t_ns: int) -> list[tuple[int, str]]:
    return [(t, c) for t, c in rig.hexapod.command_log if t >= t_ns]


def _tip_travel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(b)[:3] - np.asarray(a)[:3]))


SIGNAL_CASES = [
    (phase, sig)
    for phase in PHASES
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGINT)
]


@pytest.mark.parametrize(("phase", "sig"), SIGNAL_CASES, ids=lambda v: getattr(v, "name", v))
def test_every_signal_in_every_phase_sends_24_first_and_exits_128_plus_its_number(
    rig, tmp_path, phase, sig
):
    proc, log, folder = _start_session(rig, tmp_path, "s")
    try:
        _wait_for_phase(proc, log, folder, phase)
        t_sig = time.monotonic_ns()
        pose_sig = rig.hexapod.pose_at(t_ns=t_sig)
        proc.send_signal(sig)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert code == 128 + sig, text
    after = _commands_after(rig, t_sig)
    stops = [t for t, c in after if c == "#24"]
    assert stops, f"no #24 after {sig.name} in {phase}: {after[:20]}\n{text}"
    moved_after = [c for t, c in after if t > stops[0] and c.split()[0] in ("MOV", "VLS", "FRF")]
    assert not moved_after, f"motion commands after the stop: {moved_after[:5]}"
    print(f"{phase}, {sig.name}: #24 {(stops[0] - t_sig) / 1e6:.1f} ms after the signal")
    rest = _at_rest(rig)
    assert _tip_travel(pose_sig, rest) <= LEASE_MM + 0.05, (phase, pose_sig, rest)
    assert not (folder / "exp-001.h5").exists(), text  # the session ended there
    first = folder / "exp-000.h5"  # recorded from the contact on: a file in the last two phases
    assert first.exists() == (phase in ("trajectory", "retract")), text
    if first.exists():
        with open_experiment(first) as e:
            status = e.status
        stopped = "stopped: operator" if sig == signal.SIGINT else "stopped: signal"
        assert status == (stopped if phase == "trajectory" else "complete"), status


@pytest.mark.parametrize("phase", list(PHASES))
def test_a_session_killed_in_any_phase_leaves_the_hexapod_at_most_one_lease_to_go(
    rig, tmp_path, phase
):
    """SIGKILL cannot be caught: what bounds the damage is that no MOV lies far ahead."""
    proc, log, folder = _start_session(rig, tmp_path, "k")
    try:
        _wait_for_phase(proc, log, folder, phase)
        t_kill = time.monotonic_ns()
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    pose_kill = rig.hexapod.pose_at(t_ns=t_kill)
    rest = _at_rest(rig)
    travel = _tip_travel(pose_kill, rest)
    print(f"{phase}: travelled {travel * 1e3:.1f} um after SIGKILL")
    if phase == "referencing":  # FRF is the controller's own move, to its home above the surface
        assert np.allclose(rest, 0.0, atol=1e-6) and rest[2] >= pose_kill[2], (pose_kill, rest)
    else:
        assert travel <= LEASE_MM + 0.05, (phase, travel, pose_kill.tolist(), rest.tolist())
    rig.hexapod.drop_clients()  # the dead session's socket: the next test connects afresh


# --- the guard itself, in this process -------------------------------------------------------


@pytest.mark.parametrize("sig", signal_stop.CAUGHT, ids=lambda s: s.name)
def test_the_guard_runs_the_stop_before_the_signal_unwinds_the_main_thread(sig):
    order: list[str] = []
    before = signal.getsignal(sig)
    with signal_stop.SignalStop(stop=lambda name: order.append(f"stop {name}"), say=order.append):
        with pytest.raises(signal_stop.SessionSignal) as caught:
            os.kill(os.getpid(), sig)
            for _ in range(1000):  # the handler runs between bytecodes of this thread
                time.sleep(0.001)
        order.append("unwound")
    assert caught.value.signum == sig and caught.value.exit_status == 128 + sig
    assert order == [f"stop {sig.name}", "unwound"]
    assert signal.getsignal(sig) == before  # the handler it replaced is back


def test_a_signal_while_a_file_closes_is_held_until_the_next_safe_point():
    stops: list[str] = []
    with signal_stop.SignalStop(stop=stops.append, say=lambda text: None) as guard:
        with signal_stop.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(200):
                time.sleep(0.001)  # not raised here: the file's closing goes on
        assert guard.signum == signal.SIGTERM and stops == ["SIGTERM"]
        with pytest.raises(signal_stop.SessionSignal):
            signal_stop.raise_pending()
        signal_stop.raise_pending()  # once only


def test_a_second_signal_is_another_stop_and_never_raised_into_the_cleanup():
    stops: list[str] = []
    with signal_stop.SignalStop(stop=stops.append, say=lambda text: None) as guard:
        with pytest.raises(signal_stop.SessionSignal):
            os.kill(os.getpid(), signal.SIGHUP)
            for _ in range(1000):
                time.sleep(0.001)
        os.kill(os.getpid(), signal.SIGTERM)  # during the cleanup: no exception
        deadline = time.monotonic() + 5
        while len(stops) < 2 and time.monotonic() < deadline:
            time.sleep(0.001)
    assert stops == ["SIGHUP", "SIGTERM"] and guard.received == [signal.SIGHUP, signal.SIGTERM]
    assert guard.exit_status == 128 + signal.SIGHUP
