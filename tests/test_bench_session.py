"""`rig bench session` measures real sessions: a few seconds of `rig session --mock` with and
without the estimator, read back from /proc, the experiment file and the truth file.

Nothing here bounds a time: the checks are that the numbers come from the run (volumes and
estimates recorded, every process and its named threads seen using CPU, gaps and sync inside
the limits the session itself enforces) and that the report carries them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rig.bench import proc, session, session_measure
from rig.bench.threadnames import install
from rig.children import core_layout, pin_process


def _named_spinner() -> None:
    """A thread named bench-spinner that uses 0.3 s of CPU, then idles; prints what it used."""
    install()
    used = []

    def spin() -> None:
        sys.stdin.readline()  # the go, once the sampler has seen this thread idle
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.3:
            sum(range(1000))
        used.append(time.thread_time() - t0)
        time.sleep(0.6)  # still alive: the sampler reads the thread's last count

    t = threading.Thread(target=spin, name="bench-spinner")
    t.start()
    t.join()
    print(used[0], flush=True)


def test_the_sampler_counts_the_cpu_of_a_named_thread_of_a_child():
    code = "from tests.test_bench_session import _named_spinner; _named_spinner()"
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    s = proc.CpuSampler(p.pid, {p.pid: "spinner"}, interval_s=0.05).start()
    deadline = time.monotonic() + 30
    while not any(  # the first sample that holds the spinner thread, before it spins
        "bench-spinner" in (proc.stat_of(f) or ("",))[0] for f in _task_stats(p.pid)
    ):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    n0 = len(s.samples)
    while len(s.samples) < n0 + 2:  # a sample after it was seen idle
        time.sleep(0.02)
    t_go = s.samples[-1][0]
    used = float(p.communicate("go\n", timeout=60)[0])
    s.stop()
    assert p.returncode == 0
    use = s.usage(t_go, s.samples[-1][0])
    threads = use["spinner"]["threads"]
    assert "bench-spinner" in threads, threads  # its kernel name is its Python name
    seconds = threads["bench-spinner"] * use["_span_s"]
    tick = 1 / proc.CLK_TCK
    assert abs(seconds - used) <= 2 * tick + 0.1 * used, (seconds, used)  # counted, not timed
    assert use["spinner"]["cpu"] >= threads["bench-spinner"] - 1e-9


def _task_stats(pid: int) -> list:
    try:
        return [proc.PROC / str(pid) / "task" / t / "stat" for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def test_the_core_layout_gives_the_estimator_its_own_cores():
    assert core_layout([0], "auto") is None and core_layout([0, 1], "off") is None
    # 2 cores: nothing pinned by default; the estimator on the last core, the session free to
    # use both, or split
    assert core_layout([0, 1], "auto") is None
    assert core_layout([0, 1], "estimator") == {"estimator": {1}, "session": None}
    assert core_layout([0, 1], "split") == {"estimator": {1}, "session": {0}}
    eight = core_layout(range(8), "auto")
    assert eight == {"estimator": {4, 5, 6, 7}, "session": {0, 1, 2, 3}}
    with pytest.raises(ValueError, match="serve.core_layout = 'fast'"):
        core_layout([0, 1], "fast")


def test_pinning_moves_every_thread_of_a_process():
    mask = os.sched_getaffinity(0)
    one = {min(mask)}
    try:
        assert pin_process(os.getpid(), one) == []
        for tid in os.listdir(f"/proc/{os.getpid()}/task"):
            assert os.sched_getaffinity(int(tid)) == one
    finally:
        pin_process(os.getpid(), mask)
    assert os.sched_getaffinity(0) == mask


def test_gaps_and_stale_limits_come_from_the_record_times_and_the_config():
    t = np.array([0, 2_000_000, 4_000_000, 30_000_000], dtype=np.int64)
    np.testing.assert_allclose(session_measure.gaps_ms(t), [2.0, 2.0, 26.0])
    from rig.config import load

    lim = session.stale_limits_ms(load())
    cfg = load()
    assert lim["wrench"] == pytest.approx(
        1e3 * cfg.safety.wrench_stale_periods / cfg.ftsensor.rate_hz
    )
    assert lim["volume"] == pytest.approx(1e3 * cfg.safety.volume_stale_periods / cfg.oct.rate_hz)


# what is measured here is the benchmark, not the stale limits: a loaded test machine gets
# generous ones (1 s), a fast approach and a force limit the phantom never reaches
TEST_CONFIG = {
    "session": {"approach_height_mm": 0.3, "approach_speed": 1.0},
    "safety": {"force_limit_n": 8.0, "wrench_stale_periods": 500, "volume_stale_periods": 60},
}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    import tomli_w

    out = tmp_path_factory.mktemp("bench-session")
    cfg = out / "user.toml"
    cfg.write_text(tomli_w.dumps(TEST_CONFIG))
    ctx = session.context(out, cfg, 5)
    assert ctx["limits"] == {"wrench": 1000.0, "volume": 1000.0}  # the user's config is kept
    ckpt = session.random_checkpoint("resnet4d", out / "resnet4d.pt")
    without = session.run_one(ctx, "without", 3.0, None)
    withe = session.run_one(ctx, "with", 3.0, ckpt)
    alone = session.serve_alone(ctx, ckpt, 2.0)
    yield ctx, ckpt, without, withe, alone
    shutil.rmtree(ctx["names_dir"], ignore_errors=True)


def test_a_short_run_measures_the_sessions_from_their_files(short_run):
    ctx, _, without, withe, _ = short_run
    for r in (without, withe):
        assert r["status"] == "complete", r
        assert r["volumes"] > 60 and r["wrench"] > 500  # 3 s at 60 Hz and 500 Hz, recorded
        assert 0 < r["wrench_gap_max_ms"] < ctx["limits"]["wrench"]  # the session did not trip
        assert 0 < r["volume_gap_max_ms"] < ctx["limits"]["volume"]
        # measured against the truth file (a loaded machine's mock can send ~1 s late: what
        # the sync budget is about is the bench's report, not this test)
        assert 0 < r["volume_sync_rms_ms"] < 1e4 and 0 < r["wrench_sync_rms_ms"] < 1e4
    assert without["estimated"] == 0 and without["estimates"] == 0
    assert 0 < withe["estimated"] <= withe["volumes"]
    lat = withe["estimate_latency_ms"]
    assert lat.size > 10 and np.all(lat > 0)
    heard = withe["heard"]
    assert heard["n"] > 10 and np.all(heard["compute_ms"] > 0)


def test_a_short_run_names_the_busy_processes_and_threads(short_run):
    _, _, without, withe, alone = short_run
    assert {"rig session", "rig mock"} <= set(without["cpu"])
    assert "rig serve" not in without["cpu"]
    cpu = withe["cpu"]
    assert {"rig session", "rig mock", "rig serve"} <= set(cpu)
    assert cpu["rig serve"]["cpu"] > 0 and cpu["rig session"]["cpu"] > 0
    assert "netft-rdt-rx" in cpu["rig session"]["threads"]  # Python names reach /proc
    assert "oct-mock" in cpu["rig mock"]["threads"]
    assert alone["published"] > 0 and 0 < alone["estimated"] <= alone["published"]
    assert alone["cpu"]["rig serve"]["cpu"] > 0


def test_the_report_carries_the_measured_numbers(short_run):
    import argparse

    ctx, ckpt, without, withe, alone = short_run
    args = argparse.Namespace(duration=3.0, seed=5, serve_duration=2.0, soak_duration=3.0)
    text = session.report(args, ctx, ckpt, [without, withe], alone, None, [withe], None, 0.0)
    assert "| without | complete | " in text and "| with | complete | " in text
    assert f"| {withe['volumes']} | {withe['estimated']} (" in text
    assert "Budgets (issue #13" in text and "volumes estimated >= 99 %" in text
    assert "Soak: 1 back-to-back sessions" in text and "0 false trips" in text
    assert "| with: rig serve |" in text and "| serve alone: rig serve |" in text


def test_a_stale_stop_line_gives_the_gap_that_tripped():
    line = "STOP: stale wrench stream: no wrench for 103.6 ms (limit 100.0 ms)"
    assert session.stale_trip_gap([line]) == {"trip_stream": "wrench", "trip_gap_ms": 103.6}
    line = "STOP: stale volume stream: no volume for 200.9 ms (limit 200.0 ms)"
    assert session.stale_trip_gap(["STOP: force limit: 1.6 N", line])["trip_gap_ms"] == 200.9
    assert session.stale_trip_gap(["STOP: force limit: |F| 1.62 N > 1.5 N"]) == {}


def test_the_soak_tells_real_force_limit_stops_from_false_trips():
    import argparse

    soak = [{"sid": "soak-000", "status": "complete"},
            {"sid": "soak-001", "status": "stopped: force limit"},
            {"sid": "soak-002", "status": "stopped: stale wrench stream", "trip_gap_ms": 117.6}]  # fmt: skip
    text = "\n".join(session._soak(soak, argparse.Namespace(soak_duration=30.0), {"wrench": 100}))
    assert "**1 complete, 1 false trips, 1 real stops (force limit)**" in text
    assert "(soak-002: stopped: stale wrench stream)" in text and "soak-001" not in text
    assert "117.6 ms against the 100 ms stale limit" in text


def test_the_bench_sessions_plan_short_of_the_force_limit_unless_the_config_says(tmp_path):
    import tomllib

    path = session.session_config(tmp_path / "a.toml", None, 5555)
    cfg = tomllib.loads(path.read_text())
    assert cfg["session"]["depth_max_mm"] == session.BENCH_DEPTH_MAX_MM == 2.0
    assert cfg["bus"]["estimate_endpoint"] == "tcp://127.0.0.1:5555"
    user = tmp_path / "user.toml"
    user.write_text("[session]\ndepth_max_mm = 2.8\n")
    cfg = tomllib.loads(session.session_config(tmp_path / "b.toml", user, 5555).read_text())
    assert cfg["session"]["depth_max_mm"] == 2.8
