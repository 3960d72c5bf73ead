"""`rig recover FILE`: finish an experiment file left by a writer that died (kill -9, a crash).

Such a file is still flagged open for writing in its HDF5 superblock, so plain h5py, HDFView or
MATLAB refuse it ("file is already open for write"), and its status says `recording`. This
clears the flag as `h5clear -s` does, cuts each stream to its whole samples, and writes the
status `interrupted: last intact volume k at t=... s` (recorder.recover). It works on a copy
beside the file and puts it in place only once the copy reads back whole, keeping the file as it
was as `FILE.orig`. It refuses, changing nothing, a file that is not an experiment file, one cut
short (truncated), one a live process on this machine is still writing, and one whose folder
has no room for the copy. Exit status 0 when recovered (or nothing to do), 3 refused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an experiment file (exp-NNN.h5)")
    parser.add_argument(
        "--force",
        action="store_true",
        help="go on when this machine cannot tell whether a process still writes the file (no "
        "/proc) and it changed in the last seconds; a writer found in /proc still refuses",
    )
    parser.add_argument("--json", action="store_true", help="print what was done as JSON")


def run(args: argparse.Namespace) -> int:
    import sys

    from recorder.recover import RecoverError, recover

    try:
        done = recover(args.file, force=args.force)
    except RecoverError as e:
        print(f"rig recover: {e}", file=sys.stderr)
        return e.exit_code
    if args.json:
        print(json.dumps({"file": str(args.file), **done}, indent=2, default=str))
    else:
        print(f"{args.file}: {done['message']}")
    return 0
