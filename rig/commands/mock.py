"""`rig mock`: serve every device of the simulated world at once (mocks.rig.MockRig).

Prints exactly one JSON line on stdout once every server listens (the real ports when 0 was
asked), then runs until SIGINT or SIGTERM and exits 0 after closing every socket. Everything
else goes to stderr, so a parent can read the ready line and nothing but it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from mocks.rig import DEFAULT_PORTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    p = parser
    add_config_option(p, "rig TOML ([mock], [tool], [ftsensor], [oct])")
    p.add_argument("--host", help="address every server binds (default: [mock] host)")
    p.add_argument("--hexapod-port", type=int, default=DEFAULT_PORTS["hexapod"], metavar="P")
    p.add_argument("--no-serial", action="store_true", help="no RS-232 pseudo-terminal")
    p.add_argument("--netft-udp-port", type=int, default=DEFAULT_PORTS["netft_udp"], metavar="P")
    p.add_argument("--netft-tcp-port", type=int, default=DEFAULT_PORTS["netft_tcp"], metavar="P")
    p.add_argument(
        "--netft-http-port", type=int, default=DEFAULT_PORTS["netft_http"], metavar="P",
        help="0 = ephemeral (the box's own is 80, which needs root)",
    )  # fmt: skip
    p.add_argument("--can-interface", help="python-can interface for the CAN responder")
    p.add_argument("--can-channel", help="python-can channel (with --can-interface)")
    p.add_argument("--oct-port", type=int, default=DEFAULT_PORTS["oct"], metavar="P")
    p.add_argument("--truth", type=Path, help="write the truth file here")
    p.add_argument(
        "--exit-on-stdin-eof",
        action="store_true",
        help="shut down when stdin closes (a parent process that died)",
    )
    p.add_argument(
        "--control-stdin",
        action="store_true",
        help="faults and questions as JSON lines on stdin, answers on stdout "
        "(rig.commands.mock_control); shuts down when stdin closes",
    )


def _check_port(name: str, port: int) -> None:
    from rig.cli import UsageError

    if not 0 <= port <= 65535:
        raise UsageError(f"{name} = {port}: must be 0..65535 (0 = ephemeral)")


def run(args: argparse.Namespace) -> int:
    from mocks.rig import SECTIONS, MockRig
    from rig.cli import UsageError
    from rig.commands.checks import writable_file
    from rig.config import check_value, load

    ports = {
        "hexapod": args.hexapod_port,
        "netft_udp": args.netft_udp_port,
        "netft_tcp": args.netft_tcp_port,
        "netft_http": args.netft_http_port,
        "oct": args.oct_port,
    }
    for name, port in ports.items():
        _check_port(f"--{name.replace('_', '-')}-port", port)
    if bool(args.can_interface) != bool(args.can_channel):
        raise UsageError("--can-interface and --can-channel go together")
    if args.host is not None:
        check_value("mock.host", args.host, "--host")
    cfg = load(args.config)
    host = cfg.mock.host if args.host is None else args.host
    if args.truth is not None:
        writable_file(args.truth, "--truth")
    can = (args.can_interface, args.can_channel) if args.can_channel else None
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    sections = {name: cfg[name].to_dict() for name in SECTIONS}  # plain values: mocks never see rig
    rig = MockRig(sections, args.truth, host=host, ports=ports, serial=not args.no_serial,
                  can=can)  # fmt: skip
    try:
        try:
            ready = rig.start()
        except OSError as e:
            print(f"rig mock: cannot start: {e}", file=sys.stderr)
            return 1
        sys.stdout.write(json.dumps(ready) + "\n")
        sys.stdout.flush()
        if args.control_stdin:
            threading.Thread(target=_control, args=(rig, stop), daemon=True).start()
        elif args.exit_on_stdin_eof:
            threading.Thread(target=_watch_stdin, args=(stop,), daemon=True).start()
        while not stop.wait(0.2):
            pass
    finally:
        rig.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def _control(rig, stop: threading.Event) -> None:
    from rig.commands.mock_control import serve

    try:
        serve(rig, sys.stdin, sys.stdout, threading.Lock())
    except (OSError, ValueError):
        pass
    stop.set()


def _watch_stdin(stop: threading.Event) -> None:
    try:
        while sys.stdin.buffer.read(4096):
            pass
    except (OSError, ValueError):
        pass
    stop.set()
