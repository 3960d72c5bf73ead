"""Someone else re-zeroes the Net F/T box mid-session: the stack notices, by three routes.

The attacker is another socket on this host sending the RDT bias command (0x0042) to the box
every 20 ms, as anyone who reaches a real box can. A zeroed sensor reads no force at any depth,
so the force limit alone is blind; each test here takes away the guards before it to show that
the next one holds by itself: the bias signature in the raw stream, then the geometry (the
contact search's window past the expected surface), the plausibility of force against
indentation, and an estimator that disagrees with the sensor. Judged against the mock's truth:
its true tip force and indentation.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from drivers.ftsensor import codec
from mocks.truth import open_truth
from rig import bus
from rig.devices import SessionError
from tests._session_helpers import (
    LIGHT_OCT,
    PATIENT,
    ControlledMockRig,
    merged,
    run_session,
    when,
    written,
)

pytestmark = pytest.mark.integration

CONTACT_SEARCH = {"session": {"approach_height_mm": 1.0, "approach_speed": 1.0}}
# a slow sine that stays over 1 mm deep for seconds: a box re-zeroed every 20 ms then reads what
# changed in 20 ms, under the plausibility floor (at a fast sine that change can pass the floor:
# the bias-step check is what catches it there, test above)
DEEP = {
    "session": {"depth_min_mm": 2.5, "sine_freq_min_hz": 0.1, "sine_freq_max_hz": 0.12},
    "safety": {"implausible_s": 0.6},
}


class Attacker:
    """Bias commands to the box's RDT port from a socket of its own, every 20 ms."""

    def __init__(self, netft_udp: str):
        host, port = netft_udp.rsplit(":", 1)
        self.box = (host, int(port))
        self.sent = 0
        self.t_first_ns: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            while not self._stop.is_set() and self.sent < 500:
                if self.t_first_ns is None:
                    self.t_first_ns = time.monotonic_ns()
                s.sendto(codec.pack_request(codec.CMD_BIAS), self.box)
                self.sent += 1
                self._stop.wait(0.02)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)


@pytest.fixture
def rig(tmp_path):
    r = ControlledMockRig(tmp_path, merged(LIGHT_OCT))
    try:
        yield r
    finally:
        r.close()


def _without_bias_check(session) -> None:
    session.safety.monitor.bias_check = None  # the next guard must hold by itself


def _truth_after(rig, t_ns: int):
    rig.truth.flush()
    truth = open_truth(rig.truth_path)
    keep = truth["tip/t_ns"] >= t_ns
    force = np.linalg.norm(truth["tip/force"][keep], axis=1)
    return force, truth["tip/indentation"][keep]


def test_a_bias_command_from_another_host_mid_trajectory_stops_the_hexapod(rig, tmp_path):
    attacker = Attacker(rig.endpoints["netft"]["udp"])
    try:
        fire = None

        def on_start(session, plan):
            nonlocal fire
            fire = when(lambda: written(session) >= 40, attacker.start)

        s = run_session(rig, tmp_path / "s", duration_s=6.0, overrides=merged(PATIENT),
                        on_start=on_start)  # fmt: skip
    finally:
        attacker.close()
    assert attacker.sent > 0, "the attack never started"
    assert [r.status for r in s.results] == ["stopped: force sensor re-zeroed"]
    assert "a bias command reached the box" in s.results[0].trip.detail
    cmds = [(t, c) for t, c in rig.hexapod.command_log if t >= attacker.t_first_ns]
    assert any(c == "#24" for _, c in cmds), cmds[:10]
    # the trip's time is the zeroed record's acquisition time (de-jittered), which may lie up to
    # a sample period and the transport's jitter before the datagram that zeroed it was sent
    assert s.results[0].trip.t_ns >= attacker.t_first_ns - 20_000_000


def test_with_the_bias_check_gone_the_contact_search_ends_at_the_surface_window(rig, tmp_path):
    """Re-zeroed from before the tare on, the sensor never feels the contact: the search must
    end at the window past the expected surface, not run on to session.max_approach_mm."""
    attacker = Attacker(rig.endpoints["netft"]["udp"])

    def connected(session) -> None:
        _without_bias_check(session)
        attacker.start()

    try:
        try:
            s = run_session(rig, tmp_path / "s", duration_s=2.0,
                            overrides=merged(PATIENT, CONTACT_SEARCH), on_connected=connected)  # fmt: skip
            outcome = [r.status for r in s.results]
        except SessionError as e:  # no contact within the window: refused
            outcome = str(e)
            assert "safety.surface_window_mm = 1 mm past the expected surface" in outcome
    finally:
        attacker.close()
    assert attacker.sent > 0
    force, indentation = _truth_after(rig, attacker.t_first_ns)
    print(f"outcome {outcome}; true peak {force.max():.3f} N at {indentation.max():.3f} mm")
    cfg = rig.cfg
    limit = cfg["session"]["depth_max_mm"] + cfg["safety"]["surface_window_mm"]
    hidden = cfg["session"]["surface_z_mm"] - cfg["mock"]["surface_z_mm"]  # 0.3 mm deeper
    # whatever the sensor says, the needle never goes further than the depth guard's limit
    # past the expected surface (and a lease): not on to session.max_approach_mm (8 mm)
    assert indentation.max() <= limit - hidden + 0.1, (indentation.max(), outcome)


def test_with_the_bias_check_gone_deep_with_no_force_is_an_implausible_force_stop(rig, tmp_path):
    attacker = Attacker(rig.endpoints["netft"]["udp"])
    try:

        def on_start(session, plan):
            when(lambda: written(session) >= 40, attacker.start)

        s = run_session(rig, tmp_path / "s", duration_s=8.0, overrides=merged(PATIENT, DEEP),
                        on_start=on_start, on_connected=_without_bias_check)  # fmt: skip
    finally:
        attacker.close()
    assert attacker.sent > 0
    assert [r.status for r in s.results] == ["stopped: force implausible for the indentation"]
    force, indentation = _truth_after(rig, attacker.t_first_ns)
    assert force.max() < s.cfg["safety"]["force_limit_n"], force.max()


class OracleEstimator:
    """An estimator that is always right: it publishes the mock's true tip force, 40 ms after
    the time it names (a real one's latency), on its own estimate endpoint at 30 Hz. It stands
    in for a model validated on this tissue, so that what is tested is the agreement check."""

    LAG_NS = 40_000_000

    def __init__(self, rig):
        self.rig = rig
        self.pub = bus.Publisher("tcp://127.0.0.1:0")
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1 / 30):
            t = time.monotonic_ns() - self.LAG_NS
            force = float(np.linalg.norm(self.rig.world.tip_force_at(t_ns=t)))
            self.pub.publish("estimate", bus.estimate_header(
                self.sent, t, self.sent, 0, force, self.LAG_NS, "oracle"))  # fmt: skip
            self.sent += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.pub.close()


AGREEMENT = {"safety": {"disagree_n": 0.15, "disagree_s": 0.3}}


def _only_the_agreement_check(session) -> None:
    _without_bias_check(session)
    session.devices.hexapod.pose_check = None  # no plausibility check either


def _with_oracle(rig, tmp_path, attack: bool, duration_s: float):
    oracle = OracleEstimator(rig)
    attacker = Attacker(rig.endpoints["netft"]["udp"])

    def on_start(session, plan):
        if attack:
            when(lambda: written(session) >= 40, attacker.start)

    try:
        bus_cfg = {"bus": {"estimate_endpoint": oracle.pub.endpoint}}
        s = run_session(rig, tmp_path / "s", duration_s=duration_s,
                        overrides=merged(PATIENT, AGREEMENT, bus_cfg), on_start=on_start,
                        on_connected=_only_the_agreement_check, listen_bus=True)  # fmt: skip
    finally:
        attacker.close()
        oracle.close()
    return s, attacker, oracle


def test_with_the_other_guards_gone_an_estimator_that_disagrees_stops_the_hexapod(rig, tmp_path):
    s, attacker, oracle = _with_oracle(rig, tmp_path, attack=True, duration_s=8.0)
    assert attacker.sent > 0 and oracle.sent > 0
    assert [r.status for r in s.results] == ["stopped: estimate disagrees with the measured force"]
    assert "model oracle" in s.results[0].trip.detail
    cmds = [c for t, c in rig.hexapod.command_log if t >= attacker.t_first_ns]
    assert "#24" in cmds, cmds[:10]
    force, _ = _truth_after(rig, attacker.t_first_ns)
    assert force.max() < s.cfg["safety"]["force_limit_n"], force.max()


def test_an_estimator_that_agrees_with_the_sensor_lets_the_session_complete(rig, tmp_path):
    s, _, oracle = _with_oracle(rig, tmp_path, attack=False, duration_s=5.0)
    assert oracle.sent > 0
    assert [r.status for r in s.results] == ["complete"], s.results[0].trip
    agreement = s.safety.estimates.agreement
    assert agreement.judged > 50 and agreement.count == 0, (agreement.judged, agreement.count)
