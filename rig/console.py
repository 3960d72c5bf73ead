"""What the operator sees and answers at the terminal: progress bars, the summary, the prompt.

Progress(console, plan, limit_n)        a rich bar per experiment, live rates and force
summary_table(results)                  the session summary (rich Table)
report_limit(console, results, ...)     which stops happened, or that the limit was not reached
report_failures(console, failures)      what failed without stopping anything (counted)
terminal_operator(quiet, page)          the `decide(trip)` of a terminal: asks, y -> user name;
                                        with `page` (rig.control) the display page may answer
named_operator(name)                    the `decide(trip)` that clears on behalf of `name`
"""

from __future__ import annotations

import getpass
import select
import sys
from collections.abc import Callable, Sequence
from typing import Any, TextIO

from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress
from rich.table import Table

from rig import safety
from rig.plan import ExperimentPlan
from rig.procedure import ExperimentResult

Decide = Callable[[safety.Trip], "str | None"]


class Progress:
    """A rich progress bar for one experiment with live rates and force."""

    def __init__(self, console: Console, plan: ExperimentPlan, limit_n: float):
        self._p = _RichProgress(
            TextColumn(f"exp {plan.index:03d}"),
            BarColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[live]}"),
            console=console,
            transient=False,
        )
        self._limit = limit_n
        self._task = self._p.add_task("", total=plan.duration_s, live="")
        self._p.start()

    def __call__(self, elapsed_s: float, total_s: float, live: dict) -> None:
        text = (
            f"{live['volumes_per_s']:5.1f} vol/s  {live['wrench_per_s']:5.0f} wrench/s  "
            f"F {live['force_n']:.3f} N (peak {live['peak_n']:.3f} / limit {self._limit:g})"
        )
        self._p.update(self._task, completed=min(elapsed_s, total_s), live=text)

    def close(self) -> None:
        self._p.stop()


class PlainProgress:
    """Off a terminal (a file, a CI log): a whole line every EVERY_S and one at the end, where
    a progress bar would be redrawn in place and cut to the log's width."""

    EVERY_S = 2.0

    def __init__(self, console: Console, plan: ExperimentPlan, limit_n: float):
        self._console, self._index, self._limit = console, plan.index, limit_n
        self._next = 0.0
        self._last = ""

    def __call__(self, elapsed_s: float, total_s: float, live: dict) -> None:
        self._last = (
            f"exp {self._index:03d} {min(elapsed_s, total_s):5.1f}/{total_s:g} s  "
            f"{live['volumes_per_s']:5.1f} vol/s  {live['wrench_per_s']:5.0f} wrench/s  "
            f"F {live['force_n']:.3f} N (peak {live['peak_n']:.3f} / limit {self._limit:g})"
        )
        if elapsed_s >= self._next:
            self._next = elapsed_s + self.EVERY_S
            self._console.print(self._last, markup=False)

    def close(self) -> None:
        if self._last:
            self._console.print(self._last, markup=False)


def summary_table(results: Sequence[ExperimentResult], limit_n: float | None = None) -> Table:
    t = Table(title="session summary")
    estimated = any(r.estimates for r in results)
    cols = ("exp", "file", "volumes", "wrench", *(("estimates",) if estimated else ()), "drops",
            "gaps", "peak N", "status")  # fmt: skip
    for col in cols:
        t.add_column(col, justify="right" if col not in ("file", "status") else "left")
    for r in results:
        style = (
            "red"
            if r.status.startswith("aborted")
            else ("yellow" if r.status.startswith("stopped") else None)
        )
        t.add_row(
            f"{r.index:03d}",
            r.path.name if r.path else "-",
            str(r.volumes),
            str(r.wrenches),
            *((str(r.estimates),) if estimated else ()),
            str(r.drops),
            str(r.gaps),
            f"{r.peak_n:.3f}",
            r.status,
            style=style,
        )
    return t


def report_limit(
    console: Console, results: Sequence[ExperimentResult], limit: float, sensor: bool = True
) -> None:
    for r in results:
        if r.trip is not None and r.trip.cause in safety.ESTIMATE_CAUSES:
            console.print(
                f"estimate-based stop in experiment {r.index:03d}: {r.trip.cause}: "
                f"{r.trip.detail}; #24 sent, trajectory aborted, event and status recorded",
                markup=False,
            )
    doubted = [r for r in results if r.trip is not None and r.trip.cause in DOUBTING_CAUSES]
    for r in doubted:
        console.print(
            f"the force reading was doubted in experiment {r.index:03d}: {r.trip.cause}: "
            f"{r.trip.detail}; #24 sent; its force labels are not to be trusted",
            markup=False,
        )
    stops = [r for r in results if r.status == f"stopped: {safety.FORCE_LIMIT}"]
    if not sensor:
        console.print("no force sensor: the session was protected by the estimator alone")
    elif doubted:
        console.print(
            f"the force limit ({limit:g} N) was not reached by readings that were doubted"
        )
    elif stops:
        for r in stops:
            detail = r.trip.detail if r.trip else ""
            console.print(
                f"force-limit stop in experiment {r.index:03d}: {detail}; #24 sent, "
                "trajectory aborted, event and status recorded",
                markup=False,
            )
    elif results:
        peak = max(r.peak_n for r in results)
        console.print(f"the force limit ({limit:g} N) was not reached (peak {peak:.3f} N)")


# stops that say the force reading may be wrong: "not reached" would vouch for it
DOUBTING_CAUSES = (safety.SENSOR_REZEROED, safety.IMPLAUSIBLE_FORCE, safety.DEPTH_LIMIT,
                   safety.ESTIMATE_DISAGREES)  # fmt: skip


def report_sensor_link(console: Console, results: Sequence[ExperimentResult]) -> None:
    """What reached the force sensor's socket besides the box's records: datagrams from another
    source and ICMP refusals, summed over the experiments (each file has its own counts)."""
    totals = {"foreign": 0, "refused": 0}
    for r in results:
        sensor = r.counters.get("devices", {}).get("ftsensor", {})
        for k in totals:
            v = sensor.get(k, 0)
            totals[k] += int(v) if isinstance(v, int) else 0
    if any(totals.values()):
        console.print(
            f"force sensor link: {totals['foreign']} datagrams from another source dropped, "
            f"{totals['refused']} ICMP refusals (port unreachable) counted; see docs/threat-model.md",
            markup=False,
        )


def report_failures(console: Console, failures: Sequence[str], shown: int = 5) -> None:
    """Failures that did not stop the session (a bus event not published, a close that failed):
    counted, and the first few named."""
    if not failures:
        return
    console.print(f"failures that did not stop the session: {len(failures)}", markup=False)
    for line in failures[:shown]:
        console.print(f"  {line}", markup=False)
    if len(failures) > shown:
        console.print(f"  ... and {len(failures) - shown} more", markup=False)


def named_operator(name: str) -> Decide:
    """Clears every stop on behalf of `name` (unattended scripted runs, the mock operator)."""
    return lambda trip: name


def never_clear(trip: safety.Trip) -> str | None:
    """No operator: the latch stays set and the session ends where it stopped."""
    return None


PROMPT = "Latch set. Clear it, retract and go on? [y/N] "


def terminal_operator(quiet: bool = False, page: Any = None, stdin: TextIO | None = None) -> Decide:
    """At a terminal, asks whether to clear the latch; the answer "y" clears it as the logged-in
    user. Without a terminal (or quiet) nobody is asked and the latch stays set.

    `page` (a rig.control.ControlEndpoint) lets the display page answer the same question while
    it is asked (its clear sits behind a confirmation that names the cause); the first answer,
    terminal or page, wins. Without a terminal the page is not asked either: clearing stays a
    deliberate act of someone at the rig."""

    def decide(trip: safety.Trip) -> str | None:
        inp = sys.stdin if stdin is None else stdin
        if quiet or not inp.isatty():
            return None
        if page is None:
            answer = input(PROMPT).strip().lower()
            return getpass.getuser() if answer in ("y", "yes") else None
        return _terminal_or_page(trip, page, inp)

    return decide


def _terminal_or_page(trip: safety.Trip, page: Any, inp: TextIO, poll_s: float = 0.2) -> str | None:
    """The terminal prompt and the page's clear at once: whichever answers first."""
    with page.offer_clear(trip) as offer:
        print(f"{PROMPT}(or Clear on the display page) ", end="", flush=True)
        while True:
            operator = offer.wait(0)
            if operator is not None:
                print(f"\ncleared from the display page by {operator}", flush=True)
                return operator
            ready, _, _ = select.select([inp], [], [], poll_s)
            if ready:
                line = inp.readline()
                return getpass.getuser() if line.strip().lower() in ("y", "yes") else None
