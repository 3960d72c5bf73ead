"""One validated TOML configuration: the documented default merged with a user file.

Types come from the default file (every key exists there, so an unknown key is a typo); ranges and
choices come from RULES below, and a few rules that tie keys together from _cross_checks.
Validation happens before anything connects or binds, and reports every error of a file at once,
each with the key, the value and the rule, so a bad file never reaches the rig:

    config error: rig.toml: hexapod.url = 'tcp://': must be tcp://HOST:PORT or ... (no host, no port)

Addresses are parsed completely here (scheme, host, port, serial device and baud, the file of a
replay:// URL), the way the drivers and the bus will read them. A ConfigError carries
`exit_code = 2`: `rig` prints it (one line per error) and exits 2 (see rig/cli.py).
"""

from __future__ import annotations

import copy
import ipaddress
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple
from urllib.parse import parse_qs, urlsplit

import tomli_w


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
        super().__init__(key, value, rule)

    @classmethod
    def of(cls, problems: Sequence[Problem], source: str | None = None) -> ConfigError:
        first, *more = problems
        return cls(*first, more=more, source=source)

    def __str__(self) -> str:
        where = f"{self.source}: " if self.source else ""
        return "\n".join(
            f"config error: {where}{p.key} = {p.value!r}: {p.rule}" for p in self.errors
        )


@dataclass(frozen=True)
class Rule:
    """`check(value)` says whether a value passes; `text` is the rule as the error states it.

    `why(value)`, when given, replaces `check`: it returns None for a good value, else what is
    wrong with it in particular (appended to `text` in brackets).
    """

    check: Callable[[Any], bool] | None
    text: str
    why: Callable[[Any], str | None] | None = None

    def problem(self, value: Any) -> str | None:
        if self.why is not None:
            try:
                reason = self.why(value)
            except ValueError as e:  # urlsplit: "Invalid IPv6 URL"
                reason = str(e)
            return None if reason is None else f"{self.text} ({reason})"
        try:
            ok = self.check(value)
        except (TypeError, ValueError, OverflowError):
            ok = False
        return None if ok else self.text


def between(lo: float, hi: float, *, lo_open: bool = False) -> Rule:
    op = "<" if lo_open else "<="
    if lo_open:
        return Rule(lambda v: lo < v <= hi, f"must satisfy {lo} {op} value <= {hi}")
    return Rule(lambda v: lo <= v <= hi, f"must satisfy {lo} {op} value <= {hi}")


def positive(hi: float = math.inf) -> Rule:
    return Rule(lambda v: 0 < v <= hi, f"must be > 0 and <= {hi}")


def non_negative(hi: float = math.inf) -> Rule:
    return Rule(lambda v: 0 <= v <= hi, f"must be >= 0 and <= {hi}")


def one_of(*choices: str) -> Rule:
    return Rule(lambda v: v in choices, f"must be one of {', '.join(map(repr, choices))}")


def length(n: int, each: Rule | None = None) -> Rule:
    def ok(v: list) -> bool:
        return len(v) == n and (each is None or all(each.problem(x) is None for x in v))

    return Rule(ok, f"must be a list of {n} values" + (f", each {each.text[5:]}" if each else ""))


def unit_vector() -> Rule:
    return Rule(
        lambda v: len(v) == 3 and abs(math.sqrt(sum(x * x for x in v)) - 1.0) < 1e-6,
        "must be a unit vector of 3 values",
    )


def non_empty() -> Rule:
    return Rule(lambda v: v.strip() != "", "must be a non-empty name")


# --- addresses ------------------------------------------------------------------------------------

_LABEL = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?")
BAUDS = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)


def host_problem(host: str, *, wildcard: bool = False) -> str | None:
    """None for a host name, an IPv4 or an IPv6 address (`*` too with `wildcard`); else why not."""
    if host == "":
        return "no host"
    if wildcard and host == "*":
        return None
    try:
        ipaddress.ip_address(host)
        return None
    except ValueError:
        pass
    labels = host.removesuffix(".").split(".")
    if (
        len(host) > 253
        or not all(_LABEL.fullmatch(x) for x in labels)
        or all(x.isdigit() for x in labels)  # 300.1.2.3: digits only, but no IPv4 address
    ):
        return f"host {host!r} is not a host name or IP address"
    return None


def host() -> Rule:
    return Rule(None, "must be a host name or IP address, without scheme or port", host_problem)


def _host_port_problems(netloc: str, port_min: int, bind: bool) -> list[str]:
    """What is wrong with `host:port` (`[v6]:port`); bind: `*` host or port, port 0 allowed."""
    if "@" in netloc:
        return ["no user name goes in the address"]
    if netloc.startswith("["):
        end = netloc.find("]")
        if end < 0:
            return ["unclosed '[' around an IPv6 host"]
        hostname, rest = netloc[1:end], netloc[end + 1 :]
        if rest and not rest.startswith(":"):
            return [f"unexpected {rest!r} after the host"]
        port = rest[1:] if rest else None
        try:
            ipaddress.IPv6Address(hostname)
            problems = []
        except ValueError:
            problems = [f"host [{hostname}] is not an IPv6 address"]
    elif netloc.count(":") > 1:
        return [f"an IPv6 host goes in brackets, e.g. [{netloc.rsplit(':', 1)[0]}]:PORT"]
    else:
        hostname, sep, port = netloc.partition(":")
        port = port if sep else None
        bad = host_problem(hostname, wildcard=bind)
        problems = [bad] if bad else []
    if port is None or port == "":
        problems.append("no port")
    elif bind and port == "*":
        pass
    elif not port.isdigit() or not port.isascii():
        problems.append(f"port {port!r} is not a number in {port_min}..65535")
    elif not port_min <= int(port) <= 65535:
        problems.append(f"port {int(port)} is not in {port_min}..65535")
    return problems


def _tcp_problems(url: str, *, bind: bool = False) -> list[str]:
    u = urlsplit(url)
    problems = _host_port_problems(u.netloc, 0 if bind else 1, bind)
    rest = url[len("tcp://") + len(u.netloc) :]
    if rest:
        problems.append(f"unexpected {rest!r} after the port")
    return problems


def _serial_problems(url: str) -> list[str]:
    u = urlsplit(url)
    problems = []
    if u.netloc:
        problems.append(f"{u.netloc!r} is not a device path: write serial:///dev/ttyUSB0")
    elif not u.path:
        problems.append("no device path")
    elif u.path.endswith("/"):
        problems.append(f"{u.path!r} is a folder, not a device")
    if "#" in url:
        problems.append("unexpected '#' (only ?baud=N follows the device)")
    try:
        query = parse_qs(u.query, keep_blank_values=True, strict_parsing=bool(u.query))
    except ValueError:
        return [*problems, f"query {u.query!r} is not name=value"]
    for name in query:
        if name != "baud":
            problems.append(f"unknown option {name!r} (only baud)")
    for baud in query.get("baud", []):
        if not baud.isdigit() or not baud.isascii():
            problems.append(f"baud {baud!r} is not a number")
        elif int(baud) not in BAUDS:
            problems.append(f"baud {int(baud)} is not one of {', '.join(map(str, BAUDS))}")
    if len(query.get("baud", [])) > 1:
        problems.append("baud given twice")
    return problems


def _replay_problems(url: str) -> list[str]:
    path = url[len("replay://") :]  # as drivers.oct.from_config reads it
    if not path:
        return ["no file"]
    p = Path(path)
    if p.is_dir():
        return [f"{path} is a directory, not an experiment file"]
    if not p.is_file():
        return [f"no such file: {path}"]
    return []


def _named_problems(scheme: str, what: str) -> Callable[[str], list[str]]:
    return lambda url: [] if url[len(scheme) + 3 :] else [f"no {what}"]


def address(*forms: str) -> Rule:
    """A URL of one of `forms` (keys of FORMS), parsed completely."""
    texts = [FORMS[f][0] for f in forms]
    schemes = [t.split("://")[0] for t in texts]

    def why(url: str) -> str | None:
        scheme, sep, _ = url.partition("://")
        if not sep:
            return "not a URL"
        if scheme not in schemes:
            return f"scheme {scheme!r} is not {' or '.join(map(repr, schemes))}"
        problems = FORMS[forms[schemes.index(scheme)]][1](url)
        return ", ".join(problems) if problems else None

    return Rule(None, f"must be {' or '.join(texts)}", why)


FORMS: dict[str, tuple[str, Callable[[str], list[str]]]] = {
    "tcp": ("tcp://HOST:PORT", _tcp_problems),
    "tcp-bind": ("tcp://HOST:PORT", lambda url: _tcp_problems(url, bind=True)),
    "serial": ("serial:///dev/DEVICE?baud=N", _serial_problems),
    "replay": ("replay://FILE (an experiment file)", _replay_problems),
    "ipc": ("ipc://PATH", _named_problems("ipc", "path")),
    "inproc": ("inproc://NAME", _named_problems("inproc", "name")),
}


def pose_limits(mm: float = 1000.0, deg: float = 180.0) -> Rule:
    def ok(v: list) -> bool:
        return (
            len(v) == 6 and all(abs(x) <= mm for x in v[:3]) and all(abs(x) <= deg for x in v[3:])
        )

    return Rule(ok, f"must be 6 values [X Y Z within +-{mm:g} mm, U V W within +-{deg:g} deg]")


PORT = between(0, 65535)  # a port this side listens on (0: ephemeral)
DEVICE_PORT = between(1, 65535)  # a port on a device it connects to
FORCE_LIMIT = between(0.01, 36)  # N: below 10 mN a limit sits inside the sensor's noise
MAX_VOLUME_BYTES = 64 << 20  # one OCT volume (uint16)
MAX_QUEUE_BYTES = 4 << 30  # the volumes [oct] queue_size holds
DAY_NS = 86_400 * 10**9
INT64 = (1 << 63) - 1

# Ranges and choices; a key absent here only has its type checked (and finiteness, and int64).
RULES: dict[str, Rule] = {
    "hexapod.url": address("tcp", "serial"),
    "hexapod.connect_timeout_s": positive(60),
    "hexapod.read_timeout_s": positive(60),
    "hexapod.write_timeout_s": positive(60),
    "hexapod.stop_timeout_s": positive(5),
    "hexapod.command_rate_hz": positive(1000),
    "hexapod.pose_rate_hz": positive(1000),
    "hexapod.reference_timeout_s": positive(3600),
    "hexapod.max_velocity": positive(50),
    "hexapod.max_acceleration": positive(10000),
    "hexapod.workspace_min": pose_limits(),
    "hexapod.workspace_max": pose_limits(),
    "tool.needle_axis": unit_vector(),
    "tool.needle_length_mm": positive(500),
    "tool.sensor_offset_mm": length(3, between(-500, 500)),
    "tool.sensor_rotation_deg": length(3, between(-180, 180)),
    "tool.mass_kg": non_negative(10),
    "tool.com_mm": length(3, between(-500, 500)),
    "ftsensor.transport": one_of("udp", "can"),
    "ftsensor.host": host(),
    "ftsensor.udp_port": DEVICE_PORT,
    "ftsensor.tcp_port": DEVICE_PORT,
    "ftsensor.http_port": DEVICE_PORT,
    "ftsensor.calibration": one_of("tcp", "http", "config"),
    "ftsensor.counts_per_force": positive(),
    "ftsensor.counts_per_torque": positive(),
    "ftsensor.force_unit": one_of("N", "lbf", "klbf", "kN", "kg", "g"),
    "ftsensor.torque_unit": one_of("N-m", "N-mm", "lbf-in", "lbf-ft", "kg-cm", "kN-m"),
    "ftsensor.scale_factors": length(6, between(1, 65535)),
    "ftsensor.rate_hz": between(1, 7000),
    "ftsensor.mode": one_of("realtime", "buffered"),
    "ftsensor.queue_size": between(16, 10_000_000),
    "ftsensor.rcvbuf_bytes": between(65536, 1 << 30),
    "ftsensor.start_retries": between(1, 100),
    "ftsensor.start_retry_timeout_s": positive(10),
    "ftsensor.stale_periods": between(2, 100000),
    "ftsensor.max_sequence_jump_s": between(0.01, 60),
    "ftsensor.sequence_faults_stop": between(1, 1000),
    "ftsensor.can_interface": non_empty(),
    "ftsensor.can_channel": non_empty(),
    "ftsensor.can_bitrate": one_of(125000, 250000, 500000, 1000000),
    "ftsensor.can_base_id": between(0, 0x7F8),
    "ftsensor.can_data": one_of("long", "short"),
    "ftsensor.bias_samples": between(1, 100000),
    "oct.url": address("tcp", "replay"),
    "oct.shape": length(3, between(1, 4096)),
    "oct.rate_hz": positive(10000),
    "oct.latency_offset_ns": between(-1_000_000_000, 1_000_000_000),
    "oct.connect_timeout_s": positive(60),
    "oct.reconnect_backoff_s": positive(60),
    "oct.reconnect_max_s": positive(600),
    "oct.queue_size": between(2, 100000),
    "oct.fov_mm": length(3, positive(100)),
    "recorder.flush_interval_s": between(0.01, 1.0),
    "recorder.compression": one_of("lzf", "gzip", "none", "blosc-lz4", "blosc-zstd"),
    "recorder.queue_size": between(16, 10_000_000),
    "session.surface_z_mm": between(-100, 100),
    "session.approach_height_mm": positive(50),
    "session.approach_speed": positive(10),
    "session.contact_threshold_n": positive(10),
    "session.max_approach_mm": positive(50),
    "session.depth_min_mm": positive(20),
    "session.depth_max_mm": positive(20),
    "session.sine_freq_min_hz": positive(50),
    "session.sine_freq_max_hz": positive(50),
    "session.spline_knot_s": positive(60),
    "session.orientation_jitter_deg": non_negative(20),
    "session.roi_jitter_mm": non_negative(5),
    "session.retract_mm": positive(50),
    "session.estimate_wait_s": positive(600),
    "safety.force_limit_n": FORCE_LIMIT,
    "safety.estimate_limit_n": FORCE_LIMIT,
    "safety.predict_limit_n": FORCE_LIMIT,
    "safety.wrench_stale_periods": between(2, 100000),
    "safety.volume_stale_periods": between(2, 100000),
    "safety.estimate_stale_periods": between(2, 100000),
    "bus.endpoint": address("tcp-bind", "ipc", "inproc"),
    "bus.estimate_endpoint": address("tcp-bind", "ipc", "inproc"),
    "bus.hwm": between(1, 1_000_000),
    "display.host": host(),
    "display.port": PORT,
    "display.window_s": positive(3600),
    "display.update_hz": between(1, 100),
    "serve.rcvhwm": between(1, 10000),
    "serve.status_interval_s": non_negative(3600),
    "mock.host": host(),
    "mock.seed": between(0, (1 << 32) - 1),
    "mock.material": one_of("phantom", "tissue"),
    "mock.surface_z_mm": between(-100, 100),
    "mock.surface_tilt_deg": length(2, between(-45, 45)),
    "mock.clock_offset_ns": length(2, between(-DAY_NS, DAY_NS)),
    "mock.clock_drift_ppm": length(2, between(-1000, 1000)),
    "mock.jitter_ns": non_negative(100_000_000),
    "mock.hexapod_velocity": positive(50),
    "mock.reference_time_s": non_negative(600),
    "mock.netft_noise_n": non_negative(10),
    "mock.netft_counts_per_force": positive(),
    "mock.netft_counts_per_torque": positive(),
    "mock.oct_rate_hz": positive(10000),
    "mock.world_rate_hz": between(1000, 20000),
    "mock.netft_drift_n": non_negative(1),
}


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


def _merge(
    default: dict, user: Mapping, problems: list[Problem], bad: set[str], prefix: str = ""
) -> dict:
    """`user` over `default`; an unknown key or a wrong type is a problem (the default stays)."""
    out = copy.deepcopy(default)
    for key, value in user.items():
        name = f"{prefix}{key}"
        if key not in default:
            known = ", ".join(sorted(default))
            problems.append(Problem(name, value, f"unknown key (known here: {known})"))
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


class Section(Mapping):
    """A read-only view of one table with attribute access (`cfg.hexapod.url`)."""

    def __init__(self, data: Mapping[str, Any]):
        self._data = MappingProxyType(
            {k: Section(v) if isinstance(v, Mapping) else v for k, v in data.items()}
        )

    def __getattr__(self, name: str) -> Any:
        try:
            return self._data[name]
        except KeyError:
            raise AttributeError(name) from None

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def to_dict(self) -> dict:
        return {k: v.to_dict() if isinstance(v, Section) else v for k, v in self._data.items()}

    def __repr__(self) -> str:
        return f"Section({self.to_dict()!r})"


class Config(Section):
    """The merged, validated configuration; `.text` is the full TOML stored in experiment files."""

    @property
    def text(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def replace(self, **overrides: Mapping[str, Any]) -> Config:
        """A new validated config with some keys changed, e.g. replace(hexapod={"url": ...})."""
        return from_dict(overrides, base=self.to_dict())


def default_text() -> str:
    return resources.files("rig").joinpath("default.toml").read_text(encoding="utf-8")


def default_dict() -> dict:
    return tomllib.loads(default_text())


def from_dict(user: Mapping[str, Any], base: dict | None = None) -> Config:
    """`user` merged over `base` (default: the default file), validated: every problem at once."""
    problems: list[Problem] = []
    bad: set[str] = set()
    merged = _merge(base if base is not None else default_dict(), user, problems, bad)
    _validate(merged, problems, bad)
    problems += _cross_checks(merged, bad)
    if problems:
        raise ConfigError.of(problems)
    return Config(merged)


def read_file(path: str | Path) -> dict:
    """A user TOML file as a dict; a file that cannot be read or parsed is a ConfigError."""
    p = Path(path)

    def refuse(rule: str) -> ConfigError:
        return ConfigError("--config", str(p), rule)

    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise refuse("file does not exist") from None
    except IsADirectoryError:
        raise refuse("is a directory, not a TOML file") from None
    except PermissionError:
        raise refuse("cannot be read (permission denied)") from None
    except OSError as e:
        raise refuse(f"cannot be read ({e.strerror or e})") from None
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


def load(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Default config, merged with the user file at `path` and then with `overrides`."""
    user = read_file(path) if path is not None else {}
    try:
        cfg = from_dict(user)
    except ConfigError as e:
        e.source = str(path) if path is not None else None
        raise
    if overrides:
        cfg = from_dict(overrides, base=cfg.to_dict())
    return cfg
