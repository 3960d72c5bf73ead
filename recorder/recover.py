"""Finish an experiment file whose writer did not: `rig recover FILE`, and the writer's last step
after a write error.

A writer killed outright (kill -9, a crash, a power cut) leaves its file flagged open for writing
in the superblock: HDF5 then refuses a plain open ("file is already open for write (use
h5clear)"), and its status stays "recording". `recover` clears that flag as `h5clear -s` does,
cuts each stream to the rows that are really there (its shortest column, every chunk inside the
file), and writes the status "interrupted: last intact volume k at t=... s"; nothing else of the
file changes, and a record of what was done goes to the root attribute `recovered`.

    recover(path, *, force=False) -> dict
        RecoverError (one line naming the file) for a file that is not ours, cut short, or still
        written by a live process (found in /proc; without /proc, changed in the last seconds:
        force=True goes on anyway)
    finalize(path, status, rows=None, counters=None, extra=None, event=None) -> dict
        flag cleared, datasets cut to `rows` (never lengthened), an event appended (the write
        error), status and counters written, the writer's reserve and status sidecar removed

    python -m recorder.recover finalize FILE   (request on stdin: {"status", "rows", "counters"});
    the writer runs this in a child after a write error, so a library crash cannot take the
    session with it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from recorder import h5file
from recorder.diskspace import read_sidecar
from recorder.reader import describe_intact
from recorder.writer import STREAMS, reserve_path, sidecar_path


class RecoverError(ValueError):
    """The file is not recovered; the message names it and says why."""

    exit_code = 3  # rig.cli: a bad file or path

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: {problem}")


def finalize(
    path: str | os.PathLike,
    status: str,
    rows: dict[str, int] | None = None,
    counters: dict | None = None,
    extra: dict[str, str] | None = None,
    event: tuple[int, str, str] | list | None = None,
) -> dict:
    import h5py
    import numpy as np

    from recorder.writer import EVENT_DTYPE

    path = Path(path)
    sb = h5file.read_superblock(path)
    if sb.truncated and not sb.open_for_write:
        raise RecoverError(path, f"truncated at byte {sb.file_size} of {sb.end}: not finalized")
    if sb.truncated:  # space its writer allocated but never wrote (a failed write): as holes
        try:
            os.truncate(path, sb.end)
        except OSError as e:
            raise RecoverError(
                path, f"cannot extend it to its end address {sb.end} ({e.strerror or e})"
            ) from None
    cleared = sb.open_for_write or sb.eof < sb.file_size
    if cleared:
        h5file.clear_open_flags(path)
    cut: dict[str, tuple[int, int]] = {}
    with h5py.File(path, "r+", libver="latest") as f:
        for name, n in (rows or {}).items():
            if name in f and f[name].shape[0] > int(n):
                cut[name] = (int(f[name].shape[0]), int(n))
                f[name].resize(int(n), axis=0)
        if event is not None and "events" in f:  # why the file ends where it does
            ev = f["events"]
            n = ev.shape[0]
            ev.resize(n + 1, axis=0)
            t, kind, detail = event
            ev[n] = np.array((int(t), str(kind).encode()[:32], str(detail).encode()[:480]),
                             dtype=EVENT_DTYPE)  # fmt: skip
        f.attrs["status"] = status
        if counters is not None:
            f.attrs["counters"] = json.dumps(counters, sort_keys=True)
        for k, v in (extra or {}).items():
            f.attrs[k] = v
    with h5py.File(path, "r") as f:  # what plain h5py (HDFView, MATLAB) will see
        kept = {name: int(f[name].shape[0]) for name in (rows or {}) if name in f}
    for p in (reserve_path(path), sidecar_path(path)):
        with contextlib.suppress(OSError):
            p.unlink()
    return {"status": status, "flag_cleared": cleared, "cut": cut, "rows": kept}


def recover(path: str | os.PathLike, *, force: bool = False) -> dict:
    """Decide first, then finish a working copy, check it, and only then put it in the file's
    place, the original kept beside it (`<name>.orig`): a file it refuses is never changed."""
    path = Path(path)
    plan = _plan(path, force)
    if plan.get("changed") is False:
        return plan
    work, kept = _working_copy(path, plan["side"] is not None)
    try:
        done = finalize(work, plan["status"], plan["rows"], plan["counters"],
                        {"recovered": json.dumps(plan["record"])}, plan["event"])  # fmt: skip
        if work != path:
            _check_recovered(work, plan["status"])
            _swap_in(work, path, kept)
    except Exception as e:
        if work != path:
            with contextlib.suppress(OSError):
                work.unlink()
        problem = e.problem if isinstance(e, RecoverError) else f"{type(e).__name__}: {e}"
        left = ("the file is unchanged" if work != path else "it was being finished in place "
                "(no room for a copy beside it), and may be partly changed")  # fmt: skip
        raise RecoverError(
            path, f"cannot be recovered ({str(problem).splitlines()[0][:300]}); {left}"
        ) from None
    for p in (reserve_path(path), sidecar_path(path)):  # the writer's, beside the original
        with contextlib.suppress(OSError):
            p.unlink()
    last, flagged = plan["record"]["last_intact"], plan["record"]["flag_was_set"]
    done.update(changed=True, last_intact=last, original=str(kept) if kept else None, message=(
        f"recovered: {'open-for-write flag cleared, ' if flagged else ''}status "
        f"{plan['status']!r}; kept {describe_intact(last)}"
        + (f"; cut {', '.join(f'/{n} {a}->{b}' for n, (a, b) in done['cut'].items())} rows to "
           "whole samples" if done["cut"] else "")
        + (f"; the file as it was is kept as {kept.name}" if kept else "")
    ))  # fmt: skip
    return done


def _plan(path: Path, force: bool) -> dict:
    """What recovery will do (status, rows, counters), or a RecoverError, before any write."""
    from recorder.reader import ExperimentFileError, open_experiment

    try:
        exp = open_experiment(path)
    except ExperimentFileError as e:
        if e.kind == "truncated":
            raise RecoverError(path, f"{e.problem}. {CUT_SHORT}") from None
        raise RecoverError(path, f"{e.problem}: not recovered (rig recover repairs experiment "
                                 "files only)") from None  # fmt: skip
    with exp:
        if exp.mode == "live" and not (force and not exp.writer_pids):
            _refuse_live(path, exp)
        side = read_sidecar(path)
        sb = exp.superblock
        flagged = bool(sb and sb.open_for_write)
        if not flagged and exp.status != "recording" and side is None:
            return {"changed": False, "status": exp.status,
                    "message": f"nothing to recover: closed with status {exp.status!r}"}  # fmt: skip
        if sb is not None and sb.truncated and side is None:
            # a killed writer leaves its file whole (its end address is its size); only a
            # writer that recorded a failed write (the sidecar) leaves space allocated, unwritten
            raise RecoverError(path, f"truncated at byte {sb.file_size} of {sb.end}, and no "
                                     f"write error of its writer is on record. {CUT_SHORT}")  # fmt: skip
        last = exp.last_intact()
        lengths = dict(exp._len)
        before = exp.status
        counters = exp.counters
    rows = {name: lengths[stream] for stream, names in STREAMS.items() for name in names}
    if side is not None:
        status = side["status"]
        for name, n in (side.get("rows") or {}).items():
            if name in rows:
                rows[name] = min(rows[name], int(n))
        counters = side.get("counters") or counters
    elif last.get("volumes"):
        status = f"interrupted: last intact volume {last['volume']} at t={last['volume_t_s']:.3f} s"
    elif last.get("wrench"):
        status = f"interrupted: no volume; last wrench record at t={last['wrench_t_s']:.3f} s"
    else:
        status = "interrupted: nothing recorded"
    record = {
        "utc": _dt.datetime.now(_dt.UTC).isoformat(),
        "by": "rig recover",
        "previous_status": before,
        "flag_was_set": flagged,
        "last_intact": last,
    }
    event = side.get("event") if side is not None else None
    return {"status": status, "rows": rows, "counters": counters, "record": record,
            "event": event, "side": side}  # fmt: skip


CUT_SHORT = (
    "rig recover finishes a file whose writer died, not one cut short (copy the whole file "
    "again, or read its intact part with recorder.open_experiment(path, allow_truncated=True))"
)
COPY_MARGIN_BYTES = 1 << 20


def _refuse_live(path: Path, exp: Any) -> None:
    from recorder.reader import LIVE_MTIME_S

    if exp.writer_pids:
        who = ", ".join(f"{pid} ({_cmdline(pid)})" for pid in exp.writer_pids)
        raise RecoverError(path, f"still being written by process {who}: not recovered")
    raise RecoverError(
        path,
        f"flagged open for writing and changed in the last {LIVE_MTIME_S:g} s, and this machine "
        "cannot tell which process writes it (no /proc): not recovered; --force if its "
        "writer is gone",
    )


def _working_copy(path: Path, has_sidecar: bool) -> tuple[Path, Path | None]:
    """(the file to finish, where the original will be kept). A copy beside the file when its
    folder has room; without room, the file itself only when its writer left the sidecar of a
    failed write (a full disk: the writer's own finishing step, which needs no copy)."""
    from recorder.diskspace import free_bytes

    sb = h5file.read_superblock(path)
    need = max(sb.end, sb.file_size) + COPY_MARGIN_BYTES
    free = free_bytes(path.parent)
    if free < need:
        if has_sidecar:
            return path, None
        raise RecoverError(
            path,
            f"no room for a working copy: {free} bytes free in {path.parent}, {need} needed "
            "(rig recover never changes the file itself before it knows the result is good); "
            "free some space, or copy the file to a disk with room and recover it there",
        )
    work = path.with_name(path.name + ".recovering")
    shutil.copyfile(path, work)
    return work, path.with_name(path.name + ".orig")


def _check_recovered(work: Path, status: str) -> None:
    """The finished copy opens as a closed experiment file with that status, every row found."""
    from recorder.reader import open_experiment

    with open_experiment(work) as e:
        if e.mode != "closed" or e.status != status:
            raise RecoverError(work, f"the finished copy reads {e.mode!r}, status {e.status!r}")
        e.verify()


def _swap_in(work: Path, path: Path, kept: Path) -> None:
    """The original to `kept`, the finished copy to its name (each an atomic rename)."""
    os.replace(path, kept)
    try:
        os.replace(work, path)
    except OSError:
        os.replace(kept, path)
        raise


def _cmdline(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "?"
    return " ".join(x.decode(errors="replace") for x in raw.split(b"\0") if x)[:120] or "?"


def _main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] != "finalize":
        print("usage: python -m recorder.recover finalize FILE  (JSON request on stdin)",
              file=sys.stderr)  # fmt: skip
        return 2
    req: dict[str, Any] = json.loads(sys.stdin.read() or "{}")
    out = finalize(
        argv[1], req["status"], req.get("rows"), req.get("counters"), event=req.get("event")
    )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
