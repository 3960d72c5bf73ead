"""The rules a configuration value must pass: ranges, choices, lengths, addresses.

A Rule states itself twice: `problem(value)` says what is wrong with a value (the text a
ConfigError prints), and `schema` is the same rule as a JSON Schema fragment (`rig config
--schema`). rig/settings.py attaches one to each declared key; rig/config.py applies them.
Addresses are parsed completely here (scheme, host, port, serial device and baud, the file of a
replay:// URL), the way the drivers and the bus will read them.
"""

from __future__ import annotations

import ipaddress
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit


@dataclass(frozen=True)
class Rule:
    """`check(value)` says whether a value passes; `text` is the rule as the error states it.

    `why(value)`, when given, replaces `check`: it returns None for a good value, else what is
    wrong with it in particular (appended to `text` in brackets). `schema` is the same rule as
    JSON Schema keywords (as much of it as JSON Schema can say: an address is only a pattern).
    """

    check: Callable[[Any], bool] | None
    text: str
    why: Callable[[Any], str | None] | None = None
    schema: dict[str, Any] = field(default_factory=dict)  # the rule in JSON Schema words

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


def _bounds(lo: float, hi: float, lo_open: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"exclusiveMinimum" if lo_open else "minimum": lo}
    if hi != math.inf:
        out["maximum"] = hi
    return out


def between(lo: float, hi: float, *, lo_open: bool = False) -> Rule:
    op = "<" if lo_open else "<="
    schema = _bounds(lo, hi, lo_open)
    if lo_open:
        return Rule(lambda v: lo < v <= hi, f"must satisfy {lo} {op} value <= {hi}", schema=schema)
    return Rule(lambda v: lo <= v <= hi, f"must satisfy {lo} {op} value <= {hi}", schema=schema)


def positive(hi: float = math.inf) -> Rule:
    return Rule(lambda v: 0 < v <= hi, f"must be > 0 and <= {hi}", schema=_bounds(0, hi, True))


def non_negative(hi: float = math.inf) -> Rule:
    return Rule(lambda v: 0 <= v <= hi, f"must be >= 0 and <= {hi}", schema=_bounds(0, hi, False))


def one_of(*choices: str | int) -> Rule:
    return Rule(
        lambda v: v in choices,
        f"must be one of {', '.join(map(repr, choices))}",
        schema={"enum": list(choices)},
    )


def length(n: int, each: Rule | None = None) -> Rule:
    def ok(v: list) -> bool:
        return len(v) == n and (each is None or all(each.problem(x) is None for x in v))

    schema: dict[str, Any] = {"minItems": n, "maxItems": n}
    if each is not None and each.schema:
        schema["items"] = dict(each.schema)
    return Rule(
        ok,
        f"must be a list of {n} values" + (f", each {each.text[5:]}" if each else ""),
        schema=schema,
    )


def unit_vector() -> Rule:
    return Rule(
        lambda v: len(v) == 3 and abs(math.sqrt(sum(x * x for x in v)) - 1.0) < 1e-6,
        "must be a unit vector of 3 values",
        schema={"minItems": 3, "maxItems": 3, "items": {"minimum": -1, "maximum": 1}},
    )


def non_empty() -> Rule:
    return Rule(lambda v: v.strip() != "", "must be a non-empty name", schema={"pattern": r"\S"})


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
    return Rule(
        None,
        "must be a host name or IP address, without scheme or port",
        host_problem,
        schema={"minLength": 1, "pattern": "^[^/@]+$"},
    )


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

    return Rule(
        None,
        f"must be {' or '.join(texts)}",
        why,
        schema={"pattern": f"^({'|'.join(dict.fromkeys(schemes))})://"},
    )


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

    return Rule(
        ok,
        f"must be 6 values [X Y Z within +-{mm:g} mm, U V W within +-{deg:g} deg]",
        schema={
            "minItems": 6,
            "maxItems": 6,
            "prefixItems": [{"minimum": -mm, "maximum": mm}] * 3
            + [{"minimum": -deg, "maximum": deg}] * 3,
        },
    )


PORT = between(0, 65535)  # a port this side listens on (0: ephemeral)
DEVICE_PORT = between(1, 65535)  # a port on a device it connects to
FORCE_LIMIT = between(0.01, 36)  # N: below 10 mN a limit sits inside the sensor's noise
MAX_VOLUME_BYTES = 64 << 20  # one OCT volume (uint16)
MAX_QUEUE_BYTES = 4 << 30  # the volumes [oct] queue_size holds
DAY_NS = 86_400 * 10**9
INT64 = (1 << 63) - 1
