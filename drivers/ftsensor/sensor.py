"""ForceSensor: the one face of the Net F/T for the rest of the stack, whichever transport."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

from . import calibration as _cal
from .calibration import Calibration
from .codec import decode_status
from .stream import FTSensorError, WrenchSample


class ForceSensor:
    """A Net F/T over "udp" (RDT) or "can"; context manager (closes on exit).

    The face of its transport's client, a drivers.source.StreamSource (`source`): the lifecycle,
    listeners, queue (drop_newest), iteration and counters are the contract's.
    calibration: a Calibration, or None to read it as `calibration_source` says ("tcp", "http"
    or "config", see drivers.ftsensor.calibration.load). Listeners run in the receive thread.
    """

    def __init__(
        self,
        transport: str = "udp",
        *,
        host: str = "127.0.0.1",
        udp_port: int = 49152,
        tcp_port: int = 49151,
        http_port: int = 80,
        calibration: Calibration | None = None,
        calibration_source: str = "tcp",
        counts_per_force: float = 1e6,
        counts_per_torque: float = 1e6,
        force_unit: str = "N",
        torque_unit: str = "N-m",
        rate_hz: float = 500.0,
        mode: str = "realtime",
        sample_count: int = 0,
        queue_size: int = 20000,
        rcvbuf_bytes: int = 4 << 20,
        start_retries: int = 10,
        start_retry_timeout_s: float = 0.1,
        stale_periods: int = 25,
        max_sequence_jump_s: float = 1.0,
        sequence_faults_stop: int = 3,
        can_interface: str = "socketcan",
        can_channel: str = "can0",
        can_bitrate: int | None = 500000,
        can_base_id: int = 1,
        can_data: str = "long",
        can_bus=None,
        scale_factors=(1, 1, 1, 1, 1, 1),
    ):
        if transport not in ("udp", "can"):
            raise ValueError(f"ftsensor.transport = {transport!r}: must be 'udp' or 'can'")
        if calibration is None:
            calibration = _cal.load(
                {
                    "calibration": calibration_source,
                    "host": host,
                    "tcp_port": tcp_port,
                    "http_port": http_port,
                    "counts_per_force": counts_per_force,
                    "counts_per_torque": counts_per_torque,
                    "force_unit": force_unit,
                    "torque_unit": torque_unit,
                    "scale_factors": tuple(scale_factors),
                }
            )
        self.calibration = calibration
        self.transport = transport
        self.rate_hz = float(rate_hz)
        if transport == "udp":
            from .udp import RDTClient

            self._client = RDTClient(
                host,
                udp_port,
                calibration=calibration,
                rate_hz=rate_hz,
                mode=mode,
                sample_count=sample_count,
                queue_size=queue_size,
                rcvbuf_bytes=rcvbuf_bytes,
                start_retries=start_retries,
                start_retry_timeout_s=start_retry_timeout_s,
                stale_periods=stale_periods,
                max_sequence_jump_s=max_sequence_jump_s,
                sequence_faults_stop=sequence_faults_stop,
            )
        else:
            from .can_client import CANClient

            self._client = CANClient(
                calibration=calibration,
                interface=can_interface,
                channel=can_channel,
                bitrate=can_bitrate,
                base_id=can_base_id,
                data=can_data,
                rate_hz=rate_hz,
                queue_size=queue_size,
                stale_periods=stale_periods,
                bus=can_bus,
                max_sequence_jump_s=max_sequence_jump_s,
                sequence_faults_stop=sequence_faults_stop,
            )
        self._delivery = self.source = self._client

    @classmethod
    def from_config(
        cls, section: Mapping[str, Any], *, stale_periods: int, **overrides
    ) -> ForceSensor:
        """From the full, validated [ftsensor] section (every key present; a typed section or a
        plain dict) and the stall period (`[safety] wrench_stale_periods`: the one stale setting
        of the wrench stream, also the sequence-fault window); keyword overrides win (e.g.
        can_bus)."""
        s = section
        kw = {
            "transport": s["transport"],
            "host": s["host"],
            "udp_port": s["udp_port"],
            "tcp_port": s["tcp_port"],
            "http_port": s["http_port"],
            "calibration_source": s["calibration"],
            "counts_per_force": s["counts_per_force"],
            "counts_per_torque": s["counts_per_torque"],
            "force_unit": s["force_unit"],
            "torque_unit": s["torque_unit"],
            "rate_hz": s["rate_hz"],
            "mode": s["mode"],
            "queue_size": s["queue_size"],
            "rcvbuf_bytes": s["rcvbuf_bytes"],
            "start_retries": s["start_retries"],
            "start_retry_timeout_s": s["start_retry_timeout_s"],
            "stale_periods": stale_periods,
            "max_sequence_jump_s": s["max_sequence_jump_s"],
            "sequence_faults_stop": s["sequence_faults_stop"],
            "can_interface": s["can_interface"],
            "can_channel": s["can_channel"],
            "can_bitrate": s["can_bitrate"],
            "can_base_id": s["can_base_id"],
            "can_data": s["can_data"],
            "scale_factors": s["scale_factors"],
        }
        kw.update(overrides)
        return cls(**kw)

    # --- the face --------------------------------------------------------------------------

    def __enter__(self) -> ForceSensor:
        return self.open()

    def open(self) -> ForceSensor:
        """The transport is opened on construction (socket bound, bus open): nothing more."""
        self._client.open()
        return self

    @property
    def running(self) -> bool:
        return self._client.running

    def __iter__(self) -> Iterator[WrenchSample]:
        """Samples until stopped and drained; an unstarted sensor is started first."""
        return iter(self._client)

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        self._client.start()

    def stop(self) -> None:
        self._client.stop()

    def bias(self) -> None:
        """The box's own bias (RDT 0x0042 / CAN 0x04): zero at the current load."""
        self._client.bias()

    def clear_latch(self) -> None:
        self._client.clear_latch()

    def close(self) -> None:
        self._client.close()

    def get(self, timeout: float | None = None) -> WrenchSample | None:
        return self._delivery.get(timeout)

    def drain(self) -> list[WrenchSample]:
        return self._delivery.drain()

    def add_listener(self, fn: Callable[[WrenchSample], None]) -> None:
        """fn(sample) runs in the receive thread for each sample, before it is queued."""
        self._client.add_listener(fn)

    def add_stall_listener(self, fn: Callable[[dict], None]) -> None:
        """fn(info) runs in the receive thread when a stall opens ("stall") and ends ("resumed")."""
        self._client.add_stall_listener(fn)

    def add_fault_listener(self, fn: Callable[[dict], None]) -> None:
        """fn(info) runs in the receive thread for each stream fault: kind "sequence" (an
        implausible rdt_sequence / CAN sample number, never handed on; `stop` True when
        `sequence_faults_stop` of them came within the stale period (the stall period, from
        `[safety] wrench_stale_periods`): the stream cannot be trusted, trip the stop) or
        "resync" (the numbering really moved and is followed again); `detail` says what came and
        what was expected."""
        self._client.add_fault_listener(fn)

    @property
    def faults(self) -> list[dict]:
        """The latest stream faults (at most 256), oldest first."""
        return list(self._delivery.faults)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(address, port) the RDT socket is bound to (None over CAN)."""
        return getattr(self._client, "local_address", None)

    @property
    def counters(self) -> dict:
        return self._client.counters

    @property
    def clock(self):
        return self._delivery.clock

    @property
    def stalls(self) -> list[dict]:
        return list(self._delivery.stalls)

    @property
    def stalled(self) -> bool:
        return self._delivery.stalled

    @property
    def status(self):
        """The latest record's status word, decoded (saturation, latch, errors, flags)."""
        return decode_status(self._delivery.last_status)

    def clock_stats(self) -> dict:
        """The de-jitter fit: offset, rate and residual."""
        return self._delivery.clock.stats()


__all__ = ["ForceSensor", "FTSensorError", "WrenchSample", "Calibration"]
