"""`rig`: one entry point; each subcommand lives in its own module and is imported only when used.

Importing lazily keeps `rig mock` or `rig session` from paying for torch when they do not need it.

Errors and exit status
----------------------
A command refuses bad input with one line on stderr, `rig <command>: <message>`, and an exit
status from EXIT_CODES (also in `rig -h` and README's Commands section):

    0 success, 1 runtime failure, 2 usage or configuration error, 3 bad file or path,
    4 device or connection error, 130 interrupted (Ctrl-C)

The protocol is duck-typed, so drivers/, recorder/ and inference/ need not import rig: any
exception raised out of a command's run() that has an integer attribute `exit_code` is a
user-facing error. main() prints `str(e)` on one line (line breaks folded; a ConfigError prints
one line per refused key) and returns `exit_code`; the message must name the file, key or device
at fault. Declare it on the class:

    class ExperimentFileError(ValueError):   # recorder.reader
        exit_code = 3                         # bad file or path

    class HexapodError(RuntimeError):         # drivers.hexapod
        exit_code = 4                         # device or connection error

Besides that protocol, main() maps a declared set of standard and project errors:

- rig.config.ConfigError (exit_code = 2, by the protocol);
- FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, FileExistsError:
  3, printed as `<filename>: <reason>`;
- ConnectionRefusedError, ConnectionResetError, ConnectionAbortedError: 4;
- rig.devices.DeviceLost: 4; any other rig.devices.SessionError: 1;
- KeyboardInterrupt: 130 (a rig.signal_stop.SessionSignal: 128 + the signal's number).

Anything else is a bug, not an input error: it propagates with its traceback (exit status 1).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "mock": ("rig.commands.mock", "run the mock rig (every device of the simulated world)"),
    "session": ("rig.commands.session", "run an acquisition session"),
    "inspect": ("rig.commands.inspect", "summarise an experiment file"),
    "plot": ("rig.commands.plot", "plot an experiment file"),
    "recover": ("rig.commands.recover", "finish a file left open by a killed session"),
    "train": ("rig.commands.train", "train a force-estimation model"),
    "evaluate": ("rig.commands.evaluate", "evaluate a checkpoint on experiments"),
    "serve": ("rig.commands.serve", "live force estimation from the volume stream"),
    "display": ("rig.commands.display", "live force display (web page or terminal)"),
    "bench": ("rig.bench", "run benchmarks and write docs/benchmarks.md"),
    "lsl": ("rig.commands.lsl", "the bus as Lab Streaming Layer outlets (for LabRecorder)"),
    "config": ("rig.commands.config", "show the merged config, its JSON Schema, the default"),
    "calibrate": ("rig.commands.calibrate", "calibrate the tool, the surface or the OCT latency"),
    "export": ("rig.commands.export", "export a checkpoint as ONNX or TorchScript"),
    "study": ("rig.commands.study", "compare models across folds and seeds (the paper's table)"),
    "doctor": ("rig.commands.doctor", "check each configured device without moving anything"),
    "jog": ("rig.commands.jog", "move the hexapod by hand in small steps (a terminal UI)"),
    "oct-adapter": ("rig.commands.oct_adapter", "serve the OCT stream from your acquisition code"),
}

OK, FAILURE, USAGE, BAD_FILE, DEVICE, INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES: dict[int, str] = {
    OK: "success (a session stopped by its safety path included)",
    FAILURE: "runtime failure: a session aborted by a device fault, or a bug (with its traceback)",
    USAGE: "usage or configuration error: a bad option or config value; nothing connected",
    BAD_FILE: "bad file or path: missing, a folder, not an experiment file or checkpoint, "
    "an output that cannot be written",
    DEVICE: "device or connection error: a device or service that does not answer",
    INTERRUPTED: "interrupted (Ctrl-C)",
}

FILE_ERRORS = (
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
    FileExistsError,
)
CONNECTION_ERRORS = (ConnectionRefusedError, ConnectionResetError, ConnectionAbortedError)


class UsageError(Exception):
    """A command's options that do not go together (or out of range): exit status 2."""

    exit_code = USAGE


def _exit_table() -> str:
    return "\n".join(f"  {code:>3}  {meaning}" for code, meaning in EXIT_CODES.items())


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {n.ljust(width)}  {h}" for n, (_, h) in COMMANDS.items())
    return (
        f"usage: rig <command> [options]\n\ncommands:\n{rows}\n\n"
        f"`rig <command> -h` for its options.\n\nexit status:\n{_exit_table()}"
    )


def exit_code_of(e: BaseException) -> int | None:
    """The exit status of a user-facing error, None for anything else (a bug: let it raise)."""
    code = getattr(e, "exit_code", None)
    if isinstance(code, int) and not isinstance(code, bool):
        return code
    if isinstance(e, FILE_ERRORS):
        return BAD_FILE
    if isinstance(e, CONNECTION_ERRORS):
        return DEVICE
    devices = sys.modules.get("rig.devices")  # loaded if and only if it can have raised
    if devices is not None and isinstance(e, devices.SessionError):
        return DEVICE if isinstance(e, devices.DeviceLost) else FAILURE
    return None


def _one_line(text: str) -> str:
    return re.sub(r"\s*\n\s*", " ", text.strip())


def error_lines(e: BaseException) -> list[str]:
    """What the operator reads: one line (one per error of a ConfigError)."""
    config = sys.modules.get("rig.config")
    if config is not None and isinstance(e, config.ConfigError):
        return str(e).splitlines()
    if isinstance(e, OSError) and getattr(e, "exit_code", None) is None and e.strerror:
        where = f"{e.filename}: " if e.filename is not None else ""
        to = f" -> {e.filename2}" if e.filename2 is not None else ""
        return [_one_line(f"{where}{e.strerror}{to}")]
    return [_one_line(str(e)) or type(e).__name__]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return OK if argv else USAGE
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"rig: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return USAGE
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(
        prog=f"rig {name}",
        description=COMMANDS[name][1],
        epilog=f"exit status:\n{_exit_table()}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt as e:  # Ctrl-C, or rig.signal_stop.SessionSignal (128 + its number)
        print(f"rig {name}: interrupted ({e or 'SIGINT'})", file=sys.stderr)
        return int(getattr(e, "exit_status", INTERRUPTED))
    except Exception as e:  # only the declared user-facing errors; anything else re-raises
        code = exit_code_of(e)
        if code is None:
            raise
        for line in error_lines(e):
            print(f"rig {name}: {line}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
