"""Force transforms: hand-computed cases, ATI's convention, and properties (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recorder import transform as tf

angle = st.floats(-180, 180, allow_nan=False)
small = st.floats(-0.2, 0.2, allow_nan=False)
force = st.floats(-30, 30, allow_nan=False)
wrench6 = st.tuples(force, force, force, small, small, small)
uvw = st.tuples(angle, st.floats(-89, 89), angle)

TOOL = {
    "needle_axis": [0.0, 0.0, -1.0],
    "needle_length_mm": 40.0,
    "sensor_offset_mm": [0.0, 0.0, -15.0],
    "sensor_rotation_deg": [0.0, 0.0, 0.0],
    "mass_kg": 0.012,
    "com_mm": [0.0, 0.0, -18.0],
}


def test_pi_rotation_is_rx_then_ry_then_rz_about_moving_axes():
    u, v, w = 10.0, -20.0, 30.0
    expected = tf.rot_x(math.radians(u)) @ tf.rot_y(math.radians(v)) @ tf.rot_z(math.radians(w))
    assert np.allclose(tf.pi_rotation((u, v, w)), expected)
    batch = tf.pi_rotation(np.array([[u, v, w], [0.0, 0.0, 90.0]]))
    assert batch.shape == (2, 3, 3) and np.allclose(batch[0], expected)
    # 90 deg about U: the platform's y axis points along world z
    assert np.allclose(tf.pi_rotation((90, 0, 0)) @ [0, 1, 0], [0, 0, 1])


def test_ati_rotation_matches_atidaq_ttm_row_zero():
    rx, ry, rz = np.radians([12.0, -34.0, 56.0])
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry),
                              math.sin(ry), math.cos(rz), math.sin(rz))  # fmt: skip
    row0 = [cy * cz, sx * sy * cz + cx * sz, sx * sz - cx * sy * cz]
    assert np.allclose(tf.ati_rotation(12.0, -34.0, 56.0)[0], row0)


def test_tool_transform_hand_cases():
    # pure translation: F' = F, T' = T - d x F with d = (0, 0, 0.05) and F = (1, 0, 0)
    t = tf.ToolTransform.from_ati(0.0, 0.0, 0.05, 0, 0, 0)
    out = t.apply([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert np.allclose(out, [1.0, 0.0, 0.0, 0.0, -0.05, 0.0])
    # rotation of the tool axes by +90 deg about z: the sensor's x is the tool's -y
    r = tf.ToolTransform.from_ati(0, 0, 0, 0, 0, 90)
    assert np.allclose(r.apply([1.0, 0, 0, 0, 0, 0.5]), [0, -1.0, 0, 0, 0, 0.5])


def test_point_force_at_the_new_origin_has_no_torque_there():
    d = np.array([0.01, -0.02, -0.04])
    f = np.array([0.3, -0.1, 1.2])
    at_sensor = np.concatenate([f, np.cross(d, f)])  # a force applied at d
    out = tf.ToolTransform(np.eye(3), d).apply(at_sensor)
    assert np.allclose(out, np.concatenate([f, [0, 0, 0]]))


def test_counts_to_si_and_magnitude():
    si = tf.counts_to_si([[1_000_000, -2_000_000, 0, 500, 0, -1000]], 1e6, 1e3)
    assert np.allclose(si, [[1.0, -2.0, 0.0, 0.5, 0.0, -1.0]])
    assert tf.magnitude([3.0, 4.0, 12.0]) == pytest.approx(13.0)
    assert np.allclose(tf.magnitude(np.array([[3.0, 4.0, 0, 9, 9, 9]] * 2)), [5.0, 5.0])


def test_tip_frame_from_the_default_tool():
    tip = tf.TipTransform.from_tool(TOOL)
    assert np.allclose(tip.r, np.diag([1.0, -1.0, -1.0]))  # z along the needle (platform -z)
    assert np.allclose(tip.d, [0.0, 0.0, -0.040])
    # a tissue pushing 1 N up on the tip: Fz' = -1 along the needle axis, no torque at the tip
    d = tip.d
    w = np.concatenate([[0, 0, 1.0], np.cross(d, [0, 0, 1.0])])
    assert np.allclose(tip.apply(w), [0, 0, -1.0, 0, 0, 0])


def test_tip_frame_with_a_rotated_sensor_and_tilted_needle():
    tool = dict(TOOL, needle_axis=[1.0, 0.0, 0.0], sensor_rotation_deg=[0.0, 0.0, 90.0])
    tip = tf.TipTransform.from_tool(tool)
    # the needle runs along platform x = sensor -y (sensor turned +90 deg about z)
    assert np.allclose(tip.d, [0.0, -0.040, 0.0])
    assert np.allclose(tip.r @ [0.0, -1.0, 0.0], [0.0, 0.0, 1.0])  # needle axis -> tip z
    assert np.allclose(tip.r @ tip.r.T, np.eye(3)) and np.linalg.det(tip.r) == pytest.approx(1)


def test_gravity_of_the_tool_hand_case():
    g = tf.GravityCompensation(0.1, [0.0, 0.0, -0.02])
    w = g.wrench((0.0, 0.0, 0.0))
    assert np.allclose(w, [0, 0, -0.980665, 0, 0, 0])
    # tilted 90 deg about U: world down is the sensor's +y... and the lever makes a torque
    w = g.wrench((90.0, 0.0, 0.0))
    assert np.allclose(w[:3], [0, -0.980665, 0])
    assert np.allclose(w[3:], np.cross([0, 0, -0.02], [0, -0.980665, 0]))


def test_tare_removes_the_offset_but_not_the_gravity_of_another_pose():
    chain = tf.ForceChain.from_tool(TOOL)
    offset = np.array([0.05, -0.02, 0.1, 1e-3, 0.0, -2e-3])
    pose0 = (0.0, 0.0, 0.0)
    raw0 = offset + chain.gravity_wrench(pose0)
    chain.set_tare(np.tile(raw0, (10, 1)), pose0)
    assert np.allclose(chain.offset, offset)
    pose1 = (10.0, -5.0, 30.0)
    comp, tip = chain.process(offset + chain.gravity_wrench(pose1), pose1)
    assert np.allclose(comp, 0, atol=1e-12) and np.allclose(tip, 0, atol=1e-12)


def test_process_one_equals_the_vectorised_path():
    chain = tf.ForceChain.from_tool(TOOL)
    chain.set_tare(np.full((5, 6), 0.01))
    chain.set_pose((1.0, 2.0, 3.0, 4.0, -5.0, 6.0))
    w = (0.1, -0.2, 0.9, 0.01, 0.02, -0.003)
    comp, tip = chain.process(w, (4.0, -5.0, 6.0))
    c1, t1 = chain.process_one(w)
    assert np.allclose(c1, comp) and np.allclose(t1, tip)
    assert chain.tip_force_magnitude() == pytest.approx(tf.magnitude(tip))


@settings(max_examples=200, deadline=None)
@given(wrench6, st.tuples(small, small, small), st.tuples(angle, angle, angle))
def test_transform_then_inverse_is_identity(w, d, angles):
    t = tf.ToolTransform.from_ati(*d, *angles)
    back = t.inverse().apply(t.apply(w))
    assert np.allclose(back, w, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(wrench6, st.tuples(small, small, small), st.tuples(angle, angle, angle))
def test_force_magnitude_is_invariant_under_the_tool_transform(w, d, angles):
    out = tf.ToolTransform.from_ati(*d, *angles).apply(w)
    assert tf.magnitude(out) == pytest.approx(tf.magnitude(w), rel=1e-9, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    uvw,
    st.tuples(angle, st.floats(-89, 89), angle),
    st.floats(0.0, 0.5),
    st.tuples(small, small, small),
)
def test_gravity_compensation_without_contact_gives_zero_in_any_orientation(pose, mount, mass, com):
    from mocks.world import Tool

    tool = dict(TOOL, sensor_rotation_deg=list(mount), mass_kg=mass, com_mm=[c * 1e3 for c in com])
    world_tool = Tool.from_section(tool)  # the mock world's own physics of the same tool
    measured = world_tool.wrench(np.array([0, 0, 0, *pose]), np.zeros(3))
    chain = tf.ForceChain.from_tool(tool)
    comp, tip = chain.process(measured, pose)
    assert np.allclose(comp, 0, atol=1e-9)
    chain.set_pose(pose)
    c1, _ = chain.process_one(measured)
    assert np.allclose(c1, 0, atol=1e-9) and chain.tip_force_magnitude() < 1e-9


@settings(max_examples=100, deadline=None)
@given(uvw, st.tuples(force, force, force))
def test_tip_force_of_a_needle_contact_is_the_world_force_rotated(pose, f_world):
    from mocks.world import Tool

    world_tool = Tool.from_section(TOOL)
    measured = world_tool.wrench(np.array([0, 0, 0, *pose]), np.array(f_world, float))
    chain = tf.ForceChain.from_tool(TOOL)
    _, tip = chain.process(measured, pose)
    assert tf.magnitude(tip) == pytest.approx(np.linalg.norm(f_world), rel=1e-9, abs=1e-9)
    assert np.allclose(tip[3:], 0, atol=1e-9)  # a point force at the tip: no torque there
