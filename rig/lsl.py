"""LSL outlets for the bus: the session's streams and the estimates, for LabRecorder (docs/lsl.md).

`Bridge` subscribes to the session's bus (`[bus] endpoint`: wrench, pose, event, volume) and to the
estimator's (`[bus] estimate_endpoint`) and republishes them as Lab Streaming Layer streams
(`STREAMS`). It runs in its own thread (`start`/`stop`) or in the caller's (`run`); it is a viewer
like `rig display`: it never sits on the safety path (the latch in rig.safety stays the only stop
path), and acquisition never waits for it (the bus drops at its high-water mark, and the bridge
counts those drops as gaps).

Every sample is stamped with its header's `t_ns` / 1e9 (the de-jittered device time, on the host's
CLOCK_MONOTONIC), not with the time it was pushed: liblsl's `local_clock()` is that same clock on
Linux, which `check_clock` verifies before any outlet opens. Each stream's `desc()` carries channel
labels and units, the device, the session id and the bridge's source, so LabRecorder's XDF is
self-describing; experiment boundaries (and their numbers) are markers in `octforce-events`,
since one outlet lives for the whole session.

pylsl is an optional extra (`pip install 'octforce-rig[lsl]'`): `import_pylsl` refuses with
LslUnavailable (exit status 2) when it is missing.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

EXTRA_HINT = "needs the 'lsl' extra: pip install 'octforce-rig[lsl]'"
CLOCK_TOLERANCE_S = 1e-3
VOLUME_HWM = 16  # volumes queued for the bridge (~0.25 s at 60 Hz); older ones count as gaps
STREAM_HWM = 10_000  # wrench, pose, event and estimate messages queued (20 s of 500 Hz wrench)
POLL_MS = 100
_START = re.compile(r"experiment (\d+)(?: -> (.+))?")


class LslUnavailable(RuntimeError):
    """pylsl (the 'lsl' extra) is not installed: a configuration error."""

    exit_code = 2


class LslUsageError(ValueError):
    """A bad option of the bridge (exit status 2)."""

    exit_code = 2


def check_session_id(session_id: str) -> str:
    """The session id as rig session allows it (it lands in source_id and XPath queries)."""
    if session_id in (".", "..") or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", session_id):
        raise LslUsageError(
            f"--session-id {session_id!r}: must be 1 to 64 letters, digits, '-', '_' or '.' "
            "(as rig session's --session-id)"
        )
    return session_id


class LslClockError(RuntimeError):
    """liblsl's clock is not the stack's CLOCK_MONOTONIC: timestamps would be wrong."""

    exit_code = 2


def import_pylsl():
    try:
        import pylsl
    except ImportError:
        raise LslUnavailable(EXTRA_HINT) from None
    return pylsl


def check_clock(pylsl: Any) -> float:
    """The offset (s) of pylsl.local_clock() from time.monotonic_ns(); refused over 1 ms."""
    a = time.monotonic_ns()
    lsl_t = pylsl.local_clock()
    b = time.monotonic_ns()
    offset = lsl_t - (a + b) / 2e9
    if abs(offset) > CLOCK_TOLERANCE_S:
        raise LslClockError(
            f"pylsl.local_clock() is {offset:+.6f} s from the stack's monotonic clock (t_ns): "
            f"LSL timestamps would not be the bus's times (tolerance {CLOCK_TOLERANCE_S:g} s)"
        )
    return offset


@dataclass(frozen=True)
class StreamSpec:
    key: str  # the bus topic it comes from
    name: str
    type: str
    channels: tuple[tuple[str, str], ...]  # (label, unit)
    fmt: str  # pylsl channel format name: "double64", "string"
    device: str  # which device section of the description


def depthmap_channels(shape: tuple[int, ...]) -> tuple[tuple[str, str], ...]:
    h, w = int(shape[0]), int(shape[1])
    cells = tuple((f"d_{r:02d}_{c:02d}", "normalized") for r in range(h) for c in range(w))
    return (*cells, ("frame_index", "frames"))


def stream_specs(volume_shape: tuple[int, ...] = (32, 32, 430)) -> dict[str, StreamSpec]:
    """The streams, by bus topic (docs/lsl.md)."""
    return {
        "wrench": StreamSpec(
            "wrench", "octforce-wrench", "Force",
            (("fx", "N"), ("fy", "N"), ("fz", "N"), ("magnitude", "N"), ("ft_sequence", "count")),
            "double64", "ftsensor",
        ),
        "estimate": StreamSpec(
            "estimate", "octforce-estimate", "Force",
            (("force", "N"), ("horizon", "frames"), ("frame_index", "frames")),
            "double64", "estimator",
        ),
        "pose": StreamSpec(
            "pose", "octforce-pose", "Position",
            (("x", "mm"), ("y", "mm"), ("z", "mm"), ("u", "deg"), ("v", "deg"), ("w", "deg")),
            "double64", "hexapod",
        ),
        "event": StreamSpec(
            "event", "octforce-events", "Markers", (("marker", "text"),), "string", "session"
        ),
        "volume": StreamSpec(
            "volume", "octforce-depthmap", "OCT", depthmap_channels(volume_shape), "double64",
            "oct",
        ),
    }  # fmt: skip


def parse_idn(idn: str) -> dict[str, str]:
    """A `*IDN?` answer (manufacturer, model, serial, firmware; comma-separated) as fields."""
    parts = [p.strip() for p in str(idn).split(",")]
    keys = ("manufacturer", "model", "serial", "firmware")
    out = {k: v for k, v in zip(keys, parts, strict=False) if v}
    out["idn"] = str(idn).strip()
    return out


DEVICE_SECTIONS = ("hexapod", "ftsensor", "oct", "estimator")


def parse_devices(items: list[str]) -> dict[str, dict[str, str]]:
    """`--device SECTION.FIELD=VALUE` options as Bridge's `devices`; an `idn` is expanded."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, eq, value = item.partition("=")
        section, dot, field = key.strip().partition(".")
        if not eq or not dot or section not in DEVICE_SECTIONS or not re.fullmatch(r"\w+", field):
            raise LslUsageError(
                f"--device {item!r}: must be SECTION.FIELD=VALUE with SECTION one of "
                f"{', '.join(DEVICE_SECTIONS)} and FIELD a plain name"
            )
        fields = parse_idn(value) if field == "idn" else {field: value.strip()}
        out.setdefault(section, {}).update(fields)
    return out


def devices_from_config(cfg: Any) -> dict[str, dict[str, str]]:
    """What the configuration says about each device (the bus carries no identities)."""
    hx, ft, oc = cfg["hexapod"], cfg["ftsensor"], cfg["oct"]
    if ft["transport"] == "udp":
        where = f"udp://{ft['host']}:{ft['udp_port']}"
    else:
        where = f"can://{ft['can_interface']}/{ft['can_channel']}"
    return {
        "hexapod": {"manufacturer": "Physik Instrumente (PI)", "url": str(hx["url"])},
        "ftsensor": {
            "manufacturer": "ATI Industrial Automation",
            "model": "Net F/T",
            "url": where,
            "calibration": str(ft["calibration"]),
        },
        "oct": {"url": str(oc["url"]), "shape": "x".join(str(int(n)) for n in oc["shape"])},
        "estimator": {"url": str(cfg["bus"]["estimate_endpoint"])},
        "session": {"url": str(cfg["bus"]["endpoint"])},
    }


class Bridge:
    """The bus (and estimates) as LSL outlets; see the module docstring.

    `devices` maps a device section ("hexapod", "ftsensor", "oct", "estimator") to fields written
    into each stream's `<device>` (e.g. `{"hexapod": parse_idn(idn)}`, over what the config says).
    `forwarded[key]` counts the samples pushed per stream; `dropped()` the bus gaps and rejects.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        bus_endpoint: str | None = None,
        estimate_endpoint: str | None = None,
        session_id: str = "",
        devices: Mapping[str, Mapping[str, Any]] | None = None,
        volumes: bool = True,
        estimates: bool = True,
    ):
        self.pylsl = import_pylsl()
        self.cfg = cfg
        self.bus_endpoint = bus_endpoint or cfg["bus"]["endpoint"]
        self.estimate_endpoint = estimate_endpoint or cfg["bus"]["estimate_endpoint"]
        self.session_id = check_session_id(session_id) if session_id else ""
        self.volume_shape = tuple(int(n) for n in cfg["oct"]["shape"])
        self.specs = stream_specs(self.volume_shape)
        if not volumes:
            self.specs.pop("volume")
        if not estimates:
            self.specs.pop("estimate")
        self.devices = devices_from_config(cfg)
        for k, v in (devices or {}).items():
            self.devices.setdefault(k, {}).update({f: str(x) for f, x in v.items()})
        self.rates = {
            "wrench": float(cfg["ftsensor"]["rate_hz"]),
            "volume": float(cfg["oct"]["rate_hz"]),
        }
        self.hwm = STREAM_HWM
        self.clock_offset_s = check_clock(self.pylsl)
        self.outlets: dict[str, Any] = {}
        self.forwarded = {k: 0 for k in self.specs}
        self.skipped = {k: 0 for k in self.specs}  # messages without what the stream needs
        self.experiment: int | None = None
        self.model: str | None = None
        self.counters: dict[str, dict] = {}  # the subscribers' counters, after run()
        self.subscribers: list = []  # read only by run()'s thread (bus.connect(read=False))
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ outlets
    def stream_info(self, spec: StreamSpec):
        pylsl = self.pylsl
        rate = self.rates.get(spec.key, pylsl.IRREGULAR_RATE)
        fmt = pylsl.cf_string if spec.fmt == "string" else pylsl.cf_double64
        source = f"octforce-{self.session_id or 'session'}-{spec.key}"
        info = pylsl.StreamInfo(spec.name, spec.type, len(spec.channels), rate, fmt, source)
        desc = info.desc()
        chans = desc.append_child("channels")
        for label, unit in spec.channels:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", spec.type)
        session = desc.append_child("session")
        session.append_child_value("id", self.session_id)
        session.append_child_value(
            "experiment", "" if self.experiment is None else str(self.experiment)
        )
        session.append_child_value(
            "experiments",
            "marked in octforce-events: 'start: experiment N -> FILE', "
            "'end: experiment N: STATUS -> FILE'",
        )
        dev = desc.append_child("device")
        for field, value in self.devices.get(spec.device, {}).items():
            dev.append_child_value(field, value)
        acq = desc.append_child("acquisition")
        acq.append_child_value("software", "octforce-rig rig lsl")
        acq.append_child_value("bus_topic", spec.key)
        acq.append_child_value("timestamps", "bus header t_ns / 1e9 (CLOCK_MONOTONIC)")
        if spec.key == "wrench":
            acq.append_child_value("frame", "needle tip (fx fy fz), magnitude |tip|")
        if spec.key == "volume":
            acq.append_child_value("shape", "x".join(map(str, self.volume_shape)))
            acq.append_child_value(
                "depthmap", "argmax along depth / (n - 1), row-major (x, y): d_x_y"
            )
        if spec.key == "estimate":
            acq.append_child_value("timestamp_of", "the newest volume the estimate used")
        return info

    def open_outlets(self) -> None:
        for key, spec in self.specs.items():
            # chunk 1: each sample goes out at once; 60 s buffered per slow inlet
            self.outlets[key] = self.pylsl.StreamOutlet(self.stream_info(spec), 1, 60)

    # ------------------------------------------------------------------ forwarding
    def _push(self, key: str, values: list, t_ns: int) -> None:
        outlet = self.outlets.get(key)
        if outlet is None:
            return
        outlet.push_sample(values, float(t_ns) / 1e9)
        self.forwarded[key] += 1

    def _marker(self, text: str, t_ns: int) -> None:
        self._push("event", [text], t_ns)

    def handle(self, msg: Any) -> None:
        """One received bus message to its outlet."""
        h = msg.header
        t_ns = int(h["t_ns"])
        topic = msg.topic
        if topic == "wrench":
            tip = h.get("tip")
            if not isinstance(tip, list) or len(tip) != 3:
                self.skipped["wrench"] += 1
                return
            seq = h.get("ft_sequence")
            vals = [*(float(x) for x in tip), float(h["force_n"]), float(seq if seq else 0)]
            self._push("wrench", vals, t_ns)
        elif topic == "pose":
            a = msg.array
            if a is None or a.size != 6:
                self.skipped["pose"] += 1
                return
            self._push("pose", [float(x) for x in a.reshape(-1)], t_ns)
        elif topic == "event":
            kind, detail = str(h["kind"]), str(h.get("detail", ""))
            if kind == "start":
                m = _START.match(detail)
                if m:
                    self.experiment = int(m.group(1))
            elif kind == "end":
                self.experiment = None
            self._marker(f"{kind}: {detail}" if detail else kind, t_ns)
        elif topic == "estimate":
            model = h.get("model")
            if isinstance(model, str) and model != self.model and "event" in self.outlets:
                self.model = model
                self._marker(f"estimator: model {model}", t_ns)
            vals = [float(h["force"]), float(h["horizon"]), float(h["frame_index"])]
            self._push("estimate", vals, t_ns)
        elif topic == "volume":
            from inference.preprocess import depth_map

            a = msg.array
            if a is None or a.ndim != 3:
                self.skipped["volume"] += 1
                return
            d = depth_map(a).astype(np.float64).reshape(-1)
            self._push("volume", [*d.tolist(), float(h["frame_index"])], t_ns)

    # ------------------------------------------------------------------ running
    def _subscribers(self) -> list:
        from rig import bus

        subs = []
        main = [t for t in ("wrench", "pose", "event") if t in self.specs]
        subs.append(bus.Subscriber(self.bus_endpoint, main, hwm=self.hwm))
        if "volume" in self.specs:
            expect = {"volume": (self.volume_shape, np.uint16)}
            subs.append(
                bus.Subscriber(self.bus_endpoint, ["volume"], hwm=VOLUME_HWM, expect=expect)
            )
        if "estimate" in self.specs:
            subs.append(bus.Subscriber(self.estimate_endpoint, ["estimate"], hwm=self.hwm))
        return subs

    def run(self, stop: threading.Event | None = None) -> None:
        """Forward until `stop` (or `self.stop()`); the subscribers live in this thread."""
        import zmq

        stop = stop or self._stop
        subs = self.subscribers = self._subscribers()
        try:
            if not self.outlets:
                self.open_outlets()
            poller = zmq.Poller()
            for s in subs:
                poller.register(s.socket, zmq.POLLIN)
            self.ready.set()
            while not stop.is_set() and not self._stop.is_set():
                ready = dict(poller.poll(POLL_MS))
                for s in subs:
                    if s.socket in ready:
                        for msg in s.drain(limit=256):
                            self.handle(msg)
        finally:
            self.counters = self._merge([s.counters() for s in subs])
            for s in subs:
                s.close()

    @staticmethod
    def _merge(counters: list[dict]) -> dict[str, dict]:
        out: dict[str, dict] = {"received": {}, "gaps": {}, "rejects": {}}
        for c in counters:
            for k in out:
                for t, n in c.get(k, {}).items():
                    out[k][t] = out[k].get(t, 0) + int(n)
        out["malformed"] = {"all": sum(int(c.get("malformed", 0)) for c in counters)}
        return out

    def start(self, timeout_s: float = 10.0) -> Bridge:
        """Run in a daemon thread; returns once the outlets exist and the bus is subscribed."""

        def target():
            try:
                self.run()
            except BaseException as e:  # reported by stop(); a viewer never takes the rig down
                self.error = e
                self.ready.set()

        self._thread = threading.Thread(target=target, name="lsl-bridge", daemon=True)
        self._thread.start()
        if not self.ready.wait(timeout_s):
            raise RuntimeError(f"lsl bridge: not ready within {timeout_s:g} s")
        if self.error is not None:
            raise self.error
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.outlets.clear()  # the outlets close when their last reference goes

    def wait_bus(self, timeout_s: float) -> bool:
        """Whether the session's publisher reached the bus subscribers (a probe seen by run()'s
        thread: rig.bus.connect) within timeout_s; the publisher must be probing."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            subs = [s for s in self.subscribers if s.endpoint == self.bus_endpoint]
            if subs and all(s.probed for s in subs):
                return True
            if self.error is not None:
                raise self.error
            time.sleep(0.02)
        return False

    def wait_consumers(self, timeout_s: float, key: str = "event") -> bool:
        """Whether an LSL inlet (LabRecorder) consumes the `key` stream within timeout_s."""
        outlet = self.outlets.get(key)
        return bool(outlet is not None and outlet.wait_for_consumers(float(timeout_s)))

    def dropped(self) -> dict[str, int]:
        """Per stream: bus gaps (the publisher's HWM), rejected messages, unusable messages."""
        gaps = self.counters.get("gaps", {})
        return {k: int(gaps.get(k, 0)) + self.skipped[k] for k in self.specs}

    def summary(self) -> str:
        fw = ", ".join(f"{self.specs[k].name} {n}" for k, n in self.forwarded.items())
        dr = ", ".join(f"{self.specs[k].name} {n}" for k, n in self.dropped().items())
        bad = self.counters.get("malformed", {}).get("all", 0)
        return f"forwarded: {fw}; dropped (bus gaps): {dr}; rejected malformed: {bad}"
