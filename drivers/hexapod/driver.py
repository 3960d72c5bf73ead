"""The H-820 / C-887 hexapod: identify, reference, servo, checked moves, status, stops.

Every move is checked against the workspace (configured limits intersected with the
controller's TMN?/TMX?) before any byte is sent, so a bad target never reaches the hexapod.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from . import codec
from .client import (
    DEFAULT_STOP_TIMEOUT_S,
    GcsClient,
    GcsError,
    HexapodConnectionLost,
    HexapodError,
)
from .transport import DEFAULT_WRITE_TIMEOUT_S, Transport

AXES = codec.AXES
USED_COMMANDS = ("MOV", "MVR", "MOV?", "POS?", "ONT?", "#5", "#7", "#24", "HLT", "FRF", "FRF?")
USED_COMMANDS += ("SVO", "SVO?", "VLS", "VLS?", "SPI", "SPI?", "TMN?", "TMX?")


class Pose(NamedTuple):
    """Platform pose: X Y Z in mm, U V W in degrees (PI's rotation order U, V, W)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    u: float = 0.0
    v: float = 0.0
    w: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dict(zip(AXES, self, strict=True))


class WorkspaceError(HexapodError, ValueError):
    """A target outside the workspace; names the axis, the value and the limit it breaks."""

    def __init__(self, axis: str, value: float, limit: float, side: str):
        self.axis, self.value, self.limit, self.side = axis, value, limit, side
        op = ">=" if side == "min" else "<="
        super().__init__(
            f"hexapod target {axis} = {value:.12g} outside the workspace: "
            f"must be {op} {limit:.12g} (workspace {side})"
        )


PoseLike = Pose | Sequence[float] | Mapping[str, float]


def as_axes(target: PoseLike) -> dict[str, float]:
    """Pose, 6-sequence or {axis: value} (partial) -> {axis: float} in X..W order."""
    if isinstance(target, Mapping):
        out = {}
        for ax, v in target.items():
            name = str(ax).upper()
            if name not in AXES:
                raise ValueError(f"unknown hexapod axis {ax!r}; axes are {', '.join(AXES)}")
            out[name] = float(v)
        return {ax: out[ax] for ax in AXES if ax in out}
    values = list(target)
    if len(values) != 6:
        raise ValueError(f"a pose has 6 values (X Y Z U V W), got {len(values)}")
    return {ax: float(v) for ax, v in zip(AXES, values, strict=True)}


class Hexapod:
    def __init__(
        self,
        url: str | Transport,
        *,
        connect_timeout_s: float = 3.0,
        read_timeout_s: float = 2.0,
        check_errors: bool = True,
        workspace_min: Sequence[float] = (-math.inf,) * 6,
        workspace_max: Sequence[float] = (math.inf,) * 6,
        max_velocity: float = math.inf,
        reference_timeout_s: float = 120.0,
        poll_interval_s: float = 0.02,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
        stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
    ):
        self.url = url if isinstance(url, str) else url.url
        self.client = GcsClient(
            url,
            read_timeout_s,
            check_errors,
            connect_timeout_s,
            write_timeout_s=write_timeout_s,
            stop_timeout_s=stop_timeout_s,
        )
        self.config_min = tuple(float(v) for v in workspace_min)
        self.config_max = tuple(float(v) for v in workspace_max)
        if len(self.config_min) != 6 or len(self.config_max) != 6:
            raise ValueError("workspace_min and workspace_max need 6 values (X Y Z U V W)")
        self.max_velocity = float(max_velocity)
        self.reference_timeout_s = reference_timeout_s
        self.poll_interval_s = poll_interval_s
        self._min = self.config_min
        self._max = self.config_max
        self.info: dict[str, Any] = {}
        # True while a MOV or MVR may leave; asked under the write lock that also orders #24,
        # so a move decided just before a stop never follows it (the session's stop latch)
        self.motion_gate: Callable[[], bool] | None = None

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> Hexapod:
        return cls(
            section["url"],
            connect_timeout_s=section["connect_timeout_s"],
            read_timeout_s=section["read_timeout_s"],
            check_errors=section["check_errors"],
            workspace_min=section["workspace_min"],
            workspace_max=section["workspace_max"],
            max_velocity=section["max_velocity"],
            reference_timeout_s=section["reference_timeout_s"],
            write_timeout_s=section["write_timeout_s"],
            stop_timeout_s=section["stop_timeout_s"],
        )

    # ------------------------------------------------------------------ link
    def connect(self) -> dict[str, Any]:
        self.client.open()
        return self.identify()

    def reconnect(self) -> dict[str, Any]:
        """A fresh link; identify again and re-read the travel limits."""
        return self.connect()

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> Hexapod:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def safe_to_move(self) -> bool:
        """False after a connection loss (or before connect) until reconnect() succeeds."""
        return self.client.connected

    def _q(self, name: str, *args: object) -> bytes:
        return self.client.query(codec.encode_command(name, *args))

    def _c(self, name: str, *args: object, expect: int = 0) -> None:
        self.client.command(codec.encode_command(name, *args), expect=expect)

    def identify(self) -> dict[str, Any]:
        """CSV?, *IDN?, SAI? ALL, HLP?, TMN?/TMX?; refuses a controller that is not GCS 2."""
        csv = codec.parse_float(self._q("CSV?"))
        if csv > 2.0:
            raise HexapodError(f"controller speaks GCS {csv}; this driver speaks GCS 2.0")
        idn = codec.answer_lines(self._q("*IDN?"))[0].strip()
        axes = codec.parse_words(self._q("SAI?", "ALL"))
        missing = [ax for ax in AXES if ax not in axes]
        if missing:
            raise HexapodError(f"controller {idn!r} lacks hexapod axes {missing} (SAI? = {axes})")
        commands = codec.parse_help(self._q("HLP?"))
        # kept, not enforced: the real C-887 HLP? text is unconfirmed (docs/protocols.md, Unconfirmed)
        missing_cmds = [c for c in USED_COMMANDS if c not in commands]
        self.info = {
            "csv": csv,
            "idn": idn,
            "axes": axes,
            "commands": commands,
            "missing_commands": missing_cmds,
        }
        self._read_travel()
        return dict(self.info)

    def _read_travel(self) -> None:
        tmn = codec.parse_axis_values(self._q("TMN?", *AXES), AXES)
        tmx = codec.parse_axis_values(self._q("TMX?", *AXES), AXES)
        self.info["travel_min"] = tuple(tmn[a] for a in AXES)
        self.info["travel_max"] = tuple(tmx[a] for a in AXES)
        self._min = tuple(
            max(c, t) for c, t in zip(self.config_min, self.info["travel_min"], strict=True)
        )
        self._max = tuple(
            min(c, t) for c, t in zip(self.config_max, self.info["travel_max"], strict=True)
        )

    def limits(self) -> tuple[Pose, Pose]:
        """(min, max) workspace: the configured limits intersected with TMN?/TMX?."""
        return Pose(*self._min), Pose(*self._max)

    # ------------------------------------------------------------------ checks
    def check(self, target: Mapping[str, float]) -> None:
        """WorkspaceError naming the first axis out of bounds (NaN counts as out)."""
        for i, ax in enumerate(AXES):
            if ax not in target:
                continue
            v = target[ax]
            if not v >= self._min[i]:
                raise WorkspaceError(ax, v, self._min[i], "min")
            if not v <= self._max[i]:
                raise WorkspaceError(ax, v, self._max[i], "max")

    def _require_link(self) -> None:
        if not self.safe_to_move:
            raise HexapodConnectionLost(
                f"hexapod not safe to move ({self.client.lost or 'not connected'}); reconnect() first"
            )

    # ------------------------------------------------------------------ motion
    def reference(self, timeout: float | None = None) -> None:
        """FRF for all axes, poll #7 until ready, then confirm FRF? = 1 everywhere."""
        timeout = self.reference_timeout_s if timeout is None else timeout
        self._require_link()
        self._c("FRF", *AXES)
        deadline = time.monotonic() + timeout
        while not self.is_ready():
            if time.monotonic() > deadline:
                raise HexapodError(f"referencing not finished after {timeout} s (#7 still busy)")
            time.sleep(self.poll_interval_s)
        done = codec.parse_axis_values(self._q("FRF?", *AXES), AXES, bool)
        if not all(done.values()):
            raise HexapodError(f"referencing ended but FRF? = {done}")

    def referenced(self) -> dict[str, bool]:
        return codec.parse_axis_values(self._q("FRF?", *AXES), AXES, bool)

    def is_ready(self) -> bool:
        """#7: False while the controller is busy (referencing)."""
        return codec.parse_ready(self.client.query(codec.SINGLE_CHAR["#7"], check=False))

    def servo(self, on: bool = True) -> None:
        self._c("SVO", *[x for ax in AXES for x in (ax, bool(on))])

    def servo_state(self) -> dict[str, bool]:
        return codec.parse_axis_values(self._q("SVO?", *AXES), AXES, bool)

    def move(self, target: PoseLike) -> None:
        """Absolute move (full or partial pose), checked against the workspace first."""
        axes = as_axes(target)
        self.check(axes)
        self._require_link()
        self.client.command(codec.encode_pairs("MOV", axes), gate=self.motion_gate)

    def move_relative(self, delta: PoseLike) -> None:
        """MVR, relative to the last commanded target (MOV?); the result is checked first."""
        d = as_axes(delta)
        self._require_link()
        current = self.target()._asdict()
        result = {ax: current[ax.lower()] + v for ax, v in d.items()}
        self.check(result)
        self.client.command(codec.encode_pairs("MVR", d), gate=self.motion_gate)

    def position(self) -> Pose:
        vals = codec.parse_axis_values(self._q("POS?", *AXES), AXES)
        return Pose(*(vals[a] for a in AXES))

    def target(self) -> Pose:
        vals = codec.parse_axis_values(self._q("MOV?", *AXES), AXES)
        return Pose(*(vals[a] for a in AXES))

    def moving_axes(self) -> dict[str, bool]:
        return codec.parse_mask(self.client.query(codec.SINGLE_CHAR["#5"]), AXES)

    def is_moving(self) -> bool:
        return any(self.moving_axes().values())

    def on_target(self) -> dict[str, bool]:
        return codec.parse_axis_values(self._q("ONT?", *AXES), AXES, bool)

    def wait_on_target(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            ont = self.on_target()
            if all(ont.values()):
                return
            if time.monotonic() > deadline:
                off = [a for a, v in ont.items() if not v]
                raise HexapodError(f"axes {off} not on target after {timeout} s")
            time.sleep(self.poll_interval_s)

    def set_velocity(self, v: float) -> None:
        """VLS, only when not moving and within the configured max_velocity."""
        if not 0 < v <= self.max_velocity:
            raise ValueError(
                f"hexapod velocity {v!r} out of range: must be > 0 and <= {self.max_velocity}"
            )
        if self.is_moving():
            raise HexapodError("VLS refused: the hexapod is moving (velocity is set at rest)")
        self._c("VLS", float(v))

    def velocity(self) -> float:
        return codec.parse_float(self._q("VLS?"))

    def set_pivot(self, r: float, s: float, t: float) -> None:
        """SPI R S T, only when U = V = W = 0 (the controller refuses otherwise, error 9)."""
        pos = self.position()
        tilted = {ax: v for ax, v in zip("UVW", pos[3:], strict=True) if abs(v) > 1e-9}
        if tilted:
            raise HexapodError(f"pivot can only be set at U=V=W=0; now {tilted}")
        self._c("SPI", "R", float(r), "S", float(s), "T", float(t))

    def pivot(self) -> tuple[float, float, float]:
        vals = codec.parse_axis_values(self._q("SPI?", *codec.PIVOT_AXES), codec.PIVOT_AXES)
        return vals["R"], vals["S"], vals["T"]

    def halt(self) -> None:
        """HLT: decelerate all axes; the error 10 it sets is expected and cleared."""
        self._c("HLT", expect=10)

    def stop_now(self) -> None:
        """#24 written at once, from any thread, even while another thread waits on a query or
        a write cannot leave; bounded by stop_timeout_s, else StopNotDelivered (GcsClient)."""
        self.client.stop_now()

    def error(self) -> int:
        return self.client.error()


__all__ = [
    "AXES",
    "GcsError",
    "Hexapod",
    "HexapodConnectionLost",
    "HexapodError",
    "Pose",
    "WorkspaceError",
    "as_axes",
]
