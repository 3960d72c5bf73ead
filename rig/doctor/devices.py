"""`rig doctor`'s device and host checks: is each device there, and what the config says? Nothing moves.

A lab's first day is spent on questions a session cannot answer: which firmware answers, whether
the Net F/T box really streams at its rate, whether its two calibration answers agree, whether
the OCT adapter sends the configured shape. Each check here opens one device on its own (a
missing device never hides the others), reads or listens for a few seconds, and returns rows of
(device, check, measured, expected, verdict, what to do). Only queries are sent to the hexapod:
`*IDN?` and the other identification queries, `FRF?`, `TMN?`/`TMX?`, `VEL?`, `ERR?` (reading it
clears the controller's error code). No `MOV`, `FRF`, `SVO` or `VLS`.

    run_checks(cfg, seconds=3.0, out_dir="runs", estimate=None, fragments=".") -> list[Check]
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig.config import Config
from rig.doctor.rows import FAIL, OK, WARN, Check, Rows, why

RATE_TOLERANCE = 0.03  # a stream's measured rate within 3 % of the configured one
WARM_UP_S = 1.0  # a stream's first second (its start, the clock fit settling) is not measured
DRIFT_PPM_WARN = 200.0  # a crystal is tens of ppm; more says the rate setting is wrong


def run_checks(cfg: Config, seconds: float = 3.0, out_dir: str | Path = "runs",
               log: Callable[[str], Any] | None = None, estimate: Path | None = None,
               fragments: str | Path = ".") -> list[Check]:  # fmt: skip
    from rig.doctor.setup import estimator_rows, fragment_rows

    say = log or (lambda text: None)
    rows = Rows()
    for name, fn in (("hexapod", _hexapod), ("ftsensor", _ftsensor), ("oct", _oct)):
        if name == "ftsensor" and not cfg["session"]["force_sensor"]:
            rows.add("ftsensor", "present", "session.force_sensor = false", "-", WARN,
                     "no force sensor: only estimates protect the tissue")  # fmt: skip
            continue
        say(f"doctor: checking the {name}")
        try:
            fn(cfg, rows, seconds)
        except Exception as e:  # a check that breaks is a failed check, never a traceback
            rows.add(name, "checks", why(e), "no error", FAIL, "see the message")
    _host(cfg, rows, Path(out_dir))
    fragment_rows(cfg, rows, Path(fragments))
    if estimate is not None:
        say(f"doctor: checking the estimator {estimate}")
        try:
            estimator_rows(cfg, rows, Path(estimate))
        except Exception as e:
            rows.add("estimator", "checks", why(e), "no error", FAIL, "see the message")
    return list(rows)


# ------------------------------------------------------------------------------------ hexapod
def _hexapod(cfg: Config, rows: Rows, seconds: float) -> None:
    from drivers.hexapod import Hexapod

    h = cfg["hexapod"]
    hx = Hexapod.from_config(h)
    try:
        info = hx.connect()
    except Exception as e:
        rows.add("hexapod", "connect", why(e), h["url"], FAIL,
                 "is the controller on and reachable, and is hexapod.url its address?")  # fmt: skip
        return
    try:
        rows.add("hexapod", "identity", info["idn"], "a GCS 2.0 controller, axes X Y Z U V W", OK)
        missing = info.get("missing_commands") or []
        rows.add("hexapod", "commands (HLP?)", "all listed" if not missing else f"{missing} not listed",
                 "MOV POS? ONT? #5 #7 #24 HLT FRF FRF? ...", WARN if missing else OK,
                 "HLP? of a real C-887 is unconfirmed (docs/protocols.md); tell us what it lists")  # fmt: skip
        ref = hx.referenced()
        rows.add("hexapod", "referenced (FRF?)", ref, "every axis", all(ref.values()) or WARN,
                 "a session references (FRF) at its start; nothing is moved here")  # fmt: skip
        tmn, tmx = info["travel_min"], info["travel_max"]
        inside = all(t <= c for t, c in zip(tmn, h["workspace_min"], strict=True)) and all(
            c <= t for t, c in zip(tmx, h["workspace_max"], strict=True)
        )
        rows.add("hexapod", "travel (TMN?/TMX?)", f"{list(tmn)} .. {list(tmx)}",
                 f"contains [hexapod] workspace {list(h['workspace_min'])} .. "
                 f"{list(h['workspace_max'])}", inside or WARN,
                 "the stack moves within both; narrow workspace_min/max to what the controller "
                 "allows, so that no planned move is refused")  # fmt: skip
        v = hx.velocity()
        rows.add("hexapod", "velocity (VEL?)", f"{v:g} mm/s", f"<= hexapod.max_velocity "
                 f"{h['max_velocity']:g}", v <= h["max_velocity"] or WARN,
                 "a session sets its own (VLS) before it moves")  # fmt: skip
        code = hx.error()
        rows.add("hexapod", "error code (ERR?)", code, 0, code == 0,
                 f"the controller had error {code} stored (look it up in its manual); reading "
                 "it cleared it")  # fmt: skip
    finally:
        hx.close()


# ------------------------------------------------------------------------------------ Net F/T
def _ftsensor(cfg: Config, rows: Rows, seconds: float) -> None:
    from drivers.ftsensor import ForceSensor
    from drivers.ftsensor.calibration import Calibration, load
    from rig.doctor.setup import full_scale_rows

    ft = cfg["ftsensor"]
    if ft["transport"] == "udp":
        got: dict[str, Any] = {}
        for how in ("tcp", "http"):
            try:
                got[how] = load({**ft, "calibration": how})
            except Exception as e:
                got[how] = e
            c = got[how]
            used = ft["calibration"] == how
            rows.add("ftsensor", f"calibration over {how.upper()}",
                     why(c) if isinstance(c, Exception) else
                     f"{c.counts_per_force:g} counts/{c.force_unit}, "
                     f"{c.counts_per_torque:g} counts/{c.torque_unit}",
                     "readable" + (" (ftsensor.calibration uses it)" if used else ""),
                     not isinstance(c, Exception) or (WARN if not used else FAIL),
                     f"the box's {'READCALINFO port' if how == 'tcp' else 'web page'} "
                     f"({ft['host']}): check ftsensor.{how}_port")  # fmt: skip
        a, b = got["tcp"], got["http"]
        if isinstance(a, Calibration) and isinstance(b, Calibration):
            same = (a.counts_per_force, a.counts_per_torque, a.force_unit, a.torque_unit) == (
                b.counts_per_force,
                b.counts_per_torque,
                b.force_unit,
                b.torque_unit,
            )
            rows.add("ftsensor", "calibration TCP = HTTP", "the same" if same else "they differ",
                     "the same", same,
                     "the box holds two calibrations that disagree: select the sensor's own "
                     "on its web page")  # fmt: skip
        used = got.get(ft["calibration"])
        if isinstance(used, Calibration):
            full_scale_rows(used, rows)
    try:
        sensor = ForceSensor.from_config(ft, stale_periods=cfg["safety"]["wrench_stale_periods"])
    except Exception as e:
        rows.add("ftsensor", "open", why(e), f"{ft['host']} ({ft['transport']})", FAIL,
                 "is the box on and reachable, and is ftsensor.host its address?")  # fmt: skip
        return
    try:
        _stream_rows(sensor, ft, rows, seconds)
    finally:
        sensor.close()


def _stream_rows(sensor: Any, ft: Any, rows: Rows, seconds: float) -> None:
    sensor.start()
    time.sleep(WARM_UP_S)  # the start's burst and the clock fit's first records: not counted
    before, t0 = dict(sensor.counters), time.monotonic()
    time.sleep(seconds)  # a rate is measured over time: this is the measurement, not a wait
    after, elapsed = dict(sensor.counters), time.monotonic() - t0
    n = after.get("delivered", 0) - before.get("delivered", 0)
    rate = n / elapsed
    want = float(ft["rate_hz"])
    rows.add("ftsensor", "record rate", f"{rate:.1f} Hz ({n} records in {elapsed:.1f} s)",
             f"{want:g} Hz",
             abs(rate - want) <= RATE_TOLERANCE * want,
             "set the box's RDT rate to ftsensor.rate_hz (its web page), or the setting to it")  # fmt: skip
    lost = after.get("dropped", 0) - before.get("dropped", 0)
    rows.add("ftsensor", "records lost", f"{lost} of {n + lost}", 0, lost == 0,
             "a lossy link: a point-to-point cable to the box, no switch or Wi-Fi between")  # fmt: skip
    odd = sum(after.get(k, 0) - before.get(k, 0) for k in ("out_of_order", "duplicates"))
    rows.add("ftsensor", "reordered or duplicated", odd, 0, odd == 0 or WARN,
             "something between the box and this PC reorders datagrams")  # fmt: skip
    fit = sensor.clock_stats()
    rate_ns = fit.get("rate_ns_per_count")
    if rate_ns:
        ppm = (float(rate_ns) * want / 1e9 - 1.0) * 1e6
        rows.add("ftsensor", "clock drift against this host", f"{ppm:+.0f} ppm",
                 f"within +-{DRIFT_PPM_WARN:g} ppm", abs(ppm) <= DRIFT_PPM_WARN or WARN,
                 "a drift this large says the box's rate is not ftsensor.rate_hz")  # fmt: skip
    status = sensor.status
    bad = status.saturated or status.latched or status.error
    shown = f"{status.word:#010x} {list(status.flags)}" if bad else "clear"
    rows.add("ftsensor", "status word", shown, "clear", not bad,
             "the box reports a fault (saturation, a latched threshold): see its web page")  # fmt: skip


# ------------------------------------------------------------------------------------ OCT
def _oct(cfg: Config, rows: Rows, seconds: float) -> None:
    from drivers.oct import from_config

    o = cfg["oct"]
    grabber = from_config(o)
    try:
        grabber.open()
    except Exception as e:
        rows.add("oct", "connect", why(e), o["url"], FAIL,
                 "is the OCT computer's stream adapter running, and is oct.url its address?")  # fmt: skip
        return
    try:
        grabber.start()
        time.sleep(WARM_UP_S)
        warm = grabber.drain()  # the first volumes: their shape counts, not their rate
        t0 = time.monotonic()
        time.sleep(seconds)  # the rate is measured over time
        vols, elapsed = grabber.drain(), time.monotonic() - t0
        c = dict(grabber.counters)
        wrong = int(c.get("wrong_shape", 0))
        shapes = {(tuple(v.data.shape), str(v.data.dtype)) for v in warm + vols}
        rows.add("oct", "shape and dtype",
                 getattr(grabber, "last_error", None) if wrong else (shapes or "no volume"),
                 f"{tuple(o['shape'])} {getattr(grabber, 'dtype', 'uint16')}",
                 bool(warm + vols) and not wrong,
                 "set [oct] shape and dtype to what the adapter sends, or the adapter to them")  # fmt: skip
        rate, want = len(vols) / elapsed, float(o["rate_hz"])
        rows.add("oct", "volume rate", f"{rate:.1f} Hz ({len(vols)} volumes in {elapsed:.1f} s)",
                 f"{want:g} Hz", abs(rate - want) <= RATE_TOLERANCE * want,
                 "set oct.rate_hz to the device's volume rate")  # fmt: skip
        for key, what in (("corrupted", "frames with a bad CRC or header"),
                          ("dropped", "frames missing (frame_index gaps)"),
                          ("repeated", "payloads repeating the one before")):  # fmt: skip
            k = int(c.get(key, 0))
            rows.add("oct", what, k, 0, k == 0,
                     "a damaged or stalled stream between the OCT computer and this PC"
                     if key != "repeated" else "the adapter sends one picture again and again")  # fmt: skip
        fit = grabber.clock.stats() if hasattr(grabber, "clock") else {}
        res = fit.get("residual_rms_ns")
        if res is not None:
            rows.add("oct", "clock fit residual", f"{res / 1e6:.3f} ms", "< 5 ms",
                     res < 5e6 or WARN, "the adapter's send times jitter: a busy OCT computer")  # fmt: skip
    finally:
        grabber.close()


# ------------------------------------------------------------------------------------ host
def _host(cfg: Config, rows: Rows, out_dir: Path) -> None:
    from recorder.diskspace import free_bytes
    from rig.procedure import experiment_bytes

    need = experiment_bytes(cfg, 60.0, cfg["session"]["force_sensor"])
    free = free_bytes(out_dir)
    rows.add("host", f"free disk ({out_dir})", f"{free / 1e9:.1f} GB",
             f">= {need / 1e9:.1f} GB (one 60 s experiment)", free >= need,
             "free space, or record elsewhere (rig session --out)")  # fmt: skip
    for key in ("endpoint", "estimate_endpoint"):
        ep = str(cfg["bus"][key])
        if not ep.startswith("tcp://"):
            continue
        host, _, port = ep.removeprefix("tcp://").rpartition(":")
        free_port = True
        if port.isdigit() and int(port) > 0:
            with socket.socket() as s:
                try:
                    s.bind((host.strip("[]") if host != "*" else "0.0.0.0", int(port)))
                except OSError:
                    free_port = False
        rows.add("host", f"bus.{key} port", ep, "free to bind", free_port or WARN,
                 "another session or rig serve is running, or another program holds the port")  # fmt: skip
    _tool_rows(cfg, rows)


def _tool_rows(cfg: Config, rows: Rows) -> None:
    from rig import settings

    defaults = settings.defaults()["tool"]
    same = [k for k in ("mass_kg", "com_mm", "sensor_rotation_deg", "needle_length_mm")
            if cfg["tool"][k] == defaults[k]]  # fmt: skip
    rows.add("host", "[tool] measured", "defaults: " + ", ".join(same) if same else "set",
             "set for this needle", not same or WARN,
             "measure the needle; rig calibrate tool fits mass, centre of mass and rotation")  # fmt: skip
