"""`rig session`: an acquisition session (connect, reference, tare, find contact, N experiments).

Exit status: 0 when every experiment completed or was stopped by the safety path as designed
(the stop is the feature working), 1 when a device failed and the session aborted, 2 for a
configuration refused before any motion, 3 for an output folder (or truth file) that cannot be
written or a missing --estimate checkpoint, 130 when the operator pressed Ctrl-C. The 2 and 3
refusals come before anything connects, binds or is written (one line on stderr, see rig/cli.py).
"""

from __future__ import annotations

import argparse
import errno
import os
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="rig TOML (merged over the default)")
    parser.add_argument(
        "--mock",
        action="store_true",
        help="start the whole mock rig in a child process on ephemeral ports and use it",
    )
    parser.add_argument("--experiments", type=int, default=1, metavar="N")
    parser.add_argument("--trajectory", choices=("sine", "spline"), default="sine")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="per experiment")
    parser.add_argument(
        "--force-limit", type=float, metavar="N", help="measured tip force limit (safety)"
    )
    parser.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR")
    parser.add_argument("--seed", type=int, default=None, help="experiment parameter draws")
    parser.add_argument("--truth", type=Path, help="with --mock: the mock rig's truth file")
    parser.add_argument("--plot", action="store_true", help="plot the first experiment")
    parser.add_argument("--display", action="store_true", help="serve the live display")
    parser.add_argument(
        "--session-id", help="folder name under DIR (default: UTC time of the start)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--estimate",
        type=Path,
        metavar="CKPT",
        help="run the live estimator (rig serve) on this checkpoint beside the session: "
        "estimates recorded in /estimate, limits [safety] estimate_limit_n, predict_limit_n",
    )
    parser.add_argument(
        "--estimate-device", default="cpu", help="torch device of the estimator (cpu, cuda)"
    )
    parser.add_argument(
        "--no-sensor",
        action="store_true",
        help="no force sensor (session.force_sensor = false): needs --estimate and "
        "[safety] estimate_stop = true",
    )


def writable_folder(path: Path, flag: str) -> None:
    """Refuses (OSError naming the path) a folder that cannot be created or written; creates none."""
    probe = Path(path)
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"not a directory ({flag} {path})", str(probe))
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, f"cannot write here ({flag} {path})", str(probe))


def writable_file(path: Path, flag: str) -> None:
    """Refuses (OSError naming the path) a file that is a folder or whose folder cannot be made."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"is a directory ({flag} names a file)", str(p))
    writable_folder(p.parent, flag)


def run(args: argparse.Namespace) -> int:
    from rig.cli import UsageError
    from rig.session import SessionOptions, load_config, run_session

    if args.truth is not None and not args.mock:
        raise UsageError("--truth needs --mock (a real rig has no truth file)")
    opts = SessionOptions(
        config_path=args.config,
        mock=args.mock,
        experiments=args.experiments,
        trajectory=args.trajectory,
        duration_s=args.duration,
        force_limit_n=args.force_limit,
        out=args.out,
        seed=args.seed,
        truth=args.truth,
        plot=args.plot,
        display=args.display,
        session_id=args.session_id,
        quiet=args.quiet,
        estimate=args.estimate,
        estimate_device=args.estimate_device,
        no_sensor=args.no_sensor,
    )
    # refused here, before anything connects, binds or is written: one line on stderr
    if args.estimate is not None and not args.estimate.is_file():
        raise FileNotFoundError(
            errno.ENOENT, "no such checkpoint file (--estimate)", str(args.estimate)
        )
    load_config(opts)
    writable_folder(args.out, "--out")
    if args.truth is not None:
        writable_file(args.truth, "--truth")
    return run_session(opts)
