"""The session's closing lines: what stopped it, and what the force sensor's socket saw."""

from __future__ import annotations

import io
from pathlib import Path

from rich.console import Console

from rig import safety
from rig.console import report_limit, report_sensor_link
from rig.procedure import ExperimentResult


def _printed(fn, *args) -> str:
    buf = io.StringIO()
    fn(Console(file=buf, width=300, color_system=None), *args)
    return buf.getvalue()


def _result(index: int, cause: str | None, peak: float = 0.3, sensor: dict | None = None):
    trip = None if cause is None else safety.Trip(0, cause, f"why {index}")
    status = "complete" if cause is None else f"stopped: {cause}"
    return ExperimentResult(index, Path(f"exp-{index:03d}.h5"), status, peak_n=peak, trip=trip,
                            counters={"devices": {"ftsensor": sensor or {}}})  # fmt: skip


def test_a_re_zeroed_sensor_is_never_summed_up_as_the_force_limit_not_reached():
    text = _printed(report_limit, [_result(0, None), _result(1, safety.SENSOR_REZEROED)], 1.5)
    assert "the force reading was doubted in experiment 001: force sensor re-zeroed: why 1" in text
    assert "not reached (peak" not in text  # it vouched for the labels before
    assert "not reached by readings that were doubted" in text


def test_a_clean_session_still_says_the_limit_was_not_reached_with_its_peak():
    text = _printed(report_limit, [_result(0, None, 0.72)], 1.5)
    assert "the force limit (1.5 N) was not reached (peak 0.720 N)" in text


def test_foreign_datagrams_and_refusals_reach_the_summary_summed_over_experiments():
    results = [_result(0, None, sensor={"foreign": 3, "refused": 1}),
               _result(1, None, sensor={"foreign": 2, "refused": 0})]  # fmt: skip
    text = _printed(report_sensor_link, results)
    assert "5 datagrams from another source dropped, 1 ICMP refusals" in text
    assert _printed(report_sensor_link, [_result(0, None, sensor={"foreign": 0})]) == ""


def test_a_files_calibrations_are_one_line_each_for_rig_inspect_and_the_session():
    from rig.calibrate.report import calibration_lines

    lines = calibration_lines({
        "latency": {"date_utc": "2026-12-22T10:00:00+00:00", "latency_offset_ns": -3961000,
                    "lag_ms": 3.961234, "r2": 0.9987, "volumes": 480},
        "tool": {"date_utc": "2026-12-22T09:58:00+00:00", "mass_kg": 0.0137966,
                 "com_mm": [1.0, -2.0, -20.0]},
    })  # fmt: skip
    assert lines == [
        "calibration latency (2026-12-22T10:00:00+00:00): latency_offset_ns -3961000, "
        "lag_ms 3.96123, r2 0.9987, volumes 480",
        "calibration tool (2026-12-22T09:58:00+00:00): mass_kg 0.0137966, com_mm [1, -2, -20]",
    ]
    assert calibration_lines({}) == []
