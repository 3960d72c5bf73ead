"""The CPU hog of `rig bench session --hog`: its processes are busy, end when closed, and end by
themselves at their limit, so a benchmark that dies leaves nothing spinning."""

from __future__ import annotations

import os
import time

import pytest

from rig.bench.hog import CpuHog

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="reads CPU time from /proc")
def test_the_hog_keeps_its_processes_busy_and_ends_them_when_closed():
    hog = CpuHog(2, limit_s=60).start()
    try:
        pids = [p.pid for p in hog._procs]
        deadline = time.monotonic() + 30
        while min(cpu_s(pid) for pid in pids) < 0.2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert min(cpu_s(pid) for pid in pids) >= 0.2  # each spent CPU, not sleep
        assert hog.running == 2
    finally:
        hog.close()
    assert hog.running == 0 and not any(os.path.exists(f"/proc/{pid}/stat") for pid in pids)


def test_the_hog_ends_by_itself_at_its_limit():
    hog = CpuHog(1, limit_s=0.3).start()
    try:
        deadline = time.monotonic() + 30
        while hog.running and time.monotonic() < deadline:
            time.sleep(0.05)
        assert hog.running == 0
        assert hog._procs[0].returncode == 0  # it ended, it was not killed
    finally:
        hog.close()


@pytest.mark.parametrize(("processes", "limit_s"), [(0, 10), (65, 10), (2, 0), (2, 7 * 3600)])
def test_a_hog_out_of_bounds_is_refused(processes, limit_s):
    with pytest.raises(ValueError, match="must be"):
        CpuHog(processes, limit_s)
