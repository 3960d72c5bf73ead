"""The whole mock rig: one World and every device mock that serves it, on loopback sockets.

The hexapod mock owns the motion; the world turns it into the tip force and the surface dip; the
Net F/T mock serves that force (plus gravity, bias, drift, noise) and the OCT mock renders that
surface, each on its own device clock (offset, drift, transport jitter from [mock]) so every
session through it exercises the stack's synchronisation. A TruthWriter records what really
happened, and the world's hidden truth as its attributes (`truth_attrs`: the `[mock]` tool,
surface and OCT latency, which differ from what the stack believes). `rig mock`, `rig session
--mock` and the `mock_rig` pytest fixture all use this.

The configuration reaches it as plain values: a mapping of the sections it reads (SECTIONS:
`[mock]`, `[tool]`, `[ftsensor]`, `[oct]`), each a mapping of key to value, as rig.config
declares and validates them. mocks/ imports only the drivers' codecs and itself, never rig: the
caller (rig/commands/mock.py, rig/testing.py) loads and validates the configuration.

    MockRig(sections, truth_path=None, host="127.0.0.1", ports=None, serial=True, can=None)
        .start() -> endpoints (the ready-line dict);  .overrides() -> config_overrides of them
        .close();  .world .hexapod .netft .oct .truth (for fault injection in tests)
    config_overrides(endpoints) -> {section: {key: value}} for Config.replace / rig.config.load
    rig.testing.MockRig adds the Config (.cfg, .config()); rig.testing.start_mock_rig and the
    `mock_rig` fixture live there too.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# the configuration sections the mock rig reads
SECTIONS = ("mock", "tool", "ftsensor", "oct")

# the ports `rig mock` serves on when none are given (a real rig's factory ports where there are)
DEFAULT_PORTS = {
    "hexapod": 50000,
    "netft_udp": 49152,
    "netft_tcp": 49151,
    "netft_http": 0,
    "oct": 50100,
}
EPHEMERAL = dict.fromkeys(DEFAULT_PORTS, 0)


def config_overrides(endpoints: Mapping[str, Any]) -> dict:
    """Config overrides that point a session at a running mock rig (its ready line)."""

    def split(hostport: str) -> tuple[str, int]:
        host, port = hostport.rsplit(":", 1)
        return host, int(port)

    out: dict[str, dict] = {}
    hx = endpoints.get("hexapod")
    if hx:
        out["hexapod"] = {"url": f"tcp://{hx['tcp']}"}
    ft = endpoints.get("netft")
    if ft:
        host, udp = split(ft["udp"])
        f = {"host": host, "udp_port": udp}
        if ft.get("tcp"):
            f["tcp_port"] = split(ft["tcp"])[1]
        if ft.get("http"):
            f["http_port"] = split(ft["http"])[1]
        out["ftsensor"] = f
    oct_ = endpoints.get("oct")
    if oct_:
        out["oct"] = {"url": f"tcp://{oct_}"}
    return out


def truth_attrs(mock: Mapping[str, Any]) -> dict[str, Any]:
    """The world's hidden truth, as the truth file's attributes (what a calibration is checked
    against): tool mass, centre of mass, sensor mounting rotation, surface, OCT latency."""
    return {
        "tool_mass_kg": float(mock["tool_mass_kg"]),
        "tool_com_mm": [float(x) for x in mock["tool_com_mm"]],
        "sensor_rotation_deg": [float(x) for x in mock["sensor_rotation_deg"]],
        "surface_z_mm": float(mock["surface_z_mm"]),
        "surface_tilt_deg": [float(x) for x in mock["surface_tilt_deg"]],
        "oct_latency_ns": int(mock["oct_latency_ns"]),
    }


class MockRig:
    """Every mock device of one simulated world; close() stops every thread and socket."""

    def __init__(
        self,
        sections: Mapping[str, Mapping[str, Any]],
        truth_path: str | Path | None = None,
        host: str = "127.0.0.1",
        ports: Mapping[str, int] | None = None,
        serial: bool = True,
        can: tuple[str, str] | None = None,
        seed: int | None = None,
    ):
        missing = [name for name in SECTIONS if name not in sections]
        if missing:
            raise ValueError(f"MockRig sections: {missing} missing (it reads {list(SECTIONS)})")
        # plain values, copied: nothing of the caller's configuration objects reaches the mocks
        self.sections: dict[str, dict[str, Any]] = {
            name: {k: copy.deepcopy(v) for k, v in sections[name].items()} for name in SECTIONS
        }
        self.truth_path = Path(truth_path) if truth_path is not None else None
        self.host = host
        self.ports = {**EPHEMERAL, **(ports or {})}
        unknown = set(self.ports) - set(DEFAULT_PORTS)
        if unknown:
            raise ValueError(f"MockRig ports {sorted(unknown)}: known are {sorted(DEFAULT_PORTS)}")
        self.serial = serial
        self.can = can
        self.seed = int(self.sections["mock"]["seed"] if seed is None else seed)
        self.truth: Any = None
        self.hexapod: Any = None
        self.world: Any = None
        self.netft: Any = None
        self.oct: Any = None
        self.endpoints: dict | None = None

    def _clock(self, i: int):
        from mocks.clock import DeviceClock

        m = self.sections["mock"]
        return DeviceClock(
            offset_ns=int(m["clock_offset_ns"][i]),
            drift_ppm=float(m["clock_drift_ppm"][i]),
            jitter_ns=int(m["jitter_ns"]),
            seed=self.seed + 101 * (i + 1),
        )

    def start(self) -> dict:
        from mocks.hexapod import HexapodMock
        from mocks.netft import NetFTMock
        from mocks.oct import OCTMock
        from mocks.truth import TruthWriter
        from mocks.world import World

        cfg, m = self.sections, self.sections["mock"]
        try:
            if self.truth_path is not None:
                self.truth_path.parent.mkdir(parents=True, exist_ok=True)
                self.truth = TruthWriter(self.truth_path, attrs=truth_attrs(m))
            self.hexapod = HexapodMock(
                host=self.host,
                tcp_port=self.ports["hexapod"],
                serial=self.serial,
                velocity=m["hexapod_velocity"],
                reference_time_s=m["reference_time_s"],
                truth=self.truth,
            )
            hx = self.hexapod.start()
            self.world = World(cfg, self.hexapod.pose_at, self.truth, seed=self.seed)
            self.world.start()
            ft = cfg["ftsensor"]
            can_kw = {}
            if self.can is not None:
                can_kw = {"can_interface": self.can[0], "can_channel": self.can[1],
                          "can_base_id": ft["can_base_id"]}  # fmt: skip
            self.netft = NetFTMock(
                host=self.host,
                udp_port=self.ports["netft_udp"],
                tcp_port=self.ports["netft_tcp"],
                http_port=self.ports["netft_http"],
                rate_hz=ft["rate_hz"],
                counts_per_force=m["netft_counts_per_force"],
                counts_per_torque=m["netft_counts_per_torque"],
                noise_n=m["netft_noise_n"],
                wrench_provider=self.world.wrench_provider,
                clock=self._clock(0),
                truth=self.truth,
                seed=self.seed + 1,
                **can_kw,
            )
            ft_ready = self.netft.start()
            o = cfg["oct"]
            self.oct = OCTMock(
                host=self.host,
                port=self.ports["oct"],
                rate_hz=m["oct_rate_hz"],
                shape=tuple(o["shape"]),
                surface_provider=self.world.surface_provider,
                clock=self._clock(1),
                truth=self.truth,
                seed=self.seed + 2,
                material=m["material"],
                fov_mm=tuple(o["fov_mm"]),
                latency_ns=int(m["oct_latency_ns"]),
                render_process=True,  # its own GIL: the other mocks' threads hold this one
            )
            oct_ready = self.oct.start()
        except BaseException:
            self.close()
            raise
        self.endpoints = {
            "ready": True,
            "hexapod": hx,
            "netft": ft_ready,
            "oct": oct_ready["tcp"],
        }
        if self.truth_path is not None:
            self.endpoints["truth"] = str(self.truth_path)
        return self.endpoints

    def overrides(self) -> dict:
        """Config overrides pointing every device at this mock rig's real endpoints."""
        if self.endpoints is None:
            raise RuntimeError("MockRig.overrides(): start() the mock rig first")
        return config_overrides(self.endpoints)

    def close(self) -> None:
        for name in ("oct", "netft", "world", "hexapod", "truth"):
            dev = getattr(self, name)
            if dev is not None:
                try:
                    dev.close()
                finally:
                    setattr(self, name, None)

    def __enter__(self) -> MockRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
