"""One validated TOML configuration: the documented default merged with a user file.

Types come from the default file (every key exists there, so an unknown key is a typo); ranges and
choices come from RULES below. Validation happens before anything connects, and an error names the
key, the value and the rule, so a bad file never reaches the rig.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import tomli_w


class ConfigError(ValueError):
    """A configuration value that breaks a rule; the message names key, value and rule."""

    def __init__(self, key: str, value: Any, rule: str):
        self.key, self.value, self.rule = key, value, rule
        super().__init__(f"config error: {key} = {value!r}: {rule}")


@dataclass(frozen=True)
class Rule:
    check: Callable[[Any], bool]
    text: str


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
        return len(v) == n and (each is None or all(each.check(x) for x in v))

    return Rule(ok, f"must be a list of {n} values" + (f", each {each.text[5:]}" if each else ""))


def url(*schemes: str) -> Rule:
    return Rule(
        lambda v: any(v.startswith(s + "://") for s in schemes),
        f"must be a URL starting with {' or '.join(s + '://' for s in schemes)}",
    )


def unit_vector() -> Rule:
    return Rule(
        lambda v: len(v) == 3 and abs(math.sqrt(sum(x * x for x in v)) - 1.0) < 1e-6,
        "must be a unit vector of 3 values",
    )


PORT = between(0, 65535)

# Ranges and choices; a key absent here only has its type checked.
RULES: dict[str, Rule] = {
    "hexapod.url": url("tcp", "serial"),
    "hexapod.connect_timeout_s": positive(60),
    "hexapod.read_timeout_s": positive(60),
    "hexapod.command_rate_hz": positive(1000),
    "hexapod.pose_rate_hz": positive(1000),
    "hexapod.reference_timeout_s": positive(3600),
    "hexapod.max_velocity": positive(50),
    "hexapod.max_acceleration": positive(10000),
    "hexapod.workspace_min": length(6),
    "hexapod.workspace_max": length(6),
    "tool.needle_axis": unit_vector(),
    "tool.needle_length_mm": positive(500),
    "tool.sensor_offset_mm": length(3),
    "tool.sensor_rotation_deg": length(3, between(-180, 180)),
    "tool.mass_kg": non_negative(10),
    "tool.com_mm": length(3),
    "ftsensor.transport": one_of("udp", "can"),
    "ftsensor.udp_port": PORT,
    "ftsensor.tcp_port": PORT,
    "ftsensor.http_port": PORT,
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
    "ftsensor.can_bitrate": one_of(125000, 250000, 500000, 1000000),
    "ftsensor.can_base_id": between(0, 0x7F8),
    "ftsensor.can_data": one_of("long", "short"),
    "ftsensor.bias_samples": between(1, 100000),
    "oct.url": url("tcp", "replay"),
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
    "safety.force_limit_n": positive(36),
    "safety.estimate_limit_n": positive(36),
    "safety.predict_limit_n": positive(36),
    "safety.wrench_stale_periods": between(2, 100000),
    "safety.volume_stale_periods": between(2, 100000),
    "safety.estimate_stale_periods": between(2, 100000),
    "bus.endpoint": url("tcp", "ipc", "inproc"),
    "bus.estimate_endpoint": url("tcp", "ipc", "inproc"),
    "bus.hwm": between(1, 1_000_000),
    "display.port": PORT,
    "display.window_s": positive(3600),
    "display.update_hz": between(1, 100),
    "serve.rcvhwm": between(1, 10000),
    "serve.status_interval_s": non_negative(3600),
    "mock.material": one_of("phantom", "tissue"),
    "mock.surface_tilt_deg": length(2, between(-45, 45)),
    "mock.clock_offset_ns": length(2),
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


def _cross_checks(cfg: Mapping[str, Any]) -> None:
    hx = cfg["hexapod"]
    for i, (lo, hi) in enumerate(zip(hx["workspace_min"], hx["workspace_max"], strict=True)):
        if lo >= hi:
            raise ConfigError(
                f"hexapod.workspace_min[{i}]", lo, f"must be < hexapod.workspace_max[{i}] = {hi}"
            )
    s = cfg["session"]
    if s["depth_min_mm"] > s["depth_max_mm"]:
        raise ConfigError(
            "session.depth_min_mm",
            s["depth_min_mm"],
            f"must be <= session.depth_max_mm = {s['depth_max_mm']}",
        )
    if s["sine_freq_min_hz"] > s["sine_freq_max_hz"]:
        raise ConfigError(
            "session.sine_freq_min_hz",
            s["sine_freq_min_hz"],
            f"must be <= session.sine_freq_max_hz = {s['sine_freq_max_hz']}",
        )
    if not s["force_sensor"] and not cfg["safety"]["estimate_stop"]:
        raise ConfigError(
            "session.force_sensor",
            False,
            "a session without a force sensor is protected by estimates alone: it needs "
            "safety.estimate_stop = true (and an estimator, rig session --estimate ckpt.pt)",
        )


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


def _merge(default: dict, user: Mapping, prefix: str = "") -> dict:
    out = copy.deepcopy(default)
    for key, value in user.items():
        name = f"{prefix}{key}"
        if key not in default:
            known = ", ".join(sorted(default))
            raise ConfigError(name, value, f"unknown key (known here: {known})")
        dv = default[key]
        if isinstance(dv, dict):
            if not isinstance(value, Mapping):
                raise ConfigError(name, value, "must be a table")
            out[key] = _merge(dv, value, name + ".")
            continue
        if not _same_type(dv, value):
            raise ConfigError(name, value, f"must be {_type_name(dv)} like the default {dv!r}")
        if isinstance(dv, float) and not isinstance(value, list):
            value = float(value)
        elif isinstance(dv, list) and dv and isinstance(dv[0], float):
            value = [float(x) for x in value]
        out[key] = value
    return out


def _validate(cfg: dict, prefix: str = "") -> None:
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            _validate(value, name + ".")
            continue
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(name, value, "must be a finite number")
        rule = RULES.get(name)
        if rule is not None and not rule.check(value):
            raise ConfigError(name, value, rule.text)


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
    return resources.files("rig").joinpath("default.toml").read_text()


def default_dict() -> dict:
    return tomllib.loads(default_text())


def from_dict(user: Mapping[str, Any], base: dict | None = None) -> Config:
    merged = _merge(base if base is not None else default_dict(), user)
    _validate(merged)
    _cross_checks(merged)
    return Config(merged)


def load(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Default config, merged with the user file at `path` and then with `overrides`."""
    user: dict = {}
    if path is not None:
        p = Path(path)
        try:
            user = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError("--config", str(p), "file does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError("--config", str(p), f"is not valid TOML ({e})") from None
    cfg = from_dict(user)
    if overrides:
        cfg = from_dict(overrides, base=cfg.to_dict())
    return cfg
