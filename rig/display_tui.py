"""The live display in a terminal (`rig display --tui`): the same state as the web page, drawn
with rich."""

from __future__ import annotations

import io
import time
from collections.abc import Mapping
from typing import Any

from rig.display import BusFeed, DisplayState

_BLOCKS = "▁▂▃▄▅▆▇█"


def sparkline(points, t0: float, t1: float, width: int, top: float) -> str:
    """One row of block characters: the maximum force in each time bin, scaled to `top`."""
    cols = [None] * width
    span = max(t1 - t0, 1e-9)
    for t, v in points:
        i = int((t - t0) / span * width)
        if 0 <= i < width:
            cols[i] = v if cols[i] is None else max(cols[i], v)
    out = []
    for v in cols:
        if v is None:
            out.append(" ")
        else:
            k = int(min(max(v / top, 0.0), 1.0) * (len(_BLOCKS) - 1))
            out.append(_BLOCKS[k])
    return "".join(out)


LIVE_S = 2.0  # a session streams wrench at 500 Hz and volumes at 60 Hz: 2 s of nothing is none


def session_silence(snap: Mapping[str, Any]) -> str | None:
    """What to say instead of "running" when no session feeds the display: none has been seen,
    or its data stopped LIVE_S or more ago (the session ended, or it is gone)."""
    ages = [a for k, a in snap["health"]["age_s"].items() if k in ("wrench", "volume", "estimate")]
    if not ages:
        return "no session: nothing received yet"
    newest = min(ages)
    if newest >= LIVE_S:
        return f"no session: its last data is {newest:.1f} s old"
    return None


def render_tui(snap: Mapping[str, Any], width: int = 100):
    """A rich renderable of a snapshot: latch banner, force table with sparklines, health."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    latch = snap["latch"]
    quiet = session_silence(snap)
    if quiet is not None and not latch["stopped"]:
        banner = Panel(Text(quiet, style="bold yellow", justify="center"), style="yellow")
    elif latch["stopped"]:
        banner = Panel(
            Text(f"STOPPED: {latch['cause']}", style="bold white on red", justify="center"),
            style="bold red",
            title="LATCHED",
        )
    else:
        banner = Panel(Text("running (latch clear)", style="bold green", justify="center"))
    now, win = snap["now"], snap["window_s"]
    limits = snap["limits"]
    series = [
        ("measured", snap["m"], "force_limit_n", "cyan"),
        ("estimated", snap["e"], "estimate_limit_n", "yellow"),
        ("predicted", snap["p"], "predict_limit_n", "magenta"),
    ]
    vals = [v for _, pts, _, _ in series for _, v in pts]
    lims = [v for v in limits.values() if v is not None]
    top = max([0.5, *(v * 1.1 for v in vals), *(v * 1.2 for v in lims)])
    spark_w = max(10, width - 44)
    table = Table(expand=True, title=f"force (N), last {win:g} s, full scale {top:.2f} N")
    table.add_column("stream")
    table.add_column("last", justify="right")
    table.add_column("limit", justify="right")
    table.add_column("history", no_wrap=True)
    for name, pts, lk, color in series:
        last = snap["last"][name]
        lim = limits[lk]
        over = last is not None and lim is not None and last > lim
        table.add_row(
            Text(name, style=color),
            Text("-" if last is None else f"{last:.3f}", style="bold red" if over else ""),
            "-" if lim is None else f"{lim:.2f}",
            Text(sparkline(pts, now - win, now, spark_w, top), style=color),
        )
    h = snap["health"]
    lat = h["latency_ms"]
    health = Table.grid(padding=(0, 2))
    rates = ", ".join(f"{k} {v:.1f} Hz" for k, v in h["rate_hz"].items()) or "no messages yet"
    gaps = ", ".join(f"{k} {v}" for k, v in h["gaps"].items()) or "none"
    health.add_row("rates", rates)
    health.add_row("gaps", f"{gaps}; malformed {h['malformed']}")
    health.add_row(
        "estimates",
        (
            f"{h['model'] or '-'} f={h['horizon']}, latency last {lat['last']} ms "
            f"p50 {lat['p50']} ms p99 {lat['p99']} ms, skipped {h['skipped']}"
            if lat
            else "none yet"
        ),
    )
    img = h.get("image") or {}
    if img.get("count"):
        health.add_row(
            "oct image",
            f"frame {img['frame_index']}, age {img['age_s'] * 1000:.0f} ms, {img['count']} images"
            " (the pictures are on the web page)",
        )
    return Group(banner, table, Panel(health, title="stream health"))


def render_text(snap: Mapping[str, Any], width: int = 100) -> str:
    """The terminal display rendered once to plain text (tests, logs)."""
    from rich.console import Console

    console = Console(file=io.StringIO(), width=width, record=True, color_system=None)
    console.print(render_tui(snap, width))
    return console.export_text()


def run_tui(
    bus: str,
    estimates: str | None,
    limits: Mapping[str, float | None],
    window_s: float = 10.0,
    refresh_hz: float = 4.0,
    volumes: bool = False,
    oct_rate_hz: float = 60.0,
) -> None:
    """Show the display in the terminal until Ctrl-C."""
    from rich.console import Console
    from rich.live import Live

    state = DisplayState(window_s, limits, oct_rate_hz)
    feed = BusFeed(state, bus, estimates, volumes).start()
    console = Console()
    try:
        with Live(
            render_tui(state.snapshot(), console.width),
            console=console,
            refresh_per_second=refresh_hz,
            screen=False,
        ) as live:
            while True:
                time.sleep(1.0 / refresh_hz)
                live.update(render_tui(state.snapshot(), console.width))
    finally:
        feed.close()
