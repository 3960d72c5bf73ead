"""CPU used per process and per thread of a process tree, read from Linux /proc (no psutil).

`CpuSampler(root_pid, roles)` samples the tree under `root_pid` every `interval_s` in a thread:
each process's utime + stime (/proc/<pid>/stat, dead threads included) and each thread's
(/proc/<pid>/task/<tid>/stat, named by its comm: see rig.bench.threadnames). `usage(t0, t1)` is
the CPU used between the first sample at or after t0 and the last one at or before t1, as a
fraction of one core, per process and per thread name (threads of one name summed, e.g.
torch's pool). A process or thread born inside the window counts from zero; one that ends
inside it counts up to its last sample (at most one interval short).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
PROC = Path("/proc")


def stat_of(path: Path) -> tuple[str, int, int] | None:
    """(comm, ppid, utime + stime in ticks) of a /proc stat file; None once it is gone."""
    try:
        text = path.read_text()
    except OSError:
        return None
    head, _, tail = text.rpartition(")")
    fields = tail.split()
    try:
        # fields after the comm: state (3), ppid (4), ... utime (14), stime (15)
        return head.split("(", 1)[1], int(fields[1]), int(fields[11]) + int(fields[12])
    except (IndexError, ValueError):
        return None


def role_of(pid: int) -> str:
    """`rig <command>` of a Python process started as `python -m rig.cli <command>`, the mock
    rig's render process by its module, else its executable's name."""
    try:
        argv = (PROC / str(pid) / "cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    args = [a.decode(errors="replace") for a in argv if a]
    if "rig.cli" in args:
        i = args.index("rig.cli")
        if i + 1 < len(args):
            return f"rig {args[i + 1]}"
    if "mocks.oct.render_worker" in args:
        return "rig mock: oct render"  # the OCT mock's render process (mocks.oct.render_process)
    return Path(args[0]).name if args else "?"


def descendants(root: int) -> list[int]:
    """root and every process below it (one scan of /proc)."""
    parent: dict[int, int] = {}
    for entry in PROC.iterdir():
        if entry.name.isdigit():
            st = stat_of(entry / "stat")
            if st is not None:
                parent[int(entry.name)] = st[1]
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        if pid in parent or pid == root:
            out.append(pid)
            todo += [c for c, p in parent.items() if p == pid]
    return out


class CpuSampler:
    """Samples a process tree's CPU in a background thread (see the module docstring)."""

    def __init__(self, root_pid: int, roles: dict[int, str] | None = None, interval_s=0.5):
        self.root = int(root_pid)
        self.roles = dict(roles or {})
        self.interval_s = float(interval_s)
        self.samples: list[tuple[float, dict]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-cpu", daemon=True)

    def start(self) -> CpuSampler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def sample(self) -> None:
        t = time.monotonic()
        snap: dict[int, dict] = {}
        for pid in descendants(self.root):
            st = stat_of(PROC / str(pid) / "stat")
            if st is None:
                continue
            if pid not in self.roles:
                self.roles[pid] = role_of(pid)
            threads = {}
            try:
                tids = [int(p.name) for p in (PROC / str(pid) / "task").iterdir()]
            except OSError:
                tids = []
            for tid in tids:
                ts = stat_of(PROC / str(pid) / "task" / str(tid) / "stat")
                if ts is not None:
                    threads[tid] = (ts[0], ts[2])
            snap[pid] = {"ticks": st[2], "threads": threads}
        self.samples.append((t, snap))

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval_s)

    def usage(self, t0: float, t1: float) -> dict:
        """{role: {"cpu": cores, "threads": {name: cores}}, "_span_s": s} over [t0, t1]."""
        inside = [s for s in self.samples if t0 <= s[0] <= t1]
        if len(inside) < 2:
            return {"_span_s": 0.0}
        a, span = inside[0][1], inside[-1][0] - inside[0][0]
        out: dict = {"_span_s": span}
        last: dict[int, dict] = {}  # each process as last seen: one that ended still counts
        for _, snap in inside:
            for pid, p in snap.items():
                merged = last.setdefault(pid, {"ticks": 0, "threads": {}})
                merged["ticks"] = p["ticks"]
                merged["threads"].update(p["threads"])
        for pid, pb in last.items():
            pa = a.get(pid, {"ticks": 0, "threads": {}})
            role = self.roles.get(pid, str(pid))
            names: dict[str, float] = {}
            for tid, (name, ticks) in pb["threads"].items():
                base = pa["threads"].get(tid, (name, 0))[1]
                label = "main" if tid == pid else name
                names[label] = names.get(label, 0.0) + (ticks - base) / CLK_TCK / span
            entry = out.setdefault(role, {"cpu": 0.0, "threads": {}})
            entry["cpu"] += (pb["ticks"] - pa["ticks"]) / CLK_TCK / span
            for k, v in names.items():
                entry["threads"][k] = entry["threads"].get(k, 0.0) + v
        return out
