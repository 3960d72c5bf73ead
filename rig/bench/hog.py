"""A CPU hog for `rig bench session --hog`: what a session lives with on a shared 2-core host.

Two busy processes at normal priority (the issue's "another program busy on the same machine"),
each a plain Python loop that ends by itself after `limit_s`, so a benchmark that dies cannot
leave them spinning; `close()` ends them at once. Their CPU shows in the load average the report
prints, not in the sessions' own figures.
"""

from __future__ import annotations

import subprocess
import sys

BUSY_LOOP = (
    "import time\n"
    "end = time.monotonic() + {limit_s}\n"
    "while time.monotonic() < end:\n"
    "    sum(range(1000))\n"
)


class CpuHog:
    """`with CpuHog(2, limit_s=600):` runs `processes` busy loops beside the block."""

    def __init__(self, processes: int = 2, limit_s: float = 600.0):
        if not 1 <= processes <= 64:
            raise ValueError(f"hog processes = {processes}: must be 1..64")
        if not 0 < limit_s <= 6 * 3600:
            raise ValueError(f"hog limit = {limit_s} s: must be > 0 and at most 6 h")
        self.processes = int(processes)
        self.limit_s = float(limit_s)
        self._procs: list[subprocess.Popen] = []

    def start(self) -> CpuHog:
        code = BUSY_LOOP.format(limit_s=self.limit_s)
        for _ in range(self.processes):
            self._procs.append(subprocess.Popen([sys.executable, "-c", code]))
        return self

    @property
    def running(self) -> int:
        return sum(p.poll() is None for p in self._procs)

    def close(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                p.kill()
        for p in self._procs:
            p.wait(10)
        self._procs.clear()

    def __enter__(self) -> CpuHog:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
