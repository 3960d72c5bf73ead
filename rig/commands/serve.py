"""`rig serve`: live force estimation from the bus's volume stream (see rig.serve).

Once serving, it prints one JSON ready line on stdout (`{"ready": "serve", "model": ...,
"estimate_endpoint": ...}`: what `rig session --estimate` waits for); the status lines and the
final stats go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys


class EstimatorUnavailable(RuntimeError):
    """inference.runtime (or its StreamingEstimator) cannot be imported."""


def _endpoint(*forms: str):
    """An argparse type: a bus address of `forms` (rig.rules), refused at parse time with what is
    wrong with it (exit status 2) rather than by ZeroMQ after the checkpoint is loaded."""
    from rig.rules import address

    rule = address(*forms)

    def parse(text: str) -> str:
        problem = rule.problem(text)
        if problem:
            raise argparse.ArgumentTypeError(f"{text!r}: {problem}")
        return text

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    parser.add_argument("--checkpoint", required=True, help="trained model checkpoint (.pt)")
    parser.add_argument(
        "--bus-in", type=_endpoint("tcp", "ipc", "inproc"),
        help="where volumes are published (default: [bus] endpoint)",
    )  # fmt: skip
    parser.add_argument(
        "--bus-out", type=_endpoint("tcp-bind", "ipc", "inproc"),
        help="where estimates are published (default: [bus] estimate_endpoint)",
    )  # fmt: skip
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:0, ...")
    add_config_option(parser)
    parser.add_argument("--status-interval", type=float, help="seconds between status lines")
    parser.add_argument(
        "--earlier-path",
        action="store_true",
        help="the estimator as before issue #13 (model-form residual blocks, the stem output in "
        "the default layout, no frozen graph): for before/after benchmarks (rig bench session)",
    )


def torch_threads() -> int:
    """Pinned to some of the cores (rig.children.core_layout, a session's estimator): all of
    them, it has them to itself. Otherwise one core stays free: with torch on every core
    ZeroMQ's I/O thread starves and the service reads volumes that are hundreds of ms old
    (measured in `rig bench serve`)."""
    online = os.cpu_count() or 1
    mine = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else online
    return mine if mine < online else max(1, online - 1)


def load_estimator(checkpoint: str, device: str, earlier: bool = False):
    """The streaming estimator from `inference.runtime`, imported only here (it pulls in torch)."""
    try:
        from inference.runtime import StreamingEstimator
    except ImportError as e:
        raise EstimatorUnavailable(
            f"the streaming estimator is not available (inference.runtime.StreamingEstimator: {e})"
        ) from None
    threads = torch_threads() if device == "cpu" else None
    kw = {"blocks": False, "freeze": False} if earlier else {}
    return StreamingEstimator.from_checkpoint(checkpoint, device, threads=threads, **kw)


def run(args: argparse.Namespace) -> int:
    from rig.bus import BusError
    from rig.config import load
    from rig.serve import EstimateService

    cfg = load(args.config)
    try:
        # a missing file, or one that is not one of our checkpoints, raises
        # inference.checkpoint.CheckpointError (nothing in it runs): rig.cli prints it as one
        # line, exit status 3
        estimator = load_estimator(args.checkpoint, args.device, args.earlier_path)
    except EstimatorUnavailable as e:
        print(f"rig serve: {e}", file=sys.stderr)
        return 2
    bus_in = args.bus_in or cfg.bus.endpoint
    bus_out = args.bus_out or cfg.bus.estimate_endpoint
    interval = cfg.serve.status_interval_s if args.status_interval is None else args.status_interval
    try:
        service = EstimateService(
            estimator,
            bus_in,
            bus_out,
            status_interval_s=interval,
            rcvhwm=cfg.serve.rcvhwm,
            hwm=cfg.bus.hwm,
            volume_shape=tuple(cfg.oct.shape),  # any other volume is rejected and counted
        )
    except BusError as e:
        print(f"rig serve: {e}", file=sys.stderr)
        return 2
    print(
        f"rig serve: {estimator.model_name} (p={estimator.history}, f={estimator.horizon}) "
        f"on {args.device}: volumes from {bus_in}, estimates on {service.pub.endpoint}",
        file=sys.stderr,
        flush=True,
    )
    # the one line on stdout: what a parent process (rig session --estimate) waits for
    ready = {"ready": "serve", "model": estimator.model_name, "history": estimator.history,
             "horizon": estimator.horizon, "device": args.device, "bus_in": bus_in,
             "estimate_endpoint": service.pub.endpoint}  # fmt: skip
    interrupted = False
    try:  # from the ready line on, a Ctrl-C ends here: the stats are printed, exit 130
        print(json.dumps(ready), flush=True)
        service.run()
    except KeyboardInterrupt:  # Ctrl-C, or the session's SIGINT when it ends
        interrupted = True
    finally:
        stats = service.stats()
        with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C while it closes
            service.close()
        print(f"rig serve: {stats}", file=sys.stderr)
    if interrupted:
        print("rig serve: interrupted", file=sys.stderr)
        return 130
    return 0
