"""The calibrations as steps: each measures, refuses what it cannot trust, and gives back the
config with its result applied (and the attributes experiment files store).

    cfg, results = run_calibrations(cfg, devices, safety, ["tool", "surface"], log, fanout)

`run_calibrations` runs on a session's open parts (`rig session --calibrate`, before the first
experiment) or on a CalibrationRig's (`rig calibrate`); what it applies takes effect at once on
the running stack: the new `[tool]` in the safety path's force chain, the new latency offset in
the OCT grabber. `results["attrs"]` maps each calibration to its attributes (values and the UTC
date), for recorder.writer's `calibration` group.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from recorder.transform import ForceChain
from rig.calibrate import tool as tool_cal
from rig.calibrate.latency import LatencyResult, calibrate_latency
from rig.calibrate.motion import CalibrationError, CalibrationRig
from rig.calibrate.surface import SurfaceFit, calibrate_surface
from rig.config import Config
from rig.devices import RigDevices
from rig.fanout import StreamFanout
from rig.procedure import Tripped
from rig.protection import SafetyPath

KINDS = ("tool", "surface", "latency")


def check_kinds(which: Sequence[str]) -> list[str]:
    bad = [w for w in which if w not in KINDS]
    if bad:
        raise CalibrationError(f"calibrate: {bad} unknown; choose from {list(KINDS)}")
    return [k for k in KINDS if k in which]  # tool first: the others use its force chain


def apply_tool(rig: CalibrationRig, tool: dict) -> Config:
    """The new [tool] in the config and in the running force chain (bias carried over)."""
    cfg = rig.cfg.replace(tool=tool)
    old = rig.safety.chain
    chain = ForceChain.from_tool(cfg["tool"])
    if old is not None:
        chain.offset = old.offset.copy()
        chain.set_pose(old._uvw)
    rig.safety.chain = chain
    if rig.safety.monitor is not None:
        rig.safety.monitor.chain = chain
    rig.new_procedure(cfg)
    return cfg


def run_tool(rig: CalibrationRig) -> tuple[tool_cal.ToolFit, tool_cal.ToolSweep]:
    cfg = rig.cfg
    seq = tool_cal.plan_sweep(rig)
    c = cfg["calibrate"]
    rig.log(
        f"calibrate tool: {len(seq)} visits ({int(c['tool_poses'])} orientations within U V W "
        f"+-{list(c['tool_range_deg'])} deg and the reference orientation), tip "
        f"{c['tool_height_mm']:g} mm above the expected surface"
    )
    sw = tool_cal.sweep(rig, seq)
    t = cfg["tool"]
    fit = tool_cal.fit_tool(sw.uvw, sw.raw, sw.noise, t["sensor_rotation_deg"], sw.hats())
    fit.extra["before_n"] = tool_cal.tip_force_per_pose(t, fit, sw)
    fit.extra["after_n"] = tool_cal.tip_force_per_pose(fit.tool_section(t), fit, sw)
    # the believed [tool]'s residual: what is left of the (drift-free) wrench after its gravity,
    # tared at the first reference visit
    before = (
        sw.raw
        - fit.extra["bias_t"]
        - tool_cal.gravity_model(t["mass_kg"], t["com_mm"], t["sensor_rotation_deg"], sw.uvw)
    )
    fit.extra["before_residual"] = before - before[0]
    tool_cal.check_fit(
        fit, float(cfg["calibrate"]["max_condition"]), float(cfg["calibrate"]["residual_ratio"]),
        float(cfg["session"]["contact_threshold_n"]),
    )  # fmt: skip
    return fit, sw


def run_surface(rig: CalibrationRig) -> SurfaceFit:
    c = rig.cfg["calibrate"]
    rig.log(
        f"calibrate surface: {int(c['surface_points'])} contact searches on a "
        f"{c['surface_radius_mm']:g} mm circle at {rig.cfg['session']['approach_speed']:g} mm/s"
    )
    return calibrate_surface(rig)


def run_latency(rig: CalibrationRig) -> LatencyResult:
    return calibrate_latency(rig)


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def run_on(rig: CalibrationRig, which: Sequence[str]) -> tuple[Config, dict[str, Any]]:
    """Each chosen calibration in turn (tool, surface, latency), each applied before the next."""
    try:
        return _run_on(rig, which)
    except Tripped:
        raise stopped(rig) from None


def _run_on(rig: CalibrationRig, which: Sequence[str]) -> tuple[Config, dict[str, Any]]:
    results: dict[str, Any] = {"attrs": {}}
    kinds = check_kinds(which)
    if kinds and rig.devices.sensor is None:
        raise CalibrationError(
            f"calibrate {', '.join(kinds)}: needs the force sensor (session.force_sensor = false)"
        )
    rig.prepare()
    for kind in kinds:
        if kind == "tool":
            fit, sw = run_tool(rig)
            cfg = apply_tool(rig, fit.tool_section(rig.cfg["tool"]))
            results["tool"] = (fit, sw)
            results["attrs"]["tool"] = {
                "date_utc": _now(), "mass_kg": fit.mass_kg, "com_mm": list(fit.com_mm),
                "sensor_rotation_deg": list(fit.rotation_deg), "condition": fit.condition,
                "residual_noise_ratio": fit.rms_ratio, "poses": len(fit.uvw),
            }  # fmt: skip
        elif kind == "surface":
            fit = run_surface(rig)
            cfg = rig.cfg.replace(session=fit.session_section())
            rig.new_procedure(cfg)
            results["surface"] = fit
            results["attrs"]["surface"] = {
                "date_utc": _now(), "surface_z_mm": fit.surface_z_mm,
                "surface_tilt_deg": list(fit.tilt_deg),
                "plane_rms_mm": float(np.sqrt(np.mean(fit.residual_mm**2))),
                "points": len(fit.points),
            }  # fmt: skip
        else:
            res = run_latency(rig)
            cfg = rig.cfg.replace(oct=res.oct_section())
            grabber = rig.devices.oct
            if hasattr(grabber, "latency_offset_ns"):
                grabber.latency_offset_ns = int(res.new_offset_ns)
            rig.new_procedure(cfg)
            results["latency"] = res
            results["attrs"]["latency"] = {
                "date_utc": _now(), "latency_offset_ns": int(res.new_offset_ns),
                "lag_ms": res.fit.lag_s * 1e3, "r2": res.fit.r2, "volumes": res.fit.n,
            }  # fmt: skip
    return rig.cfg, results


def run_calibrations(
    cfg: Config,
    devices: RigDevices,
    safety: SafetyPath,
    which: Sequence[str],
    log: Callable[[str], Any] | None = None,
    fanout: StreamFanout | None = None,
) -> tuple[Config, dict[str, Any]]:
    """The chosen calibrations on a session's open, armed parts (its fan-out carries no
    recorder meanwhile): (the config with every result applied, the results; "attrs" for the
    experiment files)."""
    if fanout is None:
        raise CalibrationError("run_calibrations: the session's StreamFanout is needed")
    rig = CalibrationRig(cfg, devices, safety, fanout, log)
    try:
        return run_on(rig, which)
    finally:
        rig.close()


def stopped(rig: CalibrationRig) -> CalibrationError:
    """The error for a calibration the safety path stopped (the latch stays set)."""
    trip = rig.safety.latch.tripped
    why = f"{trip.cause}: {trip.detail}" if trip is not None else "the latch was set"
    return CalibrationError(f"calibration stopped by the safety path ({why}); nothing written")
