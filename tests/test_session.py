"""Acquisition sessions on the mock rig, measured against the mock's truth file.

One recorded 10 s session (module fixture) serves the count, synchronisation, label and tip-frame
assertions; `rig session --mock` and a spline session on the bus run their own. Faults are in
test_session_faults.py.
"""

from __future__ import annotations

import getpass
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from mocks.truth import open_truth
from recorder import open_experiment
from rig.children import Child
from rig.devices import SessionError
from rig.geometry import ToolGeometry
from rig.session import Session, SessionOptions, load_config, make_plans
from tests._session_helpers import (
    FAST,
    LIGHT_OCT,
    NO_LIMIT,
    PATIENT,
    ChildMockRig,
    interp_rows,
    merged,
    run_session,
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 10 s sine session on the default mock rig (clock offsets, 100 ppm drift, 1 ms jitter),
    the mock in its own process as real devices are."""
    tmp = tmp_path_factory.mktemp("session")
    rig = ChildMockRig(tmp, shared=LIGHT_OCT)
    try:
        s = run_session(
            rig, tmp / "s", duration_s=10.0, seed=7, overrides=merged(FAST, NO_LIMIT, PATIENT)
        )
        truth_path = rig.truth_path
        tool = rig.cfg["tool"]
    finally:
        rig.close()
    r = s.results[0]
    e = open_experiment(r.path)
    yield {"session": s, "result": r, "exp": e, "truth": open_truth(truth_path), "tool": tool}
    e.close()


def _truth_mid(truth, frame_index: np.ndarray) -> np.ndarray:
    idx = np.searchsorted(truth["oct/frame_index"], frame_index)
    assert np.array_equal(truth["oct/frame_index"][idx], frame_index)
    return truth["oct/t_mid_ns"][idx]


def test_ten_second_session_has_600_volumes_and_5000_wrench_samples_without_drops(recorded):
    r, e = recorded["result"], recorded["exp"]
    assert r.status == "complete" and e.status == "complete"
    # the 10 s experiment (its end is noticed up to a few hundred ms late on a loaded host), and in
    # it every volume at 60 Hz and every wrench record at 500 Hz
    span_s = {k: float(np.ptp(e[f"{k}/t_ns"])) / 1e9 for k in ("oct", "force")}
    assert all(9.8 <= s <= 10.5 for s in span_s.values()), span_s
    assert abs(e.n_volumes - (60 * span_s["oct"] + 1)) <= 2, (e.n_volumes, span_s)
    assert abs(e.n_wrench - (500 * span_s["force"] + 1)) <= 10, (e.n_wrench, span_s)
    c = e.counters
    for stream in ("volume", "wrench", "pose"):
        assert c[stream]["dropped"] == 0, c
    assert c["volume"]["gaps"] == 0 and c["wrench"]["gaps"] == 0
    assert np.all(np.diff(e["oct/frame_index"]) == 1)
    assert r.volumes == e.n_volumes and r.wrenches == e.n_wrench


def test_volume_times_match_the_true_mid_acquisition_times_up_to_a_constant_latency(recorded):
    """The de-jittered times scatter <= 0.5 ms RMS about the truth; their constant offset is the
    floor of the delays no receiver can see (on this shared 2-core machine the all-Python mock
    sends 0.1-1.8 ms late at best, and the session's receive thread wakes late too), which
    `rig calibrate latency` measures and `[oct] latency_offset_ns` removes on a real rig."""
    e, truth = recorded["exp"], recorded["truth"]
    err_ms = (e["oct/t_ns"] - _truth_mid(truth, e["oct/frame_index"])).astype(float) / 1e6
    mean_ms, spread_ms = float(err_ms.mean()), float(err_ms.std())
    send_late_ms = _truth_send_late_ms(truth, e["oct/frame_index"])
    detail = (
        f"volume time error mean {mean_ms:.3f} ms, RMS about it {spread_ms:.3f} ms, RMS "
        f"{float(np.sqrt(np.mean(err_ms**2))):.3f} ms; the mock sent at best "
        f"{send_late_ms.min():.3f} ms (median {np.median(send_late_ms):.3f} ms) after "
        "acquisition end"
    )
    assert spread_ms <= 0.5, detail
    # a line under every receive time: never much before the truth, and late by the delay floor
    assert -0.25 <= mean_ms <= 2.0, detail


def _truth_send_late_ms(truth, frame_index: np.ndarray) -> np.ndarray:
    """How long after its acquisition ended the mock really sent each frame (the designed
    transport jitter, uniform 0-2 ms, plus the mock's own lateness)."""
    idx = np.searchsorted(truth["oct/frame_index"], frame_index)
    half_period = float(np.median(np.diff(truth["oct/t_mid_ns"]))) / 2
    late = truth["oct/t_send_ns"][idx] - (truth["oct/t_mid_ns"][idx] + half_period)
    return late.astype(float) / 1e6


def test_labels_match_the_true_tip_force_within_5_mN(recorded):
    e, truth = recorded["exp"], recorded["truth"]
    t_mid = _truth_mid(truth, e["oct/frame_index"]).astype(float)
    true = np.linalg.norm(
        interp_rows(t_mid, truth["tip/t_ns"].astype(float), truth["tip/force"]), axis=1
    )
    valid = e["label/valid"]
    assert valid.mean() > 0.95
    assert np.all(np.isnan(e["label/force"][~valid]))
    mae_mn = 1000 * float(np.mean(np.abs(e["label/force"][valid] - true[valid])))
    assert mae_mn <= 5.0, f"label MAE {mae_mn:.2f} mN against the true tip force"


def test_tip_frame_forces_match_the_truth_for_a_tilted_tool(recorded):
    e, truth, r = recorded["exp"], recorded["truth"], recorded["result"]
    uvw = r.plan.orientation_deg
    assert max(abs(a) for a in uvw) > 1.0  # the drawn orientation really tilts the tool
    seq = e["force/ft_sequence"]
    j = np.searchsorted(truth["netft/ft_sequence"], seq)
    assert np.array_equal(truth["netft/ft_sequence"][j], seq)
    # the truth's tip force is in the same tip frame as the recorder's: compared as it is, at the
    # true time of each sample (bias, tool gravity and the frame change must all be right)
    t_true = truth["netft/t_send_ns"][j].astype(float)
    expected = interp_rows(t_true, truth["tip/t_ns"].astype(float), truth["tip/force"])
    err = e["force/tip"] - expected
    mean, rms = err.mean(axis=0), np.sqrt((err**2).mean(axis=0))
    assert np.all(np.abs(mean) < 0.002), f"mean error {mean} N"  # bias and gravity gone
    assert np.all(rms < 0.006), f"RMS error {rms} N"  # what is left is the sensor noise
    contact = np.linalg.norm(expected, axis=1) > 0.1
    assert contact.sum() > 500  # the needle really pressed in during the experiment
    assert np.all(np.abs(expected[contact]).max(axis=0) > 0.005)  # every axis carries force


def test_events_trajectory_and_config_are_stored(recorded):
    e, r = recorded["exp"], recorded["result"]
    kinds = [k for _, k, _ in e.events]
    assert kinds[0] == "start" and "devices" in kinds
    # every device counter whole (an event's 480 bytes cut the JSON short before)
    devices = e.counters["devices"]
    assert set(devices) >= {"ftsensor", "oct"}, devices
    assert devices["ftsensor"]["received"] > 0 and "refused" in devices["ftsensor"]
    assert devices["oct"]["received"] > 0 and "repeated" in devices["oct"]
    traj = e.trajectory
    assert traj["kind"] == "sine" and traj["plan"]["index"] == 0
    assert traj["plan"]["depth_mm"] == pytest.approx(r.plan.depth_mm)
    assert 1.0 <= traj["plan"]["depth_mm"] <= 3.0
    assert "[safety]" in e.config_text and e.session_id == "s"
    assert e.n_poses > 200  # POS? sampled at 25 Hz for 10 s


def test_commanded_and_measured_motion_agree_along_the_needle(recorded):
    e = recorded["exp"]
    pose, target = e["hexapod/pose"], e["hexapod/target"]
    lag = np.abs(pose[:, :3] - target[:, :3]).max()
    # mm: the platform follows the streamed targets. 0.1 mm is 50 ms at the sine's peak speed
    # (~2 mm/s); this session waits out stalls of up to 1 s (PATIENT), and a slow spell of the
    # machine once held the target stream ~85 ms (0.18 mm): a broken stream lags by millimetres
    assert lag < 0.25, lag
    assert np.ptp(pose[:, 2]) > 0.9  # it really moved 1-3 mm deep along the needle


def test_the_demo_command_line_is_accepted():
    import argparse

    from rig.commands import session as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    a = p.parse_args(
        "--mock --experiments 2 --duration 10 --out runs --truth runs/t.h5 --plot".split()
    )
    assert a.mock and a.experiments == 2 and a.duration == 10 and a.plot
    assert a.truth == Path("runs/t.h5") and not a.demo_stop
    assert p.parse_args(["--mock", "--demo-stop"]).demo_stop
    demo = (Path(__file__).parents[1] / "Makefile").read_text().split("\ndemo:", 1)[1]
    assert "rig session --mock --demo-stop " in demo.split("\n\n", 1)[0]


def test_only_demo_stop_drives_the_last_mock_experiment_to_the_deepest_point():
    from rig.config import load

    cfg = load()
    deepest = cfg["session"]["depth_max_mm"]
    kw = dict(mock=True, experiments=2, duration_s=10.0, seed=1)
    plain = make_plans(cfg, SessionOptions(**kw))
    demo = make_plans(cfg, SessionOptions(**kw, demo_stop=True))
    assert all(p.depth_mm < deepest for p in plain)  # a plain --mock session is not forced
    assert demo[0] == plain[0] and demo[-1].depth_mm == deepest
    assert demo[-1].frequency_hz >= plain[-1].frequency_hz
    with pytest.raises(ValueError, match="--demo-stop needs --mock"):
        load_config(SessionOptions(demo_stop=True))


def test_a_child_is_ready_on_its_json_line_and_refused_without_one():
    code = "import json, sys, time; print('starting'); print(json.dumps({'x': 1}), flush=True); time.sleep(30)"  # fmt: skip
    child = Child("the test child", [sys.executable, "-c", code])
    try:
        assert child.start(10.0) == {"x": 1} and child.running
    finally:
        assert child.close(5.0) is not None and not child.running
    quiet = Child("the quiet child", [sys.executable, "-c", "import sys; sys.exit('gone')"])
    with pytest.raises(SessionError, match="the quiet child .* exited: gone"):
        quiet.start(10.0)
    slow = Child("the slow child", [sys.executable, "-c", "import time; time.sleep(30)"])
    with pytest.raises(SessionError, match="no ready line in 0.5 s"):
        slow.start(0.5)
    assert not slow.running


def test_the_terminal_operator_asks_only_at_a_terminal(monkeypatch):
    from rig.console import named_operator, terminal_operator
    from rig.safety import Trip

    trip = Trip("force limit", "x", 0)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: False, raising=False)
    assert terminal_operator()(trip) is None  # no terminal: nobody is asked
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True, raising=False)
    monkeypatch.setattr("builtins.input", lambda prompt: "y")
    assert terminal_operator()(trip) == getpass.getuser()
    assert terminal_operator(quiet=True)(trip) is None
    monkeypatch.setattr("builtins.input", lambda prompt: "")
    assert terminal_operator()(trip) is None
    assert named_operator("mock operator")(trip) == "mock operator"


def test_the_display_gets_its_update_rate(monkeypatch):
    from rich.console import Console

    import rig.display
    from rig.commands.session import _start_display
    from rig.config import load

    got: dict = {}

    class FakeDisplay:
        def __init__(self, **kw):
            got.update(kw)

        def start(self) -> str:
            return "http://127.0.0.1:1/"

    monkeypatch.setattr(rig.display, "DisplayServer", FakeDisplay)
    cfg = load(overrides={"display": {"update_hz": 7.0}})
    pub = type("Pub", (), {"endpoint": "tcp://127.0.0.1:1"})()
    assert isinstance(_start_display(Console(quiet=True), cfg, pub), FakeDisplay)
    assert got["update_hz"] == 7.0 and got["window_s"] == cfg["display"]["window_s"]


def test_rig_session_mock_runs_the_embedded_mock_rig_and_tears_it_down(tmp_path):
    cfg = tmp_path / "fast.toml"
    cfg.write_text(tomli_w.dumps(merged(FAST, PATIENT, LIGHT_OCT)))
    out, truth = tmp_path / "runs", tmp_path / "runs" / "truth.h5"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--experiments", "1", "--duration", "2", "--out", str(out), "--truth", str(truth),
           "--plot", "--session-id", "m", "--quiet", "--seed", "5", "--force-limit", "8"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    exp = out / "m" / "exp-000.h5"
    assert f"experiment files: {out / 'm'}/" in p.stdout and f"truth file: {truth}" in p.stdout
    assert (out / "m" / "exp-000.png").stat().st_size > 10_000
    with open_experiment(exp) as e:
        assert e.status == "complete" and 110 <= e.n_volumes <= 130
    t = open_truth(truth)  # the child closed its truth file: complete and readable
    assert len(t["oct/frame_index"]) > e.n_volumes and "#24" not in set(t["hexapod/command"])
    assert "ready" not in p.stderr


def test_a_spline_session_publishes_volume_wrench_pose_and_event_on_the_bus(tmp_path):
    """Against the mock rig in its own process: in the session's interpreter its hexapod answered
    POS? so late under a full suite's load once that only 5 poses were published in 2 s. The
    publisher holds what this test's reader is behind on (at the default [bus] hwm of 32, a
    slow spell of this process's ZeroMQ thread dropped 4 wrench messages once: drops and their
    count are test_bus.py's subject)."""
    from rig import bus

    got: list = []
    mock_rig = ChildMockRig(tmp_path, shared=LIGHT_OCT)
    with (
        bus.Publisher("tcp://127.0.0.1:0", hwm=100_000) as pub,
        bus.Subscriber(pub.endpoint, hwm=100_000) as sub,
    ):
        bus.connect(pub, sub)
        stop = threading.Event()

        def read() -> None:
            while not stop.is_set():
                m = sub.recv(50)
                if m is not None:
                    got.append((m.topic, m.header, None if m.array is None else m.array.shape))

        reader = threading.Thread(target=read)
        reader.start()
        try:
            cfg = mock_rig.config().replace(**merged(FAST, NO_LIMIT, PATIENT))
            plans = make_plans(cfg, SessionOptions(trajectory="spline", duration_s=2.0, seed=2))
            Session(cfg, plans, tmp_path / "b", "b", quiet=True, publisher=pub).run()
        finally:
            stop.set()
            reader.join()
            mock_rig.close()
        gaps = dict(sub.gaps)
    by = {t: [(h, shape) for tt, h, shape in got if tt == t] for t in bus.TOPICS}
    assert len(by["volume"]) > 120 and by["volume"][0][1] == tuple(LIGHT_OCT["oct"]["shape"])
    assert {"frame_index", "t_ns", "seq"} <= set(by["volume"][0][0])
    # the experiment under way rides on every volume from its approach on (a live estimator
    # resets when it changes); the volumes before it (the session's reference) carry none
    assert {h.get("experiment") for h, _ in by["volume"]} <= {None, 0}
    assert by["volume"][-1][0]["experiment"] == 0
    w, shape = by["wrench"][-1]
    assert shape == (6,) and len(w["tip"]) == 3
    assert w["force_n"] == pytest.approx(float(np.linalg.norm(w["tip"])))
    assert {"ft_sequence", "status", "t_ns"} <= set(w) and len(by["wrench"]) > 1000
    assert len(by["pose"]) > 40 and by["pose"][0][1] == (6,)
    kinds = [h["kind"] for h, _ in by["event"]]
    assert "limits" in kinds and "start" in kinds
    assert sum(gaps.values()) == 0
    with open_experiment(tmp_path / "b" / "exp-000.h5") as e:
        assert e.status == "complete" and e.trajectory["kind"] == "spline"
        # the plan's depth is along the surface normal; the needle travels 1/cos(angle) more
        scale = e.trajectory["depth_scale"]
        assert 1.0 <= scale < 1.01
        assert e.trajectory["dmax_mm"] == pytest.approx(e.trajectory["plan"]["depth_mm"] * scale)


FLOOR = {"hexapod": {"workspace_min": [-20.0, -20.0, -16.0, -10.0, -10.0, -10.0]}}


def test_a_contact_search_whose_far_end_is_past_the_workspace_stops_at_its_edge_and_finds_contact(
    tmp_path,
):
    """The search's far end (8 mm down) lies below the workspace floor while the surface does
    not: the search is cut at the floor, never refused whole (it used to abort the session)."""
    rig = ChildMockRig(tmp_path, mock={})  # the hidden truth: the surface 0.3 mm deeper
    try:
        s = run_session(rig, tmp_path / "s", duration_s=1.0, experiments=2,
                        overrides=merged(FAST, NO_LIMIT, FLOOR))  # fmt: skip
    finally:
        rig.close()
    assert [r.status for r in s.results] == ["complete", "complete"]


def test_no_contact_before_the_workspace_floor_refuses_naming_the_limit_and_never_passes_it(
    tmp_path,
):
    rig = ChildMockRig(tmp_path, mock={"surface_z_mm": -17.0})  # below the floor: unreachable
    wide = {"safety": {"surface_window_mm": 10.0}}  # the floor, not the window, ends the search
    try:
        with pytest.raises(
            SessionError,
            match=r"no contact within 4\.\d+ mm, at the hexapod's workspace min Z = -16 mm",
        ):
            run_session(
                rig, tmp_path / "s", duration_s=1.0, overrides=merged(FAST, NO_LIMIT, FLOOR, wide)
            )
    finally:
        rig.close()
    movs = [c for c in open_truth(rig.truth_path)["hexapod/command"] if c.startswith("MOV")]
    zs = [float(c.split(" Z ")[1].split()[0]) for c in movs if " Z " in c]
    assert zs and min(zs) >= -16.0  # the search went to the floor, and no command past it


def test_a_surface_deeper_than_the_window_is_refused_and_no_target_goes_past_the_window(tmp_path):
    """The geometric guard: 1.5 mm deeper than expected, past the 1 mm window: the search ends
    there (it ran on to session.max_approach_mm, 8 mm, before) and says which limit ended it."""
    rig = ChildMockRig(tmp_path, mock={"surface_z_mm": -13.5})
    try:
        with pytest.raises(
            SessionError,
            match=r"no contact within 1\.3\d+ mm, safety\.surface_window_mm = 1 mm past the "
            r"expected surface \(session\.surface_z_mm = -12 mm\)",
        ):
            run_session(rig, tmp_path / "s", duration_s=1.0, overrides=merged(FAST, NO_LIMIT))
    finally:
        rig.close()
    geometry = ToolGeometry(rig.cfg["tool"])
    surface_tip_z = geometry.tip([0, 0, -12.0, 0, 0, 0])[2]  # the tip at the expected surface
    deepest = np.inf
    for c in open_truth(rig.truth_path)["hexapod/command"]:
        words = c.split()
        if words[0] == "MOV" and len(words) == 13:  # every axis: the session's own targets
            pose = [float(words[i + 1]) for i in range(1, 13, 2)]
            deepest = min(deepest, geometry.tip(pose)[2])
    # the tip never commanded further past the expected surface than the 1 mm window
    assert surface_tip_z - deepest <= 1.0 + 1e-3, surface_tip_z - deepest
