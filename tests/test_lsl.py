"""`rig lsl`: the bus as LSL outlets, read back with real pylsl StreamInlets.

LSL stays on this machine: the liblsl config (LSLAPICFG, written before liblsl first reads it)
resolves on loopback only, with a SessionID of its own, and every stream is resolved by this
run's session id in its description, so parallel runs cannot cross.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import tomli_w

_CFG_DIR = Path(tempfile.mkdtemp(prefix="lsl-test-"))
_LSL_CFG = _CFG_DIR / "lsl_api.cfg"
_LSL_CFG.write_text(
    "[ports]\nIPv6 = disable\n"
    "[multicast]\nResolveScope = machine\nListenAddress = 127.0.0.1\n"
    f"[lab]\nKnownPeers = {{127.0.0.1}}\nSessionID = octforce-test-{uuid.uuid4().hex}\n"
    "[log]\nlevel = -2\n"
)
os.environ["LSLAPICFG"] = str(_LSL_CFG)  # before liblsl reads its config (first use)

import pylsl  # noqa: E402  (the dev extra has it)

from rig import bus  # noqa: E402
from rig.config import load  # noqa: E402
from rig.lsl import Bridge, stream_specs  # noqa: E402

REPO = Path(__file__).parents[1]
IDN = "Physik Instrumente, C-887.52, 118012345, 2.5.1.46"  # the mock C-887's *IDN?
RIG = [sys.executable, "-m", "rig.cli"]


def _sid() -> str:
    return f"t{uuid.uuid4().hex[:12]}"


def _inlet(name: str, session_id: str, timeout: float = 10.0):
    pred = f"name='{name}' and desc/session/id='{session_id}'"
    found = pylsl.resolve_bypred(pred, 1, timeout)
    assert found, f"no LSL stream {pred} within {timeout} s"
    inlet = pylsl.StreamInlet(found[0], max_buflen=360, processing_flags=0)
    inlet.open_stream(timeout)
    return inlet


def _pull_all(inlet, quiet_s: float = 1.0, deadline_s: float = 30.0):
    """Every sample until none came for quiet_s: (values (n, k) or list, timestamps (n,))."""
    vals: list = []
    ts: list[float] = []
    end = time.monotonic() + deadline_s
    last = time.monotonic()
    while time.monotonic() < end and time.monotonic() - last < quiet_s:
        chunk, stamps = inlet.pull_chunk(timeout=0.1)
        if stamps:
            vals.extend(chunk)
            ts.extend(stamps)
            last = time.monotonic()
    return vals, np.asarray(ts, float)


def _pull_one(inlet, timeout: float = 5.0):
    sample, t = inlet.pull_sample(timeout=timeout)
    assert sample is not None, "no LSL sample within the timeout"
    return sample, t


def _desc(inlet) -> ET.Element:
    return ET.fromstring(inlet.info(5.0).as_xml())


# ---------------------------------------------------------------------- unit level


def test_lsl_local_clock_is_the_stacks_monotonic_clock():
    # between two readings of CLOCK_MONOTONIC, however long a busy machine takes between them
    # (12 ms seen in a full suite run): any other clock is seconds or hours off
    for _ in range(20):
        a = time.monotonic_ns()
        t = pylsl.local_clock()
        b = time.monotonic_ns()
        assert a / 1e9 - 1e-4 <= t <= b / 1e9 + 1e-4, (a / 1e9, t, b / 1e9)


@pytest.fixture
def bridged():
    """A session bus and an estimate bus on ephemeral loopback ports, and a running Bridge."""
    pub = bus.Publisher("tcp://127.0.0.1:0")
    est = bus.Publisher("tcp://127.0.0.1:0")
    cfg = load(overrides={"bus": {"endpoint": pub.endpoint, "estimate_endpoint": est.endpoint}})
    sid = _sid()
    devices = {"hexapod": {"idn": IDN}}
    br = Bridge(cfg, session_id=sid, devices=devices).start()
    try:
        main, vol, esub = br.subscribers
        bus.connect(pub, main, vol, read=False)
        bus.connect(est, esub, read=False)
        yield pub, est, br, sid, cfg
    finally:
        br.stop()
        pub.close()
        est.close()


def test_each_bus_topic_arrives_in_its_lsl_stream_with_values_and_header_time(bridged):
    pub, est, br, sid, cfg = bridged
    inlets = {k: _inlet(s.name, sid) for k, s in br.specs.items()}
    t0 = time.monotonic_ns() - 123_456_789  # a device time well before the push

    pub.publish("wrench", bus.wrench_header(t0, 4242, 0, [0.1, -0.2, 0.3]), np.arange(6.0))
    s, t = _pull_one(inlets["wrench"])
    assert s == pytest.approx([0.1, -0.2, 0.3, np.sqrt(0.14), 4242.0], abs=1e-12)
    assert abs(t - t0 / 1e9) < 1e-6

    pose = np.array([1.5, -2.0, 30.25, 0.5, -0.25, 1.0])
    pub.publish("pose", bus.pose_header(t0 + 1000), pose)
    s, t = _pull_one(inlets["pose"])
    assert s == pytest.approx(pose.tolist(), abs=0) and abs(t - (t0 + 1000) / 1e9) < 1e-6

    pub.publish("event", bus.event_header("stop", "force limit: 1.6 N > 1.5 N", t0 + 2000))
    s, t = _pull_one(inlets["event"])
    assert s == ["stop: force limit: 1.6 N > 1.5 N"] and abs(t - (t0 + 2000) / 1e9) < 1e-6

    est.publish("estimate", bus.estimate_header(0, t0 + 3000, 77, 2, 0.625, 10, "resnet4d"))
    s, t = _pull_one(inlets["estimate"])
    assert s == [0.625, 2.0, 77.0] and abs(t - (t0 + 3000) / 1e9) < 1e-6
    s, _ = _pull_one(inlets["event"])  # the estimator's model, once, as a marker
    assert s == ["estimator: model resnet4d"]

    from inference.preprocess import depth_map

    shape = tuple(cfg["oct"]["shape"])
    vol = np.random.default_rng(3).integers(0, 4000, size=shape, dtype=np.uint16)
    pub.publish("volume", bus.volume_header(9, t0 + 4000), vol)
    s, t = _pull_one(inlets["volume"])
    assert len(s) == shape[0] * shape[1] + 1 and s[-1] == 9.0
    np.testing.assert_array_equal(np.asarray(s[:-1]), depth_map(vol).reshape(-1))
    assert abs(t - (t0 + 4000) / 1e9) < 1e-6
    assert br.forwarded == {"wrench": 1, "pose": 1, "event": 2, "estimate": 1, "volume": 1}


def test_stream_descriptions_carry_labels_units_device_and_session(bridged):
    pub, est, br, sid, cfg = bridged
    specs = stream_specs(tuple(cfg["oct"]["shape"]))
    for key, spec in specs.items():
        inlet = _inlet(spec.name, sid)
        root = _desc(inlet)
        assert root.findtext("name") == spec.name and root.findtext("type") == spec.type
        assert root.findtext("source_id") == f"octforce-{sid}-{key}"
        chans = root.findall("desc/channels/channel")
        assert [(c.findtext("label"), c.findtext("unit")) for c in chans] == list(spec.channels)
        assert root.findtext("desc/session/id") == sid
        assert root.find("desc/session/experiment") is not None
        assert root.findtext("desc/acquisition/bus_topic") == key
    w = _desc(_inlet("octforce-wrench", sid))
    assert [c.findtext("label") for c in w.findall("desc/channels/channel")] == [
        "fx", "fy", "fz", "magnitude", "ft_sequence"
    ]  # fmt: skip
    assert float(w.findtext("nominal_srate")) == cfg["ftsensor"]["rate_hz"]
    assert w.findtext("channel_format") == "double64"
    assert w.findtext("desc/device/manufacturer") == "ATI Industrial Automation"
    ft = cfg["ftsensor"]
    assert w.findtext("desc/device/url") == f"udp://{ft['host']}:{ft['udp_port']}"
    p = _desc(_inlet("octforce-pose", sid))
    assert p.findtext("desc/device/idn").startswith("Physik Instrumente, C-887.52")
    assert [c.findtext("unit") for c in p.findall("desc/channels/channel")] == ["mm"] * 3 + [
        "deg"
    ] * 3
    e = _desc(_inlet("octforce-events", sid))
    assert e.findtext("channel_format") == "string" and float(e.findtext("nominal_srate")) == 0
    d = _desc(_inlet("octforce-depthmap", sid))
    assert int(d.findtext("channel_count")) == 32 * 32 + 1
    assert float(d.findtext("nominal_srate")) == cfg["oct"]["rate_hz"]


def test_bus_gaps_are_counted_as_drops_and_the_rest_forwarded(bridged):
    pub, est, br, sid, cfg = bridged
    inlet = _inlet("octforce-wrench", sid)
    t0 = time.monotonic_ns()
    for seq in (0, 1, 5, 6):  # 2, 3, 4 never sent: the bus's sequence gap
        h = bus.wrench_header(t0 + seq, seq, 0, [0.0, 0.0, float(seq)])
        h["seq"] = seq
        pub.publish("wrench", h, np.zeros(6))
    vals, _ = _pull_all(inlet, quiet_s=0.5)
    assert [v[4] for v in vals] == [0.0, 1.0, 5.0, 6.0]
    br.stop()
    assert br.forwarded["wrench"] == 4 and br.dropped()["wrench"] == 3
    assert "octforce-wrench 4" in br.summary() and "dropped (bus gaps)" in br.summary()


def test_device_options_become_description_fields_and_bad_ones_are_refused():
    from rig.lsl import LslUsageError, parse_devices

    got = parse_devices([f"hexapod.idn={IDN}", "ftsensor.serial=FT12345", "oct.model=OMES"])
    assert got["hexapod"] == {
        "manufacturer": "Physik Instrumente", "model": "C-887.52", "serial": "118012345",
        "firmware": "2.5.1.46", "idn": IDN,
    }  # fmt: skip
    assert got["ftsensor"] == {"serial": "FT12345"} and got["oct"] == {"model": "OMES"}
    for bad in ("hexapod.idn", "camera.serial=1", "hexapod=PI", "hexapod.a b=1"):
        with pytest.raises(LslUsageError, match="--device"):
            parse_devices([bad])


def test_a_missing_lsl_extra_is_one_line_naming_it_and_exit_2(monkeypatch, capsys):
    from rig.cli import main

    monkeypatch.setitem(sys.modules, "pylsl", None)  # import pylsl raises ImportError
    assert main(["lsl"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["rig lsl: needs the 'lsl' extra: pip install 'octforce-rig[lsl]'"]


# ---------------------------------------------------------------------- integration


def _session_config(tmp_path):
    """A rig.toml for a short mock session on ipc:// bus endpoints in tmp_path."""
    conf = tmp_path / "rig.toml"
    conf.write_text(
        tomli_w.dumps(
            {
                # the publisher holds what the bridge is behind on (at hwm 32 a slow spell
                # of the machine dropped wrench messages once on a full run; drops are
                # test_bus.py's subject, and the bridge counts them as gaps)
                "bus": {
                    "endpoint": f"ipc://{tmp_path}/bus.sock",
                    "estimate_endpoint": f"ipc://{tmp_path}/est.sock",
                    "hwm": 100_000,
                },
                "session": {"approach_height_mm": 0.3, "approach_speed": 1.0},
                # 2 s watchdogs: on this shared test machine a busy core must not stop the
                # session before its experiment (these tests are about forwarding, not watchdogs)
                "safety": {"volume_stale_periods": 120, "wrench_stale_periods": 1000},
            }
        )
    )
    return conf


def test_a_mock_session_arrives_over_lsl_sample_for_sample_with_its_markers(tmp_path):
    from recorder import open_experiment

    sid = _sid()
    conf = _session_config(tmp_path)
    env = dict(os.environ, LSLAPICFG=str(_LSL_CFG), PYTHONUNBUFFERED="1")
    bridge = subprocess.Popen(
        [*RIG, "lsl", "--config", str(conf), "--session-id", sid,
         "--device", f"hexapod.idn={IDN}", "--device", "ftsensor.serial=FT12345"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ready = json.loads(bridge.stdout.readline())
        assert ready["ready"] == "lsl" and ready["session_id"] == sid
        assert ready["streams"] == [s.name for s in stream_specs().values()]
        assert ready["bus"] == f"ipc://{tmp_path}/bus.sock"
        wrench = _inlet("octforce-wrench", sid)
        markers = _inlet("octforce-events", sid)
        assert _desc(wrench).findtext("desc/device/serial") == "FT12345"
        pose_dev = _desc(_inlet("octforce-pose", sid)).find("desc/device")
        assert [pose_dev.findtext(k) for k in ("manufacturer", "model", "serial", "idn")] == [
            "Physik Instrumente", "C-887.52", "118012345", IDN
        ]  # fmt: skip
        session = subprocess.run(
            [*RIG, "session", "--mock", "--config", str(conf), "--experiments", "1",
             "--duration", "3", "--force-limit", "0.5", "--seed", "7", "--out", str(tmp_path / "out"),
             "--session-id", sid, "--quiet"],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert session.returncode == 0, session.stderr[-2000:]
        vals, ts = _pull_all(wrench)
        marks, mts = _pull_all(markers, quiet_s=0.2)
        wrench.close_stream()
        markers.close_stream()
    finally:
        bridge.send_signal(signal.SIGINT)
        out, err = bridge.communicate(timeout=20)
    assert bridge.returncode == 0, err
    assert "forwarded: octforce-wrench" in err and "dropped (bus gaps): octforce-wrench" in err

    files = sorted((tmp_path / "out" / sid).glob("exp-*.h5"))
    assert len(files) == 1, session.stdout[-2000:]
    with open_experiment(files[0]) as exp:
        seq = np.asarray(exp["force/ft_sequence"], np.int64)
        t_ns = np.asarray(exp["force/t_ns"], np.int64)
        tip = np.asarray(exp["force/tip"], float)
        status = exp.status
    # --force-limit 0.5 stops it (on a loaded machine a stale stream may stop it first)
    assert status.startswith("stopped: "), status
    cause = status.removeprefix("stopped: ")
    got = np.asarray(vals, float)
    lsl_seq = got[:, 4].astype(np.int64)
    assert len(seq) > 100 and np.all(np.diff(lsl_seq) > 0)
    keep = seq >= lsl_seq[0]  # from the first ft_sequence the inlet saw
    assert keep.all(), "the inlet was open before the session started"
    idx = np.searchsorted(lsl_seq, seq)
    assert np.all(idx < len(lsl_seq)) and np.array_equal(lsl_seq[idx], seq), "samples missing"
    assert np.max(np.abs(ts[idx] - t_ns / 1e9)) < 1e-6
    np.testing.assert_allclose(got[idx, :3], tip, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[idx, 3], np.linalg.norm(tip, axis=1), rtol=1e-9)

    texts = [m[0] for m in marks]
    starts = [m for m in texts if m.startswith("start: experiment 0 -> ")]
    assert len(starts) == 1 and starts[0].endswith(str(files[0])), texts
    trips = [m for m in texts if m.startswith(f"stop: {cause}")]
    assert trips, texts
    i_start, i_trip = texts.index(starts[0]), texts.index(trips[0])
    assert i_start < i_trip and mts[i_start] < mts[i_trip]
    assert t_ns[0] / 1e9 - 1.0 < mts[i_start] < mts[i_trip] <= t_ns[-1] / 1e9 + 1.0


def test_rig_session_lsl_runs_the_bridge_beside_it_with_identities_and_markers(tmp_path):
    """`rig session --mock --lsl`: the session starts `rig lsl` itself (the devices' identities
    as --device), holds its motion until this inlet records the markers (--lsl-wait), and the
    wrench samples, the identity/start/end markers and the bridge's summary all come through."""
    from recorder import open_experiment

    sid = _sid()
    conf = _session_config(tmp_path)
    env = dict(os.environ, LSLAPICFG=str(_LSL_CFG), PYTHONUNBUFFERED="1")
    session = subprocess.Popen(
        [*RIG, "session", "--mock", "--lsl", "--lsl-wait", "60", "--config", str(conf),
         "--experiments", "1", "--duration", "3", "--seed", "7",
         "--out", str(tmp_path / "out"), "--session-id", sid, "--quiet"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    vals: list = []
    ts: list = []
    marks: list = []
    mts: list = []
    try:
        wrench = _inlet("octforce-wrench", sid, timeout=60.0)  # the wrench inlet first: the
        markers = _inlet("octforce-events", sid, timeout=30.0)  # session waits for this one
        pose_dev = _desc(_inlet("octforce-pose", sid)).find("desc/device")
        wrench_dev = _desc(wrench).find("desc/device")
        end = time.monotonic() + 120
        while time.monotonic() < end:
            running = session.poll() is None
            for inlet, v, t in ((wrench, vals, ts), (markers, marks, mts)):
                chunk, stamps = inlet.pull_chunk(timeout=0.05)
                v.extend(chunk)
                t.extend(stamps)
            if not running:
                break
        for inlet, v, t in ((wrench, vals, ts), (markers, marks, mts)):
            more, stamps = _pull_all(inlet, quiet_s=0.5, deadline_s=5.0)
            v.extend(more)
            t.extend(stamps.tolist())
        out, _ = session.communicate(timeout=30)
    finally:
        if session.poll() is None:
            session.kill()
            session.communicate()
    assert session.returncode == 0, out[-3000:]
    # the bridge's own summary (its stderr line) is in the session's console output
    assert "rig lsl: forwarded: octforce-wrench" in out and "dropped (bus gaps)" in out, out
    assert "exited mid-session" not in out, out

    # the hexapod's *IDN? answer in the descriptions, the calibration source, the OCT url
    assert [pose_dev.findtext(k) for k in ("manufacturer", "model", "serial", "idn")] == [
        "Physik Instrumente", "C-887.52", "118012345", IDN
    ]  # fmt: skip
    assert wrench_dev.findtext("calibration") in ("tcp", "http", "config")
    files = sorted((tmp_path / "out" / sid).glob("exp-*.h5"))
    assert len(files) == 1, out[-2000:]
    with open_experiment(files[0]) as exp:
        seq = np.asarray(exp["force/ft_sequence"], np.int64)
        t_ns = np.asarray(exp["force/t_ns"], np.int64)
        status = exp.status

    # every recorded wrench sample, at its file time, for the same ft_sequence
    got = np.asarray(vals, float)
    stamps = np.asarray(ts, float)
    lsl_seq = got[:, 4].astype(np.int64)
    assert len(seq) > 100 and np.all(np.diff(lsl_seq) > 0)
    idx = np.searchsorted(lsl_seq, seq)
    assert np.all(idx < len(lsl_seq)) and np.array_equal(lsl_seq[idx], seq), "samples missing"
    assert np.max(np.abs(stamps[idx] - t_ns / 1e9)) < 1e-6

    texts = [m[0] for m in marks]
    identity = [m for m in texts if m.startswith("identity: ")]
    # at connect, and again as the experiment starts (for a bridge started after the session)
    assert len(identity) == 2 and identity[0] == identity[1], texts
    assert sum(m.startswith("limits: ") for m in texts) == 2, texts
    ident = json.loads(identity[0].removeprefix("identity: "))
    assert ident["hexapod"]["idn"] == IDN
    start = [m for m in texts if m.startswith("start: experiment 0 -> ")]
    assert start == [f"start: experiment 0 -> {files[0]}"], texts
    end_ = [m for m in texts if m.startswith("end: ")]
    assert end_ == [f"end: experiment 0: {status} -> {files[0]}"], texts
    i_id, i_start, i_end = (texts.index(x) for x in (identity[0], start[0], end_[0]))
    assert i_id < i_start < i_end and mts[i_id] < mts[i_start] < mts[i_end]
    # start: published as recording begins (a wrench's t_ns is its de-jittered device time, so
    # the first recorded one may be a little earlier); end: after the file is closed
    assert t_ns[0] / 1e9 - 1.0 < mts[i_start] < t_ns[-1] / 1e9 < mts[i_end]


def _lsl_session_opts(tmp_path, sid):
    from rig.session import SessionOptions

    return SessionOptions(
        mock=True, lsl=True, experiments=1, duration_s=2.0, seed=7, out=tmp_path / "out",
        session_id=sid, quiet=True,
        overrides={
            "bus": {"endpoint": f"ipc://{tmp_path}/bus.sock",
                    "estimate_endpoint": f"ipc://{tmp_path}/est.sock"},
            "session": {"approach_height_mm": 0.3, "approach_speed": 1.0},
            "safety": {"volume_stale_periods": 120, "wrench_stale_periods": 1000},
        },
    )  # fmt: skip


def test_a_bridge_that_does_not_start_refuses_the_session_before_any_motion(
    tmp_path, monkeypatch, capsys
):
    from rig.children import LslChild
    from rig.commands.session import run_session

    # the real `rig lsl`, refusing: no probe from the bus can arrive within 0 s (exit 4)
    monkeypatch.setattr(LslChild, "BUS_WAIT_S", 0.0)
    sid = _sid()
    assert run_session(_lsl_session_opts(tmp_path, sid)) == 4
    out = capsys.readouterr().out
    refusals = [ln for ln in out.splitlines() if ln.startswith("rig session: refused")]
    assert len(refusals) == 1 and "--lsl: the LSL bridge" in refusals[0], out
    assert "no message from the bus publisher" in refusals[0], out
    assert "hexapod: referencing" not in out and "experiment 0" not in out, out
    assert not list((tmp_path / "out" / sid).glob("exp-*.h5"))
    assert "Traceback" not in out


def test_a_bridge_that_dies_mid_session_is_reported_and_the_session_goes_on(
    tmp_path, monkeypatch, capsys
):
    import threading

    from rig.children import LslChild
    from rig.commands.session import run_session

    started = LslChild.start

    def start_then_die(self, timeout_s=None):
        ready = started(self, timeout_s)
        proc = self.proc
        threading.Timer(0.5, proc.kill).start()  # SIGKILL: no summary line
        return ready

    monkeypatch.setattr(LslChild, "start", start_then_die)
    sid = _sid()
    assert run_session(_lsl_session_opts(tmp_path, sid)) == 0
    out = capsys.readouterr().out
    assert "lsl: rig lsl exited mid-session (status -9)" in out, out
    assert "the session goes on without LSL" in out
    from recorder import open_experiment

    files = list((tmp_path / "out" / sid).glob("exp-*.h5"))
    assert len(files) == 1, out
    with open_experiment(files[0]) as exp:  # recorded to its end: LSL is not the safety path
        assert not exp.status.startswith("aborted"), exp.status
