"""Counts per unit and the units, read from the box (never hard-coded), or given by the config.

Sources: HTTP `GET /netftapi2.xml` (cfgcpf, cfgcpt, cfgfu/cfgtu codes or scfgfu/scfgtu strings)
or TCP 49151 READCALINFO. `to_si` turns counts into N and N·m whatever units the box uses.

Every calibration is checked before it is used (`Calibration.check`, run by each loader and by
both transports): a NaN, infinite, zero or negative count rate would make every force NaN, 0 or
inf, and `f > limit` is never true for NaN. The counts per unit must also fit the sensor: the
full scale of the Nano43 SI-36-0.5 (36 N, 0.5 N·m, `SENSOR_RANGE`) must span at least 2^15
counts (the 16-bit resolution of the box's own data path; fewer would quantise forces coarser
than range/32768, e.g. 1 count per N could never show a 1.5 N limit being crossed finely) and at
most 2^31 - 1 (the int32 count of RDT and CAN long data: more would wrap before the sensor
saturates). For forces that is 910 to 5.97e7 counts per N, for torques 65536 to 4.29e9 counts per
N·m (in the box's units: times the unit's size in SI). So a count at the int32 rail is always at
least the full scale, finite and over any limit the config allows (36 N at most). The 16-bit
scale factors must be integers 1..65535 (uint16 in READCALINFO).

Reading it from the box is bounded, as the box may be faulty or not the box at all: a socket
timeout alone bounds each read, not the fetch (a server that sends one byte every 1.5 s held a
2 s timeout for 120 s), and urllib reads any body whole (a 512 MiB netftapi2.xml took the session
to 2.1 GB and was accepted). So each fetch has a deadline across connect and every read
(`FETCH_DEADLINE_S`, each wait is at most what is left of it), and the HTTP document a size
limit (`MAX_CALIBRATION_DOCUMENT_BYTES`, the real one is a few KB): a declared Content-Length
over it is refused before the body is read, an undeclared or chunked body once more than the
limit has arrived. READCALINFO's answer is its fixed 24 bytes; nothing more is read.
"""

from __future__ import annotations

import contextlib
import http.client
import io
import math
import socket
import time
import xml.etree.ElementTree as ET
from typing import NamedTuple

from . import codec
from .stream import FTSensorError

_UNIT_ALIASES = {
    "n": "N",
    "lbf": "lbf",
    "klbf": "klbf",
    "kn": "kN",
    "kg": "kg",
    "kgf": "kg",
    "g": "g",
    "nm": "N-m",
    "n-m": "N-m",
    "nmm": "N-mm",
    "n-mm": "N-mm",
    "lbfin": "lbf-in",
    "lbf-in": "lbf-in",
    "lbfft": "lbf-ft",
    "lbf-ft": "lbf-ft",
    "kgcm": "kg-cm",
    "kg-cm": "kg-cm",
    "knm": "kN-m",
    "kn-m": "kN-m",
}


SENSOR_RANGE = (36.0, 0.5)  # Nano43 SI-36-0.5 full scale: N, N·m
FULL_SCALE_MIN_COUNTS = 1 << 15  # the 16-bit resolution of the box's own data path
FULL_SCALE_MAX_COUNTS = (1 << 31) - 1  # the int32 count of RDT records and CAN long data
MAX_CALIBRATION_DOCUMENT_BYTES = 1 << 20  # netftapi2.xml; a real box serves a few KB
FETCH_DEADLINE_S = 5.0  # connect + request + every read of one calibration fetch


def _unit(text: str, table: dict[str, float], field: str) -> str:
    key = text.strip().replace("·", "-").replace(" ", "").lower()
    name = _UNIT_ALIASES.get(key, key)
    if name not in table:
        raise FTSensorError(f"{field} = {text!r}: unknown unit, known: {sorted(table)}")
    return name


class Calibration(NamedTuple):
    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "N-m"
    scale_factors: tuple = (1, 1, 1, 1, 1, 1)  # 16-bit counts (TCP READFT, CAN short) per count
    source: str = "config"

    @property
    def to_si(self) -> tuple[float, ...]:
        """Per-axis factor: SI value = counts * to_si[i]."""
        f = codec.FORCE_TO_SI[self.force_unit] / self.counts_per_force
        t = codec.TORQUE_TO_SI[self.torque_unit] / self.counts_per_torque
        return (f, f, f, t, t, t)

    def check(self, where: str, names: dict[str, str] | None = None) -> Calibration:
        """Self when every value is usable (see the module's text), else FTSensorError naming
        `where` (the URL, the box or the config), the field (as `names` calls it), the value
        and the rule."""
        names = names or {}

        def bad(field: str, value, rule: str) -> FTSensorError:
            return FTSensorError(f"{where}: {names.get(field, field)} = {value!r}: must {rule}")

        for field, table in (
            ("force_unit", codec.FORCE_TO_SI),
            ("torque_unit", codec.TORQUE_TO_SI),
        ):
            if getattr(self, field) not in table:
                raise bad(field, getattr(self, field), f"be one of {sorted(table)}")
        for field, unit, table, span, si in (
            ("counts_per_force", self.force_unit, codec.FORCE_TO_SI, SENSOR_RANGE[0], "N"),
            ("counts_per_torque", self.torque_unit, codec.TORQUE_TO_SI, SENSOR_RANGE[1], "N-m"),
        ):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise bad(field, v, "be a number")
            if not math.isfinite(v) or v <= 0:
                raise bad(field, v, "be a finite number > 0")
            per_si = v / table[unit]  # counts per N (N-m)
            lo = FULL_SCALE_MIN_COUNTS / span * table[unit]
            hi = FULL_SCALE_MAX_COUNTS / span * table[unit]
            if not lo <= v <= hi:
                raise bad(
                    field,
                    v,
                    f"satisfy {lo:.6g} <= value <= {hi:.6g} counts per {unit}: the full scale "
                    f"{span:g} {si} would be {span * per_si:.6g} counts, outside "
                    f"{FULL_SCALE_MIN_COUNTS}..{FULL_SCALE_MAX_COUNTS}",
                )
        sf = self.scale_factors
        ok_len = isinstance(sf, tuple | list) and len(sf) == 6
        if not ok_len or not all(
            not isinstance(x, bool)
            and isinstance(x, int | float)
            and math.isfinite(x)
            and x == int(x)
            and 1 <= x <= 0xFFFF
            for x in sf
        ):
            raise bad("scale_factors", tuple(sf) if ok_len else sf, "be 6 integers 1..65535")
        return self

    @classmethod
    def from_calinfo(
        cls, info: codec.CalInfo, source: str = "tcp", where: str = "READCALINFO"
    ) -> Calibration:
        return cls(
            float(info.counts_per_force),
            float(info.counts_per_torque),
            codec.FORCE_UNITS[info.force_units],
            codec.TORQUE_UNITS[info.torque_units],
            tuple(int(s) for s in info.scale_factors),
            source,
        ).check(where)

    @classmethod
    def from_config(cls, section: dict) -> Calibration:
        try:
            cpf = float(section["counts_per_force"])
            cpt = float(section["counts_per_torque"])
        except (TypeError, ValueError) as e:
            raise FTSensorError(f"ftsensor calibration from the config: {e}") from None
        return cls(
            cpf,
            cpt,
            section["force_unit"],
            section["torque_unit"],
            tuple(section["scale_factors"]),
            "config",
        ).check(
            "calibration from the config ([ftsensor])",
            {
                k: f"ftsensor.{k}"
                for k in ("counts_per_force", "counts_per_torque", "scale_factors")
            },
        )


def parse_netftapi2(text: str | bytes, source: str = "netftapi2.xml") -> Calibration:
    """Calibration from the text of /netftapi2.xml (source: its URL, named in every error)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise FTSensorError(f"{source}: not XML ({e})") from None

    def field(name: str, required: bool = True) -> str | None:
        el = root.find(name)
        if el is None or el.text is None:
            if required:
                raise FTSensorError(f"{source}: field <{name}> missing")
            return None
        return el.text.strip()

    values = {}
    for name in ("cfgcpf", "cfgcpt"):
        text_v = field(name)
        try:
            values[name] = float(text_v)
        except ValueError:
            raise FTSensorError(f"{source}: {name} = {text_v!r}: must be a number") from None

    def code_of(name: str, table: dict) -> str:
        text_v = field(name)
        try:
            code = int(text_v)
        except ValueError:
            code = None
        if code not in table:
            raise FTSensorError(
                f"{source}: {name} = {text_v!r}: must be a unit code {sorted(table)}"
            )
        return table[code]

    fu, tu = field("scfgfu", False), field("scfgtu", False)
    if fu is None:
        fu = code_of("cfgfu", codec.FORCE_UNITS)
    if tu is None:
        tu = code_of("cfgtu", codec.TORQUE_UNITS)
    fu = _unit(fu, codec.FORCE_TO_SI, f"{source}: force unit")
    tu = _unit(tu, codec.TORQUE_TO_SI, f"{source}: torque unit")
    cal = Calibration(values["cfgcpf"], values["cfgcpt"], fu, tu, (1,) * 6, "http")
    return cal.check(source, {"counts_per_force": "cfgcpf", "counts_per_torque": "cfgcpt"})


class _DeadlinePassed(Exception):
    """The fetch's deadline passed before its answer was complete."""


class _Clock:
    """What is left of one fetch's deadline: every connect, send and recv waits at most that
    (and at most the per-read timeout), so the fetch as a whole ends by the deadline."""

    def __init__(self, deadline_s: float, timeout: float):
        self.deadline_s = float(deadline_s)
        self.timeout = float(timeout)
        self.end = time.monotonic() + self.deadline_s
        self.received = 0

    def left(self) -> float:
        left = self.end - time.monotonic()
        if left <= 0:
            raise _DeadlinePassed
        return min(left, self.timeout)

    @contextlib.contextmanager
    def cut(self):
        """A wait that timed out because the deadline came (not the read timeout) raises
        _DeadlinePassed, so the refusal names the deadline."""
        try:
            yield
        except TimeoutError:
            if time.monotonic() >= self.end:
                raise _DeadlinePassed from None
            raise


class _BoundedRaw(io.RawIOBase):
    """The socket as http.client reads it, each recv bounded by the clock."""

    def __init__(self, sock: socket.socket, clock: _Clock):
        self._sock = sock
        self._clock = clock

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        self._sock.settimeout(self._clock.left())
        n = self._sock.recv_into(b)
        self._clock.received += n
        return n


class _BoundedSocket:
    """What http.client.HTTPResponse needs of a socket: makefile() over _BoundedRaw."""

    def __init__(self, sock: socket.socket, clock: _Clock):
        self._raw = _BoundedRaw(sock, clock)

    def makefile(self, mode: str = "rb") -> io.BufferedReader:
        return io.BufferedReader(self._raw)


def _get_document(host: str, port: int, clock: _Clock, where: str, limit: int) -> bytes:
    """The body of GET /netftapi2.xml, at most `limit` bytes, or FTSensorError naming `where`."""
    with socket.create_connection((host, port), timeout=clock.left()) as sock:
        sock.settimeout(clock.left())
        sock.sendall(
            f"GET /netftapi2.xml HTTP/1.1\r\nHost: {host}:{port}\r\n"
            "Accept-Encoding: identity\r\nConnection: close\r\n\r\n".encode("ascii")
        )
        r = http.client.HTTPResponse(_BoundedSocket(sock, clock))  # type: ignore[arg-type]
        r.begin()
        if r.status != 200:
            raise FTSensorError(f"{where}: HTTP {r.status} {r.reason}".rstrip())
        if r.length is not None and r.length > limit:
            raise FTSensorError(
                f"{where}: refused: Content-Length {r.length} bytes is over the {limit} byte "
                "limit of the calibration document"
            )
        body = bytearray()
        while chunk := r.read(min(1 << 16, limit + 1 - len(body))):
            body += chunk
            if len(body) > limit:
                raise FTSensorError(
                    f"{where}: refused: more than {limit} bytes of body arrived, over the "
                    f"{limit} byte limit of the calibration document"
                )
        return bytes(body)


def read_http(
    host: str,
    port: int = 80,
    timeout: float = 2.0,
    *,
    deadline_s: float = FETCH_DEADLINE_S,
    max_bytes: int = MAX_CALIBRATION_DOCUMENT_BYTES,
) -> Calibration:
    """GET /netftapi2.xml within deadline_s in all and at most max_bytes of body (no proxy, no
    redirect: the box serves it itself); timeout bounds each wait within that."""
    body = read_document(host, port, timeout, deadline_s=deadline_s, max_bytes=max_bytes)
    return parse_netftapi2(body, f"calibration from http://{host}:{port}/netftapi2.xml")


def read_document(
    host: str,
    port: int = 80,
    timeout: float = 2.0,
    *,
    deadline_s: float = FETCH_DEADLINE_S,
    max_bytes: int = MAX_CALIBRATION_DOCUMENT_BYTES,
) -> bytes:
    """The body of /netftapi2.xml, under read_http's bounds (`rig doctor --confirm` lists what a
    box serves in it)."""
    url = f"http://{host}:{port}/netftapi2.xml"
    where = f"calibration from {url}"
    clock = _Clock(deadline_s, timeout)
    try:
        with clock.cut():
            body = _get_document(host, port, clock, where, int(max_bytes))
    except _DeadlinePassed:
        raise FTSensorError(
            f"{where}: refused: no complete answer within the {clock.deadline_s:g} s deadline "
            f"of the fetch ({clock.received} bytes received)"
        ) from None
    except (OSError, http.client.HTTPException) as e:
        raise FTSensorError(f"calibration: GET {url} failed: {e or type(e).__name__}") from None
    return body


def read_tcp(
    host: str,
    port: int = codec.TCP_PORT,
    timeout: float = 2.0,
    *,
    deadline_s: float = FETCH_DEADLINE_S,
) -> Calibration:
    """READCALINFO within deadline_s in all (timeout bounds each wait within that)."""
    where = f"calibration: READCALINFO from {host}:{port}"
    clock = _Clock(deadline_s, timeout)
    buf = bytearray()
    try:
        with clock.cut(), socket.create_connection((host, port), timeout=clock.left()) as s:
            s.settimeout(clock.left())
            s.sendall(codec.pack_read_calinfo())
            while len(buf) < codec.CALINFO.size:
                s.settimeout(clock.left())
                chunk = s.recv(codec.CALINFO.size - len(buf))
                if not chunk:
                    break
                buf += chunk
    except _DeadlinePassed:
        raise FTSensorError(
            f"{where}: refused: no complete answer within the {clock.deadline_s:g} s deadline "
            f"of the fetch ({len(buf)} of {codec.CALINFO.size} bytes received)"
        ) from None
    except OSError as e:
        raise FTSensorError(f"{where} failed: {e}") from None
    try:
        info = codec.unpack_calinfo(bytes(buf))
    except codec.CodecError as e:
        raise FTSensorError(f"{where}: {e}") from None
    return Calibration.from_calinfo(info, "tcp", f"calibration from READCALINFO at {host}:{port}")


def load(section: dict, timeout: float = 2.0, deadline_s: float = FETCH_DEADLINE_S) -> Calibration:
    """The calibration the [ftsensor] section names: "tcp", "http" or "config"."""
    how = section["calibration"]
    if how == "tcp":
        return read_tcp(section["host"], int(section["tcp_port"]), timeout, deadline_s=deadline_s)
    if how == "http":
        return read_http(section["host"], int(section["http_port"]), timeout, deadline_s=deadline_s)
    if how == "config":
        return Calibration.from_config(section)
    raise FTSensorError(f"ftsensor.calibration = {how!r}: must be 'tcp', 'http' or 'config'")
