"""One validated TOML configuration: the declared defaults merged with a user file.

Every key is declared once, in rig/settings.py (type, default, unit, rule, meaning); the rules
themselves are in rig/rules.py, and a few rules that tie keys together are _cross_checks below.
An unknown key is a typo; a value of another type than its default, or outside its rule, is
refused. Validation happens before anything connects or binds, and reports every error of a file
at once, each with the key, the value and the rule, so a bad file never reaches the rig:

    config error: rig.toml: hexapod.url = 'tcp://': must be tcp://HOST:PORT or ... (no host, no port)

Addresses are parsed completely (rig/rules.py), the way the drivers and the bus will read them.
The file itself is bounded before it is parsed: only a regular file (never a FIFO or a device,
which would block or never end) of at most MAX_CONFIG_BYTES, and nesting too deep to parse is a
ConfigError naming the file like any other.
A ConfigError carries `exit_code = 2`: `rig` prints it (one line per error) and exits 2 (see
rig/cli.py).

    load(path=None, overrides=None) -> Config     the default, the user files, then overrides
    add_config_option(parser)                     --config FILE, repeatable, merged in order
    cfg.hexapod.url == cfg["hexapod"]["url"]      typed sections that read as mappings too
    cfg.text, cfg.to_dict(), cfg.replace(hexapod={"url": ...})
"""

from __future__ import annotations

import copy
import math
import os
import stat
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import tomli_w

from rig import settings
from rig.rules import (  # noqa: F401  (re-exported: the rules as rig.config has always named them)
    BAUDS,
    DAY_NS,
    DEVICE_PORT,
    FORCE_LIMIT,
    FORMS,
    INT64,
    MAX_QUEUE_BYTES,
    MAX_VOLUME_BYTES,
    PORT,
    Rule,
    address,
    between,
    host,
    host_problem,
    length,
    non_empty,
    non_negative,
    one_of,
    pose_limits,
    positive,
    unit_vector,
)
from rig.settings import SECTIONS, SectionBase, Settings

Section = SectionBase  # one typed [section]; a read-only mapping too


class Problem(NamedTuple):
    """One broken rule: the key, the value it has and the rule it breaks."""

    key: str
    value: Any
    rule: str


class ConfigError(ValueError):
    """Configuration values that break rules; `errors` lists each (key, value, rule).

    `key`, `value` and `rule` are the first error's; `source` is the file the values came from
    (named on every line of the message); `exit_code` is rig.cli's for a refused configuration.
    """

    exit_code = 2

    def __init__(
        self,
        key: str,
        value: Any,
        rule: str,
        *,
        more: Sequence[Problem] = (),
        source: str | None = None,
    ):
        self.key, self.value, self.rule = key, value, rule
        self.errors: list[Problem] = [Problem(key, value, rule), *more]
        self.source = source
        self.origins: dict[str, str] = {}  # "section.key" -> the file that set it (merge_files)
        super().__init__(key, value, rule)

    @classmethod
    def of(cls, problems: Sequence[Problem], source: str | None = None) -> ConfigError:
        first, *more = problems
        return cls(*first, more=more, source=source)

    def __str__(self) -> str:
        return "\n".join(
            f"config error: {self._where(p.key)}{p.key} = {p.value!r}: {p.rule}"
            for p in self.errors
        )

    def _where(self, key: str) -> str:
        """The file that set `key` (several files were merged), else the source."""
        base = key.split("[", 1)[0]
        src = self.origins.get(base) or self.origins.get(base.split(".", 1)[0]) or self.source
        return f"{src}: " if src else ""


RULES: dict[str, Rule] = settings.rules()  # ranges and choices, from the declarations


def _size(n: float) -> str:
    return f"{n / (1 << 30):.3g} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.3g} MiB"


def _cross_checks(cfg: Mapping[str, Any], bad: set[str]) -> list[Problem]:
    """Rules that tie keys together; skipped where a key involved already broke its own rule."""
    out: list[Problem] = []

    def check(keys: Sequence[str], ok: bool, key: str, value: Any, rule: str) -> None:
        if not ok and not bad.intersection(keys):
            out.append(Problem(key, value, rule))

    hx = cfg["hexapod"]
    if not bad.intersection(("hexapod.workspace_min", "hexapod.workspace_max")):
        for i, (lo, hi) in enumerate(zip(hx["workspace_min"], hx["workspace_max"], strict=True)):
            check(
                (),
                lo < hi,
                f"hexapod.workspace_min[{i}]",
                lo,
                f"must be < hexapod.workspace_max[{i}] = {hi}",
            )
    s = cfg["session"]
    check(
        ("session.depth_min_mm", "session.depth_max_mm"),
        s["depth_min_mm"] <= s["depth_max_mm"],
        "session.depth_min_mm",
        s["depth_min_mm"],
        f"must be <= session.depth_max_mm = {s['depth_max_mm']}",
    )
    check(
        ("session.sine_freq_min_hz", "session.sine_freq_max_hz"),
        s["sine_freq_min_hz"] <= s["sine_freq_max_hz"],
        "session.sine_freq_min_hz",
        s["sine_freq_min_hz"],
        f"must be <= session.sine_freq_max_hz = {s['sine_freq_max_hz']}",
    )
    sf = cfg["safety"]
    check(
        ("session.contact_threshold_n", "safety.force_limit_n", "session.force_sensor"),
        not s["force_sensor"] or s["contact_threshold_n"] < sf["force_limit_n"],
        "session.contact_threshold_n",
        s["contact_threshold_n"],
        f"must be < safety.force_limit_n = {sf['force_limit_n']} (the contact search would "
        "trip the force limit)",
    )
    check(
        ("session.force_sensor", "safety.estimate_stop"),
        s["force_sensor"] or sf["estimate_stop"],
        "session.force_sensor",
        False,
        "a session without a force sensor is protected by estimates alone: it needs "
        "safety.estimate_stop = true (and an estimator, rig session --estimate ckpt.pt)",
    )
    oc = cfg["oct"]
    check(
        ("oct.reconnect_backoff_s", "oct.reconnect_max_s"),
        oc["reconnect_backoff_s"] <= oc["reconnect_max_s"],
        "oct.reconnect_backoff_s",
        oc["reconnect_backoff_s"],
        f"must be <= oct.reconnect_max_s = {oc['reconnect_max_s']}",
    )
    if "oct.shape" not in bad:
        volume = 2 * math.prod(oc["shape"])
        check(
            (),
            volume <= MAX_VOLUME_BYTES,
            "oct.shape",
            oc["shape"],
            f"a volume is {_size(volume)} (uint16): must be at most {_size(MAX_VOLUME_BYTES)}",
        )
        if volume <= MAX_VOLUME_BYTES:
            queue = volume * oc["queue_size"]
            check(
                ("oct.queue_size",),
                queue <= MAX_QUEUE_BYTES,
                "oct.queue_size",
                oc["queue_size"],
                f"{oc['queue_size']} volumes of {_size(volume)} are "
                f"{_size(queue)}: the queue must be at most {_size(MAX_QUEUE_BYTES)}",
            )
    return out


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        type(v), "a list" if isinstance(v, list) else "a table"
    )


def _same_type(default: Any, value: Any) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return type(default) is type(value)
    if isinstance(default, float):
        return isinstance(value, int | float)
    if isinstance(default, list):
        if not isinstance(value, list):
            return False
        if default and value:
            return all(_same_type(default[0], x) for x in value)
        return True
    return type(default) is type(value)


def _as_default_type(default: Any, value: Any) -> Any:
    """ints where the default is a float become floats (OverflowError for a huge int)."""
    if isinstance(default, float) and not isinstance(value, list):
        return float(value)
    if isinstance(default, list) and default and isinstance(default[0], float):
        return [float(x) for x in value]
    return value


# keys that were removed in favour of another one: their "unknown key" problem names the new one
MOVED = {
    "ftsensor.stale_periods": "safety.wrench_stale_periods",
}


def _merge(
    default: dict, user: Mapping, problems: list[Problem], bad: set[str], prefix: str = ""
) -> dict:
    """`user` over `default`; an unknown key or a wrong type is a problem (the default stays)."""
    out = copy.deepcopy(default)
    for key, value in user.items():
        name = f"{prefix}{key}"
        if key not in default:
            known = ", ".join(sorted(default))
            hint = f"; set {MOVED[name]} instead" if name in MOVED else ""
            problems.append(Problem(name, value, f"unknown key{hint} (known here: {known})"))
            continue
        dv = default[key]
        if isinstance(dv, dict):
            if not isinstance(value, Mapping):
                problems.append(Problem(name, value, "must be a table"))
                bad.add(name)
                continue
            out[key] = _merge(dv, value, problems, bad, name + ".")
            continue
        if not _same_type(dv, value):
            problems.append(
                Problem(name, value, f"must be {_type_name(dv)} like the default {dv!r}")
            )
            bad.add(name)
            continue
        try:
            out[key] = _as_default_type(dv, value)
        except OverflowError:
            problems.append(Problem(name, value, "must be a finite number"))
            bad.add(name)
    return out


def _finite(value: Any) -> bool:
    if isinstance(value, list):
        return all(_finite(x) for x in value)
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return -INT64 <= value <= INT64
    return True


def _validate(cfg: dict, problems: list[Problem], bad: set[str], prefix: str = "") -> None:
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            _validate(value, problems, bad, name + ".")
            continue
        if name in bad:
            continue
        if not _finite(value):
            kind = value[0] if isinstance(value, list) and value else value
            if isinstance(kind, float):
                rule = (
                    "must be finite numbers"
                    if isinstance(value, list)
                    else "must be a finite number"
                )
            else:
                rule = "must fit in a 64-bit integer"
            problems.append(Problem(name, value, rule))
            bad.add(name)
            continue
        rule = RULES.get(name)
        why = rule.problem(value) if rule is not None else None
        if why is not None:
            problems.append(Problem(name, value, why))
            bad.add(name)


def check_value(key: str, value: Any, name: str | None = None) -> Any:
    """`value` checked by the type and rule of `key` (e.g. a --bus flag by bus.endpoint's rule).

    Returns it as the config would hold it; raises ConfigError naming `name` (default: `key`).
    """
    section, _, item = key.partition(".")
    try:
        merged = from_dict({section: {item: value}})
    except ConfigError as e:
        raise ConfigError.of([p._replace(key=name or key) for p in e.errors]) from None
    return merged[section][item]


@dataclass(frozen=True, eq=False)
class Config(Settings):
    """The merged, validated configuration; `.text` is the full TOML stored in experiment files."""

    @property
    def text(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def replace(self, **overrides: Mapping[str, Any]) -> Config:
        """A new validated config with some keys changed, e.g. replace(hexapod={"url": ...})."""
        return from_dict(overrides, base=self.to_dict())

    def __repr__(self) -> str:
        return f"Config({self.to_dict()!r})"


def default_text() -> str:
    return resources.files("rig").joinpath("default.toml").read_text(encoding="utf-8")


def default_dict() -> dict:
    """The declared defaults (rig/settings.py), which rig/default.toml documents."""
    return settings.defaults()


def from_dict(user: Mapping[str, Any], base: dict | None = None) -> Config:
    """`user` merged over `base` (default: the default file), validated: every problem at once."""
    problems: list[Problem] = []
    bad: set[str] = set()
    merged = _merge(base if base is not None else default_dict(), user, problems, bad)
    _validate(merged, problems, bad)
    problems += _cross_checks(merged, bad)
    if problems:
        raise ConfigError.of(problems)
    return Config(**{name: SECTIONS[name](**merged[name]) for name in SECTIONS})


# A rig.toml is a few kB (the documented default with every key is ~23 kB); anything past this
# is not a configuration, and reading it whole (a huge file, /dev/zero) would only exhaust memory.
MAX_CONFIG_BYTES = 1 << 20
BAD_PATH_EXIT = 3  # rig.cli: a missing, unreadable or folder path (its content errors are 2)

_NOT_REGULAR = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _not_regular(mode: int) -> str | None:
    """Why a file of this st_mode is not a config to read (None: a regular file)."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "is a directory, not a TOML file"
    kind = next((name for test, name in _NOT_REGULAR if test(mode)), "not a regular file")
    return (
        f"is {kind}, not a regular file: a config must be a regular TOML file of at most "
        f"{MAX_CONFIG_BYTES} bytes"
    )


def _too_big(n: int, exact: bool) -> str:
    size = f"{n} bytes" if exact else f"more than {MAX_CONFIG_BYTES} bytes"
    return (
        f"is {size}: a config file may be at most {MAX_CONFIG_BYTES} bytes "
        f"({_size(MAX_CONFIG_BYTES)})"
    )


def _read_bounded(p: Path, refuse) -> bytes:
    """The bytes of a regular file of at most MAX_CONFIG_BYTES; ConfigError for anything else.

    Checked by stat before opening, so a FIFO or a device is never opened for a blocking read,
    and opened with O_NONBLOCK (a FIFO swapped in after the stat does not block the open either)
    then checked again on the open descriptor; the size is bounded while reading too, since a
    file can grow after its stat (or, like /proc files, report 0 bytes).
    """
    mode = os.stat(p).st_mode
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(p)  # a bad path (exit 3), like a missing file
    why = _not_regular(mode)
    if why is not None:
        raise refuse(why)
    fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb", buffering=0) as f:
        st = os.fstat(fd)
        why = _not_regular(st.st_mode)
        if why is not None:
            raise refuse(why)
        if st.st_size > MAX_CONFIG_BYTES:
            raise refuse(_too_big(st.st_size, exact=True))
        chunks, held = [], 0
        while held <= MAX_CONFIG_BYTES:
            chunk = f.read(min(1 << 16, MAX_CONFIG_BYTES + 1 - held))
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)
            held += len(chunk)
    raise refuse(_too_big(held, exact=False))


def read_file(path: str | Path) -> dict:
    """A user TOML file as a dict; a file that cannot be read or parsed is a ConfigError."""
    p = Path(path)

    def refuse(rule: str) -> ConfigError:
        return ConfigError("--config", str(p), rule)

    def bad_path(rule: str) -> ConfigError:
        e = refuse(rule)
        e.exit_code = BAD_PATH_EXIT  # a path that names no readable file: rig.cli's 3
        return e

    try:
        data = _read_bounded(p, refuse)
    except FileNotFoundError:
        raise bad_path("file does not exist") from None
    except IsADirectoryError:
        raise bad_path("is a directory, not a TOML file") from None
    except PermissionError:
        raise bad_path("cannot be read (permission denied)") from None
    except OSError as e:
        raise bad_path(f"cannot be read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        column = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise refuse(
            f"is not UTF-8 text (byte 0x{data[e.start]:02x} at line {line}, column {column}): "
            "a TOML file is UTF-8; save it as UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise refuse(f"is not valid TOML: {e}") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise refuse(
            "nests arrays or inline tables too deeply to parse (deeper than Python's recursion "
            f"limit of {sys.getrecursionlimit()}; a rig.toml holds flat arrays only)"
        ) from None


ConfigPaths = str | Path | Sequence[str | Path] | None  # one --config, several, or none


def config_paths(paths: ConfigPaths) -> list[Path]:
    """`--config` as given: one path, several (repeated --config, in order), or none."""
    if paths is None:
        return []
    if isinstance(paths, str | Path):
        return [Path(paths)]
    return [Path(p) for p in paths]


def config_args(paths: ConfigPaths) -> list[str]:
    """The `--config` arguments that give a child process the same files, in the same order."""
    return [a for p in config_paths(paths) for a in ("--config", str(p))]


def add_config_option(parser: Any, help_text: str = "rig TOML merged over the default") -> None:
    """`--config FILE`, repeatable: the files merge in order, a later file's key winning."""
    parser.add_argument("--config", type=Path, action="append", metavar="FILE",
                        help=f"{help_text}; repeat it to merge several (a later file's keys win)")  # fmt: skip


def merge_files(paths: ConfigPaths) -> tuple[dict, dict[str, str]]:
    """The user files' keys merged in order (a later file's key wins, key by key, never a whole
    section), and the file each key came from ("section.key" -> path)."""
    merged: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for p in config_paths(paths):
        for section, values in read_file(p).items():
            if isinstance(values, dict) and isinstance(merged.get(section), dict):
                merged[section].update(copy.deepcopy(values))
            else:
                merged[section] = copy.deepcopy(values)
            keys = values.keys() if isinstance(values, dict) else ()
            origin.update({f"{section}.{k}": str(p) for k in keys} or {section: str(p)})
    return merged, origin


def load(path: ConfigPaths = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Default config, merged with the user files at `path` (one or several, in order) and then
    with `overrides`. An error names the file that set the key it is about."""
    files = config_paths(path)
    user, origin = merge_files(files)
    try:
        cfg = from_dict(user)
    except ConfigError as e:
        e.source = ", ".join(str(f) for f in files) or None
        e.origins = origin if len(files) > 1 else {}
        raise
    if overrides:
        cfg = from_dict(overrides, base=cfg.to_dict())
    return cfg
