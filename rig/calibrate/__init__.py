"""Calibrations of the rig (`rig calibrate`, `rig session --calibrate`); docs/calibration.md.

motion.py   CalibrationRig: the devices and the session's safety path, workspace-checked moves
tool.py     bias, tool mass, centre of mass, sensor mounting rotation (least squares)
surface.py  surface height and tilt from force onsets at several points
latency.py  the OCT latency offset from a sine in contact (cross-correlation)
steps.py    run_calibrations(): each applied to the config and the running stack
report.py   tables, plots, the TOML fragments
"""
