"""The `[mock]` section of rig.toml: the simulated world, and the truth the stack must not read.

Kept apart from rig/settings.py (which imports it, and lists it in the same place) so that each
module stays short. The tool, surface and OCT latency keys here are the mock's hidden truth: by
default they differ from the stack's `[tool]`, `[session]` and `[oct]` defaults by realistic
errors (15 % mass, 3 mm centre of mass, 1.5 deg mounting rotation, 0.3 mm surface height, 1 deg
tilt, 4 ms OCT latency), so an uncalibrated stack shows the errors a real one would and a
calibration (`rig calibrate`) can be checked against values it could not have read.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.rules import DAY_NS, between, host, length, non_negative, one_of, positive
from rig.settings_base import SectionBase, setting


@dataclass(frozen=True, eq=False)
class Mock(SectionBase):
    """The simulated world of the mock rig (`rig mock`, `rig session --mock`, the fixture)."""

    host: str = setting("127.0.0.1", "address the mock servers bind", rule=host())
    seed: int = setting(1, "the world's random seed", rule=between(0, (1 << 32) - 1))
    material: str = setting("phantom", '"phantom" or "tissue"', rule=one_of("phantom", "tissue"))
    surface_z_mm: float = setting(
        -12.3, "true platform Z at which the tip touches the surface (untilted); the stack "
        "expects session.surface_z_mm", "mm", between(-100, 100),
    )  # fmt: skip
    surface_tilt_deg: list[float] = setting(
        [0.8, -0.6], "true surface normal tilt about X, then Y (the stack: session."
        "surface_tilt_deg)", "deg", length(2, between(-45, 45)),
    )  # fmt: skip
    tool_mass_kg: float = setting(
        0.0138, "true tool mass below the sensor (the stack believes tool.mass_kg)", "kg",
        non_negative(10),
    )  # fmt: skip
    tool_com_mm: list[float] = setting(
        [1.0, -2.0, -20.0], "true tool centre of mass, sensor coordinates (the stack: "
        "tool.com_mm)", "mm", length(3, between(-500, 500)),
    )  # fmt: skip
    sensor_rotation_deg: list[float] = setting(
        [1.0, -0.8, 0.8], "true sensor mounting rotation U V W (the stack: tool."
        "sensor_rotation_deg)", "deg", length(3, between(-180, 180)),
    )  # fmt: skip
    oct_latency_ns: int = setting(
        4000000, "true OCT latency: a volume shows the tissue this long before its device "
        "timestamp says (corrected by oct.latency_offset_ns = -this)", "ns",
        between(0, 100_000_000),
    )  # fmt: skip
    clock_offset_ns: list[int] = setting(
        [1500000000, -800000000],
        "Net F/T, OCT device clocks against the host",
        "ns",
        length(2, between(-DAY_NS, DAY_NS)),
    )
    clock_drift_ppm: list[float] = setting(
        [100.0, -100.0], "Net F/T, OCT device clock drift", "ppm", length(2, between(-1000, 1000))
    )
    jitter_ns: int = setting(1000000, "transport jitter, +-", "ns", non_negative(100_000_000))
    hexapod_velocity: float = setting(10.0, "mock VLS at power-up", "mm/s", positive(50))
    reference_time_s: float = setting(0.5, "time the mock takes to reference", "s",
                                      non_negative(600))  # fmt: skip
    netft_noise_n: float = setting(0.003, "sensor noise, per force axis", "N", non_negative(10))
    netft_counts_per_force: int = setting(
        1000000, "counts per N the mock box serves", "counts", positive()
    )
    netft_counts_per_torque: int = setting(
        1000000, "counts per N-m the mock box serves", "counts", positive()
    )
    oct_rate_hz: float = setting(60.0, "mock OCT volume rate", "Hz", positive(10000))
    world_rate_hz: float = setting(
        1000.0, "the world's integration (and truth /tip) rate, >= 1 kHz", "Hz",
        between(1000, 20000),
    )  # fmt: skip
    netft_drift_n: float = setting(
        0.001, "slow sensor drift amplitude per force axis (periods 2-10 min)", "N",
        non_negative(1),
    )  # fmt: skip


# the `[mock]` keys that hold the world's hidden truth, and the stack's key each one shadows
TRUTH_KEYS: dict[str, str] = {
    "tool_mass_kg": "tool.mass_kg",
    "tool_com_mm": "tool.com_mm",
    "sensor_rotation_deg": "tool.sensor_rotation_deg",
    "surface_z_mm": "session.surface_z_mm",
    "surface_tilt_deg": "session.surface_tilt_deg",
    "oct_latency_ns": "oct.latency_offset_ns",
}
