"""Where the needle tip is: the tool's geometry on the hexapod's platform, PI's rotation
convention, and the surface's normal. Pure maths, shared by the procedure and its calibrations."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from recorder.transform import pi_rotation


def rotation(u: float, v: float, w: float) -> np.ndarray:
    """PI's platform rotation R = Rx(U)·Ry(V)·Rz(W), degrees."""
    return pi_rotation((u, v, w))


def surface_normal(tilt_deg: Sequence[float]) -> np.ndarray:
    """The surface's upward normal for a tilt about X, then Y (degrees; as the mock world's)."""
    return rotation(float(tilt_deg[0]), float(tilt_deg[1]), 0.0) @ np.array([0.0, 0.0, 1.0])


class ToolGeometry:
    """Where the needle tip is for a platform pose, and the pose that puts it somewhere."""

    def __init__(self, tool: Mapping[str, Any]):
        axis = np.asarray(tool["needle_axis"], float)
        self.axis = axis / np.linalg.norm(axis)
        self.sensor_offset = np.asarray(tool["sensor_offset_mm"], float)
        self.tip_platform = self.sensor_offset + float(tool["needle_length_mm"]) * self.axis

    def needle_world(self, orientation: Sequence[float]) -> np.ndarray:
        return rotation(*orientation) @ self.axis

    def tip(self, pose: Sequence[float]) -> np.ndarray:
        p = np.asarray(pose, float)
        return p[:3] + rotation(*p[3:]) @ self.tip_platform

    def pose_for_tip(self, tip_world: Sequence[float], orientation: Sequence[float]) -> np.ndarray:
        xyz = np.asarray(tip_world, float) - rotation(*orientation) @ self.tip_platform
        return np.concatenate([xyz, np.asarray(orientation, float)])
