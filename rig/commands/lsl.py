"""`rig lsl`: the session's bus and the estimates as Lab Streaming Layer outlets (docs/lsl.md).

Prints one JSON ready line on stdout naming the streams (`{"ready": "lsl", "streams": [...],
"bus": ..., "estimates": ..., "session_id": ...}`: what rig.children.Child waits for), runs until
SIGINT/SIGTERM (exit 0), then one line on stderr with what it forwarded and dropped per stream. Needs the 'lsl' extra (pylsl): without it, exit 2.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    add_config_option(parser)
    parser.add_argument("--bus", help="the session's bus (default: [bus] endpoint)")
    parser.add_argument(
        "--estimates", help="the estimator's endpoint (default: [bus] estimate_endpoint)"
    )
    parser.add_argument(
        "--session-id",
        default="",
        help="the session's id (rig session --session-id), written into every stream's "
        "description and source_id",
    )
    parser.add_argument(
        "--device",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="device metadata for the descriptions, repeatable: e.g. hexapod.idn='PI, C-887.52, "
        "118012345, 2.5.1.46' (an idn also gives manufacturer, model, serial, firmware), "
        "ftsensor.serial=FT12345; SECTION is hexapod, ftsensor, oct or estimator",
    )
    parser.add_argument(
        "--wait-bus",
        type=float,
        metavar="S",
        help="print the ready line only once the bus publisher reaches the bridge (its probes "
        "seen, as rig session --lsl sends them); refused (exit 4) after S seconds",
    )
    parser.add_argument(
        "--wait-inlet",
        type=float,
        metavar="S",
        help="hold the ready line until an LSL inlet (LabRecorder) consumes octforce-events, "
        "at most S seconds (then it goes on, saying so on stderr)",
    )
    parser.add_argument("--no-volumes", action="store_true", help="no octforce-depthmap stream")
    parser.add_argument("--no-estimates", action="store_true", help="no octforce-estimate stream")


class LslBusError(RuntimeError):
    """The session's bus publisher never reached the bridge (--wait-bus): exit 4."""

    exit_code = 4


def run(args: argparse.Namespace) -> int:
    from rig.config import check_value, load
    from rig.lsl import Bridge, check_session_id, import_pylsl, parse_devices

    import_pylsl()  # the missing extra is refused before anything else
    cfg = load(args.config)
    for flag, key, value in (
        ("--bus", "bus.endpoint", args.bus),
        ("--estimates", "bus.estimate_endpoint", args.estimates),
    ):
        if value is not None:
            check_value(key, value, flag)
    if args.session_id:
        check_session_id(args.session_id)
    bridge = Bridge(
        cfg,
        bus_endpoint=args.bus,
        estimate_endpoint=args.estimates,
        session_id=args.session_id,
        devices=parse_devices(args.device),
        volumes=not args.no_volumes,
        estimates=not args.no_estimates,
    )
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        bridge.start()
        if args.wait_bus is not None and not bridge.wait_bus(args.wait_bus):
            raise LslBusError(
                f"no message from the bus publisher {bridge.bus_endpoint} within "
                f"{args.wait_bus:g} s (--wait-bus)"
            )
        if args.wait_inlet is not None and not bridge.wait_consumers(args.wait_inlet):
            print(
                f"rig lsl: no LSL inlet on octforce-events within {args.wait_inlet:g} s "
                "(--wait-inlet): going on",
                file=sys.stderr,
                flush=True,
            )
        ready = {
            "ready": "lsl",
            "streams": [s.name for s in bridge.specs.values()],
            "bus": bridge.bus_endpoint,
            "estimates": bridge.estimate_endpoint if "estimate" in bridge.specs else None,
            "session_id": bridge.session_id,
        }
        print(json.dumps(ready), flush=True)
        while not stop.wait(0.2):
            if bridge.error is not None:
                raise bridge.error
    finally:
        bridge.stop()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"rig lsl: {bridge.summary()}", file=sys.stderr, flush=True)
    return 0
