"""Estimate-based protection in sessions: `rig session --mock --estimate ckpt.pt` runs `rig serve`
beside the session, records its estimates in /estimate, and stops the hexapod on an estimate over
its limit, with or without a force sensor; a stale estimate stream stops it too.

The checkpoint is the resnet2d-s trained on the recorded mock session of tests/conftest.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w

from mocks.truth import open_truth
from recorder import open_experiment
from rig import bus
from tests._session_helpers import FAST, LIGHT_OCT, NO_LIMIT, PATIENT_WRENCH, merged, run_session

LOW_LIMIT = 0.1  # N: the needle passes it early in any 1-3 mm push; out of contact it reads ~0.01
EPHEMERAL_BUS = {"bus": {"endpoint": "tcp://127.0.0.1:0", "estimate_endpoint": "tcp://127.0.0.1:0"}}
# a loaded 2-core machine can hold an estimate back a few hundred ms: a stale stream is 1 s here
ESTIMATE_SAFETY = {"estimate_limit_n": LOW_LIMIT, "estimate_stale_periods": 60}
STALE_LIMIT_NS = 60 * 1_000_000_000 // 60  # those 60 periods at the mock's 60 Hz


def _session(tmp_path, ckpt, sid: str, *extra_args: str, safety: dict | None = None):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps(merged(FAST, NO_LIMIT, EPHEMERAL_BUS, {"safety": safety or {}})))
    out, truth = tmp_path / "runs", tmp_path / f"truth-{sid}.h5"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--experiments", "1", "--duration", "5", "--out", str(out), "--truth", str(truth),
           "--session-id", sid, "--quiet", "--seed", "5", "--estimate", str(ckpt),
           *extra_args]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    return p, out / sid / "exp-000.h5", truth


def _stop_frame(detail: str) -> int:
    assert "frame_index" in detail, detail
    return int(detail.split("frame_index", 1)[1].split()[0])


def _check_estimate_stop(exp_path, truth_path):
    """The stop tripped on a recorded estimate over the limit, and #24 reached the hexapod after."""
    with open_experiment(exp_path) as e:
        assert e.status == "stopped: estimate limit", e.status
        stops = [(t, d) for t, k, d in e.events if k == "stop"]
        assert len(stops) == 1 and stops[0][1].startswith("estimate limit: "), stops
        frame = _stop_frame(stops[0][1])
        fi, force = e["estimate/frame_index"], e["estimate/force"]
        assert e.n_estimates > 10
        k = np.flatnonzero(fi == frame)
        assert len(k) == 1 and force[k[0]] > LOW_LIMIT  # the estimate that tripped is on file
        assert np.all(force[: k[0]] <= LOW_LIMIT)  # and it was the first one over the limit
        t_trip_recv = int(e["estimate/t_recv_ns"][k[0]])
        # every estimate names a recorded volume and carries its time, but for the first few: the
        # estimator's backlog when the recording began, volumes acquired less than the estimate
        # stream's stale limit before the first recorded one (a loaded host holds more of them)
        t_by_frame = dict(zip(e["oct/frame_index"].tolist(), e["oct/t_ns"].tolist(), strict=True))
        inside = fi >= e["oct/frame_index"][0]
        assert np.all(inside[np.argmax(inside) :])
        backlog_ns = int(e["oct/t_ns"][0]) - e["estimate/t_ns"][~inside]
        assert np.all((backlog_ns > 0) & (backlog_ns < STALE_LIMIT_NS)), backlog_ns
        assert set(fi[inside].tolist()) <= set(t_by_frame)
        assert [t_by_frame[f] for f in fi[inside].tolist()] == e["estimate/t_ns"][inside].tolist()
        assert np.all(np.diff(e["estimate/seq"]) >= 1) and np.all(e["estimate/horizon"] == 0)
        assert np.all(e["estimate/latency_ns"] > 0)
        assert e.estimator["model"] == "resnet2d-s" and e.estimator["horizon"] == 0
        summary = {"estimates": e.n_estimates, "volumes": e.n_volumes, "wrench": e.n_wrench}
    with h5py.File(exp_path, "r") as f:  # plain h5py: units in attributes
        assert f["estimate/force"].dtype == np.float32 and f["estimate/force"].attrs["units"] == "N"
        assert f["estimate/t_ns"].dtype == np.int64 and f["estimate/t_ns"].attrs["units"] == "ns"
        assert f["estimate/latency_ns"].attrs["units"] == "ns"
    t = open_truth(truth_path)
    cmds = [c.decode() if isinstance(c, bytes) else c for c in t["hexapod/command"]]
    stops_at = t["hexapod/t_recv_ns"][[c == "#24" for c in cmds]]
    assert len(stops_at) >= 1, "no #24 at the hexapod"
    assert stops_at.min() > t_trip_recv  # the stop came from that estimate, not before it
    return summary


def test_an_estimate_over_its_limit_stops_the_hexapod_and_is_recorded(trained_checkpoint, tmp_path):
    p, exp, truth = _session(tmp_path, trained_checkpoint["path"], "est", safety=ESTIMATE_SAFETY)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "estimate-based stop in experiment 000: estimate limit" in p.stdout, p.stdout
    summary = _check_estimate_stop(exp, truth)
    with open_experiment(exp) as e:
        assert summary["wrench"] > 100 and e["force/tip"].shape[1] == 3  # the sensor recorded too
        peak = float(np.linalg.norm(e["force/tip"], axis=1).max())
        assert peak < NO_LIMIT["safety"]["force_limit_n"]  # the measured force never tripped
        # the live estimates follow the measured labels of the same volumes
        row = {f: i for i, f in enumerate(e["oct/frame_index"].tolist())}
        idx = np.array([row[f] for f in e["estimate/frame_index"].tolist() if f in row])
        ok = e["label/valid"][idx]
        in_file = np.isin(e["estimate/frame_index"], e["oct/frame_index"])
        est, lab = e["estimate/force"][in_file][ok], e["label/force"][idx][ok]
        assert len(est) > 10 and float(np.mean(np.abs(est - lab))) < 0.1


def test_a_session_without_force_sensor_is_protected_by_estimates_alone(
    trained_checkpoint, tmp_path
):
    p, exp, truth = _session(
        tmp_path, trained_checkpoint["path"], "nosensor", "--no-sensor",
        safety={**ESTIMATE_SAFETY, "estimate_stop": True},
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    assert "protected by the estimator alone" in p.stdout, p.stdout
    summary = _check_estimate_stop(exp, truth)
    with open_experiment(exp) as e:
        assert summary["wrench"] == 0 and summary["volumes"] > 10  # volumes, no wrench stream
        assert e.n_labels == e.n_volumes and not e["label/valid"].any()  # labels never invented
        assert np.isnan(e["label/force"]).all()
        assert e.trajectory["contact"] == "configured surface (no sensor)"
    t = open_truth(truth)
    assert float(np.linalg.norm(t["tip/force"], axis=1).max()) > LOW_LIMIT  # it really pushed


@pytest.mark.parametrize(
    ("args", "safety", "named"),
    [
        (("--no-sensor",), {}, "safety.estimate_stop = true"),
        (("--no-sensor",), {"estimate_stop": True}, "--estimate ckpt.pt"),
    ],
    ids=["without-estimate-stop", "without-estimator"],
)
def test_a_sensorless_session_without_estimate_protection_is_refused_before_any_motion(
    tmp_path, args, safety, named
):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps(merged(FAST, EPHEMERAL_BUS, {"safety": safety})))
    estimate = ["--estimate", str(tmp_path / "x.pt")] if "estimate_stop" not in safety else []
    (tmp_path / "x.pt").write_bytes(b"")
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--out", str(tmp_path / "runs"), "--quiet", *args, *estimate]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    # rig.cli's one line on stderr: `rig session: config error: session.force_sensor = ...`
    assert p.stderr.startswith("rig session: ") and p.stderr.count("\n") == 1, p.stderr
    assert "session.force_sensor" in p.stderr and named in p.stderr
    assert "mock rig: {" not in p.stdout  # refused before the mock rig (or anything) started
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("*.h5"))


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_a_stale_estimate_stream_stops_the_session(child_rig, tmp_path):
    """An estimator that goes quiet mid-experiment (here a stand-in publisher on the bus)."""
    with bus.Publisher("tcp://127.0.0.1:0") as est:
        quiet_after = threading.Event()
        done = threading.Event()

        def feed() -> None:
            seq = 0
            while not done.is_set() and not quiet_after.is_set():
                est.publish("estimate", bus.estimate_header(
                    seq, time.monotonic_ns(), seq, 0, 0.01, 1_000_000, "stand-in"))  # fmt: skip
                seq += 1
                time.sleep(1 / 60)

        feeder = threading.Thread(target=feed)
        feeder.start()
        try:
            s = run_session(
                child_rig, tmp_path / "s", duration_s=6.0,
                overrides=merged(FAST, NO_LIMIT, PATIENT_WRENCH, {
                    "bus": {"estimate_endpoint": est.endpoint},
                    "safety": {"estimate_stop": True, "estimate_stale_periods": 30}}),
                on_start=lambda sess, plan: threading.Timer(1.0, quiet_after.set).start(),
                listen_bus=True,
            )  # fmt: skip
        finally:
            done.set()
            feeder.join()
    r = s.results[0]
    assert r.status == "stopped: stale estimate stream", r.status
    assert "no estimate for" in r.trip.detail
    with open_experiment(r.path) as e:
        assert e.status == r.status and e.n_estimates > 30  # about 1 s of estimates, recorded
        assert any(k == "stop" and "stale estimate stream" in d for _, k, d in e.events)
        assert e.estimator["model"] == "stand-in"
    child_rig.truth.flush()
    t = open_truth(child_rig.truth_path)
    assert "#24" in {c.decode() if isinstance(c, bytes) else c for c in t["hexapod/command"]}


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the processes whose parent is `pid` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid:
            out.append((int(entry.name), cmdline))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_a_session_stops_cleanly_when_its_estimator_is_killed(tmp_path):
    """`rig serve` (the session's child) dies by SIGKILL mid-experiment: with estimate_stop the
    stale estimate stream stops the hexapod (#24), the experiment is closed with that status,
    and the session ends on its own with a summary, exit code 0."""
    from inference import checkpoint, models
    from inference.data import Preprocessing
    from inference.train import TrainConfig, build_checkpoint

    ckpt = tmp_path / "small.pt"  # a random-init resnet2d-s: estimates near 0 N, cheap
    config = TrainConfig(data=["d"], model="resnet2d-s", out=str(ckpt), p=1)
    state = models.build("resnet2d-s", history=1).state_dict()
    checkpoint.save(build_checkpoint(config, state, "depth1", Preprocessing(), [], [], {}), ckpt)
    cfg = tmp_path / "rig.toml"
    safety = {"estimate_stop": True, "estimate_stale_periods": 60}  # 1 s without an estimate
    cfg.write_text(tomli_w.dumps(merged(FAST, NO_LIMIT, EPHEMERAL_BUS, {"safety": safety})))
    out, truth, sid = tmp_path / "runs", tmp_path / "truth.h5", "killed"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--experiments", "1", "--duration", "10", "--out", str(out), "--truth", str(truth),
           "--session-id", sid, "--quiet", "--seed", "5", "--estimate", str(ckpt)]  # fmt: skip
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    exp = out / sid / "exp-000.h5"
    try:
        deadline = time.monotonic() + 120
        while not exp.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert exp.exists(), p.communicate(timeout=30)
        time.sleep(1.5)  # mid-experiment, estimates streaming
        serve = [pid for pid, line in _children(p.pid) if " serve --checkpoint " in line]
        assert len(serve) == 1, _children(p.pid)
        t_kill = time.monotonic_ns()
        os.kill(serve[0], signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stdout + stderr
    assert "estimate-based stop in experiment 000: stale estimate stream" in stdout, stdout
    with open_experiment(exp) as e:
        assert e.status == "stopped: stale estimate stream", e.status
        assert e.n_estimates > 30  # estimates were recorded until the kill
        stops = [(t, d) for t, k, d in e.events if k == "stop"]
        assert len(stops) == 1 and "no estimate for" in stops[0][1], stops
        # none after the estimator died: the newest estimate is for a volume acquired before the
        # kill; what arrives after it was already in flight on the bus (7 ms once on CI)
        assert int(e["estimate/t_ns"][-1]) < t_kill
        assert int(e["estimate/t_recv_ns"][-1]) < t_kill + 500_000_000
    t = open_truth(truth)
    cmds = [c.decode() if isinstance(c, bytes) else c for c in t["hexapod/command"]]
    stops_at = t["hexapod/t_recv_ns"][[c == "#24" for c in cmds]]
    assert len(stops_at) >= 1 and stops_at.min() > t_kill  # the stop came after the kill
