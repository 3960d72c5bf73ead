"""Counts per unit and the units, read from the box (never hard-coded), or given by the config.

Sources: HTTP `GET /netftapi2.xml` (cfgcpf, cfgcpt, cfgfu/cfgtu codes or scfgfu/scfgtu strings)
or TCP 49151 READCALINFO. `to_si` turns counts into N and N·m whatever units the box uses.
"""

from __future__ import annotations

import socket
import urllib.error
import urllib.request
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

    @classmethod
    def from_calinfo(cls, info: codec.CalInfo, source: str = "tcp") -> Calibration:
        return cls(
            float(info.counts_per_force),
            float(info.counts_per_torque),
            codec.FORCE_UNITS[info.force_units],
            codec.TORQUE_UNITS[info.torque_units],
            tuple(int(s) for s in info.scale_factors),
            source,
        )

    @classmethod
    def from_config(cls, section: dict) -> Calibration:
        return cls(
            float(section["counts_per_force"]),
            float(section["counts_per_torque"]),
            section.get("force_unit", "N"),
            section.get("torque_unit", "N-m"),
            tuple(section.get("scale_factors", (1,) * 6)),
            "config",
        )


def parse_netftapi2(text: str | bytes) -> Calibration:
    """Calibration from the text of /netftapi2.xml."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise FTSensorError(f"netftapi2.xml: not XML ({e})") from None

    def field(name: str, required: bool = True) -> str | None:
        el = root.find(name)
        if el is None or el.text is None:
            if required:
                raise FTSensorError(f"netftapi2.xml: field <{name}> missing")
            return None
        return el.text.strip()

    try:
        cpf = float(field("cfgcpf"))
        cpt = float(field("cfgcpt"))
    except ValueError as e:
        raise FTSensorError(f"netftapi2.xml: cfgcpf/cfgcpt not numbers ({e})") from None
    for name, v in (("cfgcpf", cpf), ("cfgcpt", cpt)):
        if v <= 0:
            raise FTSensorError(f"netftapi2.xml: {name} = {v}: must be > 0")
    fu, tu = field("scfgfu", False), field("scfgtu", False)
    if fu is None:
        code = int(field("cfgfu"))
        if code not in codec.FORCE_UNITS:
            raise FTSensorError(f"netftapi2.xml: cfgfu = {code}: unknown unit code")
        fu = codec.FORCE_UNITS[code]
    if tu is None:
        code = int(field("cfgtu"))
        if code not in codec.TORQUE_UNITS:
            raise FTSensorError(f"netftapi2.xml: cfgtu = {code}: unknown unit code")
        tu = codec.TORQUE_UNITS[code]
    fu = _unit(fu, codec.FORCE_TO_SI, "force unit")
    tu = _unit(tu, codec.TORQUE_TO_SI, "torque unit")
    return Calibration(cpf, cpt, fu, tu, (1,) * 6, "http")


def read_http(host: str, port: int = 80, timeout: float = 2.0) -> Calibration:
    url = f"http://{host}:{port}/netftapi2.xml"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return parse_netftapi2(r.read())
    except (urllib.error.URLError, OSError) as e:
        raise FTSensorError(f"calibration: GET {url} failed: {e}") from None


def read_tcp(host: str, port: int = codec.TCP_PORT, timeout: float = 2.0) -> Calibration:
    try:
        with socket.create_connection((host, port), timeout=timeout) as s:
            s.sendall(codec.pack_read_calinfo())
            buf = b""
            while len(buf) < codec.CALINFO.size:
                chunk = s.recv(codec.CALINFO.size - len(buf))
                if not chunk:
                    break
                buf += chunk
    except OSError as e:
        raise FTSensorError(f"calibration: READCALINFO from {host}:{port} failed: {e}") from None
    try:
        return Calibration.from_calinfo(codec.unpack_calinfo(buf), "tcp")
    except codec.CodecError as e:
        raise FTSensorError(f"calibration: READCALINFO from {host}:{port}: {e}") from None


def load(section: dict, timeout: float = 2.0) -> Calibration:
    """The calibration the [ftsensor] section names: "tcp", "http" or "config"."""
    how = section.get("calibration", "tcp")
    host = section.get("host", "127.0.0.1")
    if how == "tcp":
        return read_tcp(host, int(section.get("tcp_port", codec.TCP_PORT)), timeout)
    if how == "http":
        return read_http(host, int(section.get("http_port", 80)), timeout)
    if how == "config":
        return Calibration.from_config(section)
    raise FTSensorError(f"ftsensor.calibration = {how!r}: must be 'tcp', 'http' or 'config'")
