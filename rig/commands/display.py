"""`rig display`: the live force display as a local web page, or in the terminal with --tui."""

from __future__ import annotations

import argparse
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    parser.add_argument("--bus", help="the session's bus (default: [bus] endpoint)")
    parser.add_argument(
        "--estimates", help="the estimator's endpoint (default: [bus] estimate_endpoint)"
    )
    parser.add_argument("--no-estimates", action="store_true", help="do not subscribe to estimates")
    parser.add_argument("--host", help="HTTP address (default: [display] host, loopback)")
    parser.add_argument("--port", type=int, help="HTTP port (default: [display] port)")
    parser.add_argument("--tui", action="store_true", help="show it in this terminal instead")
    parser.add_argument("--force-limit", type=float, help="measured-force limit line (N)")
    parser.add_argument("--estimate-limit", type=float, help="estimate limit line (N)")
    parser.add_argument("--predict-limit", type=float, help="prediction limit line (N)")
    parser.add_argument("--window", type=float, help="seconds shown (default: [display] window_s)")
    parser.add_argument(
        "--volumes", action="store_true", help="also read volume headers for the health panel"
    )
    parser.add_argument(
        "--control",
        metavar="LINK",
        help="the session's control link (its `control:` line): the page's STOP button stops it",
    )
    add_config_option(parser)


def control_fragment(link: str) -> str:
    """The page URL's fragment for a session's control link http://127.0.0.1:PORT/#token=T."""
    from urllib.parse import parse_qs, urlsplit

    from rig.cli import UsageError

    try:
        u = urlsplit(link)
        port = u.port
    except ValueError:
        port = None
    token = parse_qs(u.fragment).get("token", [""])[0] if port else ""
    if u.scheme != "http" or u.hostname != "127.0.0.1" or not port or not token:
        raise UsageError(
            f"--control {link[:80]!r}: must be the session's control link, "
            "http://127.0.0.1:PORT/#token=TOKEN"
        )
    return f"control={port}&token={token}"


def run(args: argparse.Namespace) -> int:
    from rig.config import check_value, load

    cfg = load(args.config)
    fragment = None if args.control is None else control_fragment(args.control)
    # flags are checked by the rule of the key they replace, before anything connects or binds
    for flag, key, value in (
        ("--bus", "bus.endpoint", args.bus),
        ("--estimates", "bus.estimate_endpoint", args.estimates),
        ("--host", "display.host", args.host),
        ("--port", "display.port", args.port),
        ("--window", "display.window_s", args.window),
    ):
        if value is not None:
            check_value(key, value, flag)
    bus = args.bus or cfg.bus.endpoint
    estimates = None if args.no_estimates else (args.estimates or cfg.bus.estimate_endpoint)
    window = args.window or cfg.display.window_s
    # Limit lines start from the flags (else the config's [safety]); a "limits" event replaces them.
    limits = {
        "force_limit_n": args.force_limit or cfg.safety.force_limit_n,
        "estimate_limit_n": args.estimate_limit or cfg.safety.estimate_limit_n,
        "predict_limit_n": args.predict_limit or cfg.safety.predict_limit_n,
    }
    if args.tui:
        from rig.display_tui import run_tui

        run_tui(
            bus,
            estimates,
            limits,
            window_s=window,
            refresh_hz=max(1.0, cfg.display.update_hz / 5),
            volumes=args.volumes,
            oct_rate_hz=cfg.oct.rate_hz,
        )
        return 0
    from rig.bus import BusError
    from rig.display import DisplayServer

    server = DisplayServer(
        bus=bus,
        estimates=estimates,
        host=args.host or cfg.display.host,
        port=cfg.display.port if args.port is None else args.port,
        force_limit=limits["force_limit_n"],
        estimate_limit=limits["estimate_limit_n"],
        predict_limit=limits["predict_limit_n"],
        window_s=window,
        update_hz=cfg.display.update_hz,
        volumes=args.volumes,
        oct_rate_hz=cfg.oct.rate_hz,
    )
    try:
        url = server.start()
    except (BusError, RuntimeError) as e:
        print(f"rig display: {e}", file=sys.stderr)
        return 2
    if fragment is not None:
        url = f"{url}#{fragment}"
    print(f"rig display: {url} (bus {bus}, estimates {estimates}); Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1)
    finally:
        server.close()
        print("rig display: closed", file=sys.stderr)
