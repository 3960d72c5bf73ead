"""What each calibration prints (a rich table) and draws (a PNG), and the TOML fragment it writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from rich.table import Table


def fragment(section: str, values: dict[str, Any], note: str) -> str:
    """A `[section]` TOML fragment to merge into rig.toml, with a comment saying where from."""
    return f"# {note}\n" + tomli_w.dumps({section: values})


def write_fragment(path: Path, section: str, values: dict[str, Any], note: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(fragment(section, values, note), encoding="utf-8")
    return path


def tool_table(fit, sw) -> Table:
    t = Table(title="rig calibrate tool: out-of-contact tip force per pose (tared at reference)")
    for col in ("pose", "U", "V", "W", "before mN", "after mN", "residual mN"):
        t.add_column(col, justify="right")
    before, after = fit.extra["before_n"], fit.extra["after_n"]
    res = np.linalg.norm(fit.residual[:, :3], axis=1)
    for i, (uvw, b, a, r) in enumerate(zip(sw.uvw, before, after, res, strict=True)):
        name = f"{i} ref" if sw.is_ref[i] else str(i)
        t.add_row(name, *(f"{x:+.2f}" for x in uvw), f"{1e3 * b:.2f}", f"{1e3 * a:.2f}",
                  f"{1e3 * r:.3f}")  # fmt: skip
    return t


def tool_summary(fit, tool_before) -> Table:
    t = Table(title="rig calibrate tool: fit")
    for col in ("", "believed (\\[tool])", "fitted"):
        t.add_column(col)
    t.add_row("mass kg", f"{tool_before['mass_kg']:.5f}", f"{fit.mass_kg:.5f}")
    t.add_row("com mm", _vec(tool_before["com_mm"]), _vec(fit.com_mm))
    t.add_row("rotation deg", _vec(tool_before["sensor_rotation_deg"]), _vec(fit.rotation_deg))
    t.add_row("bias N, N*m", "", _vec(fit.bias, ".4f"))
    t.add_row("condition", "", f"{fit.condition:.1f}")
    t.add_row("residual / noise", "", f"{fit.rms_ratio:.2f} (noise of a mean "
              f"{1e3 * fit.noise[0]:.3f} mN)")  # fmt: skip
    return t


def surface_table(fit, session_before) -> Table:
    t = Table(title="rig calibrate surface")
    for col in ("point", "x mm", "y mm", "z mm", "plane residual um", "onset n"):
        t.add_column(col, justify="right")
    for i, (p, r, info) in enumerate(zip(fit.points, fit.residual_mm, fit.onsets, strict=True)):
        t.add_row(str(i), f"{p[0]:+.3f}", f"{p[1]:+.3f}", f"{p[2]:+.4f}", f"{1e3 * r:+.1f}",
                  f"{info['n']:.2f}")  # fmt: skip
    t.caption = (
        f"surface_z_mm {session_before['surface_z_mm']:g} -> {fit.surface_z_mm:.4f}; "
        f"surface_tilt_deg {list(session_before['surface_tilt_deg'])} -> "
        f"[{fit.tilt_deg[0]:.3f}, {fit.tilt_deg[1]:.3f}]"
    )
    return t


def latency_table(res) -> Table:
    t = Table(title="rig calibrate latency")
    t.add_column("")
    t.add_column("value", justify="right")
    f = res.fit
    t.add_row("lag of the volumes behind their stamps", f"{f.lag_s * 1e3:+.3f} ms")
    t.add_row("oct.latency_offset_ns", f"{res.old_offset_ns} -> {res.new_offset_ns}")
    t.add_row("signal explained at lag 0", f"{100 * f.r2_at_zero:.3f} %")
    t.add_row("signal explained at the lag", f"{100 * f.r2:.3f} %")
    t.add_row("volumes", str(f.n))
    return t


def _vec(v, fmt: str = ".3f") -> str:
    return "[" + ", ".join(format(float(x), fmt) for x in v) + "]"


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_tool(fit, sw, path: Path) -> Path:
    """Residual force per pose, before (the believed [tool]) and after the fit."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(8, 4))
    k = np.arange(len(sw.uvw))
    before = np.linalg.norm(fit.extra["before_residual"][:, :3], axis=1) * 1e3
    after = np.linalg.norm(fit.residual[:, :3], axis=1) * 1e3
    ax.bar(k - 0.2, before, 0.4, label="before (believed [tool])")
    ax.bar(k + 0.2, after, 0.4, label="after (fitted)")
    ax.set_xlabel("visit (the reference orientation: 0 and every few)")
    ax.set_ylabel("|residual force| (mN)")
    ax.set_title("rig calibrate tool: gravity model residual per pose")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_latency(res, path: Path) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(res.fit.lags_s * 1e3, 1 - res.fit.sse)
    ax.axvline(res.fit.lag_s * 1e3, color="k", ls="--", label=f"{res.fit.lag_s * 1e3:.2f} ms")
    ax.set_xlabel("lag of the volumes (ms)")
    ax.set_ylabel("fraction of the depth signal explained")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_surface(fit, path: Path) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5, 4))
    sc = ax.scatter(fit.points[:, 0], fit.points[:, 1], c=fit.residual_mm * 1e3)
    fig.colorbar(sc, label="plane residual (um)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def calibration_lines(calibration: dict) -> list[str]:
    """One line per calibration applied to the file (`rig session --calibrate`), its values."""
    lines = []
    for kind, values in sorted(calibration.items()):
        if not isinstance(values, dict):
            continue
        shown = ", ".join(f"{k} {_short(v)}" for k, v in values.items() if k != "date_utc")
        lines.append(f"calibration {kind} ({values.get('date_utc', '?')}): {shown}")
    return lines


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return str(v)
