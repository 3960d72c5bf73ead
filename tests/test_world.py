"""The mock world's physics: contact, viscoelasticity, friction, geometry, gravity, truth at 1 kHz."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mocks.truth import TruthWriter, open_truth
from mocks.world import G, World, rotation, tool_gravity_wrench
from recorder.transform import GravityCompensation, TipTransform
from rig import config
from tests._session_helpers import BELIEVED, merged

S = 1_000_000_000  # ns


@pytest.fixture
def cfg():
    """The physics on its own: the world's hidden truth set to what the stack believes (flat
    surface at session.surface_z_mm, the [tool] mass), no drift."""
    return config.load(overrides=merged(BELIEVED, {"mock": {"netft_drift_n": 0.0}}))


def z_path(fn):
    """pose_at for a needle moving along Z only: fn(t_s) -> platform Z (mm)."""
    return lambda t: np.array([0.0, 0.0, fn(t * 1e-9), 0.0, 0.0, 0.0])


def force(world, t_s):
    t = int(t_s * S)
    world.advance_to(t)
    return float(np.linalg.norm(world.tip_force_at(t)))


def test_no_force_and_no_indentation_above_the_surface(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 + 0.5 + 0.4 * np.sin(6 * t)), t0_ns=0)
    for t in np.linspace(0, 3, 31):
        assert force(w, t) == 0.0
        assert w.indentation_at(int(t * S)) == 0.0


def test_indentation_equals_depth_past_the_surface(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 - 1.25), t0_ns=0)
    w.advance_to(S)
    assert w.indentation_at(S) == pytest.approx(1.25)


@pytest.mark.parametrize("material", ["phantom", "tissue"])
def test_force_grows_with_indentation_in_the_papers_range(cfg, material):
    z0 = cfg["mock"]["surface_z_mm"]
    c = cfg.replace(mock={"material": material})
    w = World(c, z_path(lambda t: z0 - 0.2 * t), t0_ns=0)  # 0.2 mm/s: slow
    depths = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    forces = [force(w, d / 0.2) for d in depths]
    assert all(b > a for a, b in zip(forces, forces[1:], strict=False))
    assert 0.05 <= forces[1] <= 0.5  # 1 mm
    assert 0.5 <= forces[-1] <= 1.5  # 3 mm


def test_faster_indentation_gives_a_larger_force_at_the_same_depth(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    slow = World(cfg, z_path(lambda t: z0 - 0.1 * t), t0_ns=0)
    fast = World(cfg, z_path(lambda t: z0 - 5.0 * t), t0_ns=0)
    f_slow, f_fast = force(slow, 2.0 / 0.1), force(fast, 2.0 / 5.0)
    assert f_fast > 1.15 * f_slow


def test_force_relaxes_at_a_held_depth_towards_the_relaxed_stiffness(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 - min(2.0, 10.0 * t)), t0_ns=0)  # 2 mm in 0.2 s, held
    m = w.material
    f_peak = force(w, 0.2)
    f_1s, f_20s = force(w, 1.2), force(w, 20.2)
    relaxed = m.k * m.g_inf * 2.0**m.n
    assert f_peak > f_1s > f_20s
    assert f_20s == pytest.approx(relaxed, rel=0.02)


def test_force_history_matters_loading_differs_from_unloading(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    # the same 1.5 mm depth, reached going down versus coming back up from 3 mm
    w = World(cfg, z_path(lambda t: z0 - (3.0 - abs(3.0 - 1.5 * t))), t0_ns=0)
    down, up = force(w, 1.0), force(w, 3.0)
    assert w.indentation_at(int(3.0 * S)) == pytest.approx(1.5)
    assert down > 1.2 * up


def test_friction_opposes_lateral_motion_in_contact(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, lambda t: np.array([0.5 * t * 1e-9, 0.0, z0 - 1.5, 0, 0, 0]), t0_ns=0)
    w.advance_to(2 * S)
    f = w.tip_force_at(2 * S)
    assert f[0] < 0  # moving +X, friction pulls -X (tip x = platform x = world x here)
    assert f[2] < 0  # the surface pushes back up the needle: -z of the tip frame
    assert abs(f[0]) == pytest.approx(w.material.mu * abs(f[2]), rel=0.05)


def test_tissue_is_softer_at_first_and_stiffens_below_its_layer(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    phantom = World(cfg, z_path(lambda t: z0 - 0.2 * t), t0_ns=0)
    tissue = World(
        cfg.replace(mock={"material": "tissue"}), z_path(lambda t: z0 - 0.2 * t), t0_ns=0
    )
    assert force(tissue, 5) < force(phantom, 5)  # 1 mm
    m = tissue.material
    assert tissue._spring(3.0) > 3.0**m.n  # the layer adds stiffness past layer_depth_mm


def test_unknown_material_is_refused_by_name(cfg):
    with pytest.raises(ValueError, match="mock.material = 'wood'"):
        World(cfg.to_dict() | {"mock": {**cfg["mock"].to_dict(), "material": "wood"}}, z_path(abs))


def test_rotation_follows_pi_order_x_then_y_then_z():
    u, v, w = 10.0, -20.0, 30.0
    r = rotation(u, v, w)
    assert np.allclose(r, rotation(u, 0, 0) @ rotation(0, v, 0) @ rotation(0, 0, w))
    assert np.allclose(rotation(90, 0, 0) @ [0, 1, 0], [0, 0, 1])


def test_sensor_wrench_out_of_contact_equals_tool_gravity_by_hand(cfg):
    tool = cfg["tool"]
    mg = tool["mass_kg"] * G
    c = np.asarray(tool["com_mm"]) * 1e-3
    w = tool_gravity_wrench(tool, [0, 0, 0, 90, 0, 0])  # U = 90: world -Z is sensor -Y
    assert np.allclose(w[:3], [0, -mg, 0])
    assert np.allclose(w[3:], np.cross(c, [0, -mg, 0]))
    assert w[3] == pytest.approx(-0.018 * mg)


def test_sensor_wrench_out_of_contact_is_tool_gravity_in_any_orientation(cfg):
    rng = np.random.default_rng(3)
    tool = cfg["tool"]
    mg = tool["mass_kg"] * G
    c = np.asarray(tool["com_mm"]) * 1e-3
    pose = {"p": np.zeros(6)}
    w = World(cfg, lambda t: pose["p"], t0_ns=0)
    for k in range(20):
        p = np.concatenate([rng.uniform(-5, 5, 3) + [0, 0, 5], rng.uniform(-10, 10, 3)])
        pose["p"] = p
        t = (k + 1) * S
        w.advance_to(t)
        got = w.wrench_provider(t)
        r_ws = rotation(*p[3:])  # sensor_rotation_deg is zero by default
        expect_f = r_ws.T @ [0, 0, -mg]
        assert np.allclose(got[:3], expect_f, atol=1e-12)
        assert np.linalg.norm(got[:3]) == pytest.approx(mg)
        assert np.allclose(got[3:], np.cross(c, expect_f), atol=1e-12)
        assert np.allclose(got, tool_gravity_wrench(tool, p))


def test_sensor_wrench_in_contact_is_the_tip_force_through_the_lever_arm_for_a_tilted_tool(cfg):
    c = cfg.replace(
        tool={"sensor_rotation_deg": [0.0, 0.0, 30.0]},
        mock={"sensor_rotation_deg": [0.0, 0.0, 30.0]},
    )
    z0 = c["mock"]["surface_z_mm"]
    pose = np.array([0.3, -0.2, z0 - 2.5, 4.0, -3.0, 10.0])
    w = World(c, lambda t: pose, t0_ns=0)
    w.advance_to(2 * S)
    wrench = w.wrench_provider(2 * S)
    tip = w.tip_force_at(2 * S)
    contact = wrench - tool_gravity_wrench(c["tool"], pose)
    assert np.linalg.norm(tip) > 0.3
    assert np.linalg.norm(contact[:3]) == pytest.approx(np.linalg.norm(tip))
    d = w.tool.tip_sensor_mm * 1e-3
    assert np.linalg.norm(d) == pytest.approx(c["tool"]["needle_length_mm"] * 1e-3)
    # the stack's own force chain, from the sensor wrench, gives the world's tip force
    tip_tf = TipTransform.from_tool(c["tool"])
    out = tip_tf.apply(contact)
    assert np.allclose(out[:3], tip, atol=1e-12)
    assert np.allclose(out[3:], 0, atol=1e-12)  # a pure point force at the tip: no tip torque
    # and the gravity model agrees with the stack's compensation
    grav = GravityCompensation(c["tool"]["mass_kg"], np.asarray(c["tool"]["com_mm"]) * 1e-3,
                               rotation(0.0, 0.0, 30.0))  # fmt: skip
    assert np.allclose(grav.wrench(pose[3:]), tool_gravity_wrench(c["tool"], pose), atol=1e-12)


def test_queries_between_steps_interpolate_and_later_queries_integrate_forward(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 - 1.0 * t), t0_ns=0)
    w.advance_to(2 * S)
    a, b = w.indentation_at(S), w.indentation_at(S + w.dt_ns)
    assert w.indentation_at(S + w.dt_ns // 2) == pytest.approx((a + b) / 2)
    assert w.indentation_at(3 * S) == pytest.approx(3.0)  # past the newest step: integrated
    assert w.steps == 3 * S // w.dt_ns + 1


def test_drift_is_slow_small_and_starts_at_zero(cfg):
    c = cfg.replace(mock={"netft_drift_n": 0.001})
    w = World(c, z_path(lambda t: 0.0), t0_ns=0)
    w.advance_to(0)
    assert np.allclose(w.drift_at(0), 0)
    d60 = w.drift_at(60 * S)
    assert 0 < np.abs(d60[:3]).max() <= 0.002
    assert np.abs(w.drift_at(S)[:3] - w.drift_at(0)[:3]).max() < 1e-4


def test_surface_provider_reports_the_dip_tip_position_and_roi(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, lambda t: np.array([0.4, -0.3, z0 - 1.0, 0, 0, 0]), t0_ns=0)
    w.set_roi_offset((0.1, 0.2))
    w.advance_to(S)
    s = w.surface_provider(S)
    assert type(s).__name__ == "Surface"
    assert s.indentation_mm == pytest.approx(1.0)
    assert (s.tip_x_mm, s.tip_y_mm) == pytest.approx((0.3, -0.5))
    assert s.roi_offset_mm == pytest.approx((0.1, 0.2))
    assert s.material == "phantom"


def test_running_world_records_truth_tip_at_1khz(cfg, tmp_path):
    truth = TruthWriter(tmp_path / "truth.h5")
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 - 1.0), truth=truth)
    try:
        w.start()
        time.sleep(0.4)
        f_live = w.tip_force_at(time.monotonic_ns())
    finally:
        w.close()
        truth.close()
    tr = open_truth(tmp_path / "truth.h5")
    t = tr.tip.t_ns
    assert len(t) >= 300
    assert np.all(np.diff(t) == 1_000_000)
    assert np.allclose(tr.tip.indentation, 1.0)
    assert np.linalg.norm(f_live) == pytest.approx(np.linalg.norm(tr.tip.force[-1]), rel=0.05)
    assert not w._thread


def test_a_running_world_never_asks_for_a_pose_in_the_future(cfg):
    """A future pose can still change (a later MOV): the world integrates only up to now."""
    z0 = cfg["mock"]["surface_z_mm"]
    asked = []

    def pose_at(t):
        asked.append((t, time.monotonic_ns()))
        return np.array([0.0, 0.0, z0 - 1.0, 0, 0, 0])

    w = World(cfg, pose_at)
    try:
        w.start()
        time.sleep(0.05)
        for _ in range(20):
            now = time.monotonic_ns()
            w.tip_force_at(now + 30_000_000)  # device mocks may ask ahead
            w.wrench_provider(now + 5_000_000)
            w.surface_at(now + 1_000_000_000)
            time.sleep(0.002)
    finally:
        w.close()
    assert len(asked) > 50
    assert all(t <= at for t, at in asked)


def test_a_query_past_the_newest_step_extrapolates_and_commits_nothing(cfg):
    z0 = cfg["mock"]["surface_z_mm"]
    w = World(cfg, z_path(lambda t: z0 - 1.0 * t), t0_ns=0)
    w.advance_to(2 * S)
    steps = w.steps
    half = 2 * S + w.dt_ns // 2
    assert w.indentation_at(half) == pytest.approx(2.0005)  # the ramp, half a step on
    assert w.steps == steps  # no trial step integrated or committed


def test_damping_builds_up_over_its_time_constant_instead_of_jumping(cfg):
    """A sudden change of speed in contact: the rate term follows it smoothly (no spike)."""
    z0 = cfg["mock"]["surface_z_mm"]
    t1, v = 1.0, 2.0  # hold 1.5 mm deep, then push on at 2 mm/s
    w = World(cfg, z_path(lambda t: z0 - 1.5 - v * max(0.0, t - t1)), t0_ns=0)
    m = w.material
    f0 = force(w, t1)
    jump = m.k * m.lam_s_per_mm * 1.5**m.n * v  # what an instantaneous damper would add
    f_1ms = force(w, t1 + 0.001)
    assert f_1ms - f0 < 0.25 * jump
    # after a few time constants the damping is fully there: faster is firmer at the same depth
    slow = World(cfg, z_path(lambda t: z0 - 1.5 - 0.05 * max(0.0, t - t1)), t0_ns=0)
    t_at = t1 + 0.2 / v
    f_fast = force(w, t_at)
    f_slow = force(slow, t1 + 0.2 / 0.05)
    assert f_fast - f_slow > 0.5 * m.k * m.lam_s_per_mm * 1.7**m.n * v


def test_the_true_force_is_smooth_under_streamed_hexapod_targets(cfg):
    """The hexapod mock's servo and the material's damping: no stop-and-go force ripple."""
    from mocks.hexapod.motion import MotionModel

    z0 = cfg["mock"]["surface_z_mm"]
    hx = MotionModel(reference_time_s=0.0, velocity=50.0)
    hx.start_reference(0)
    hx.move(0, {2: z0 - 1.0})  # 1 mm deep well before the streaming starts
    f_hz, amp = 0.5, 1.0
    hx.set_velocity(1.25 * 2 * np.pi * f_hz * amp)
    w = World(cfg, hx.pose_at, t0_ns=0)
    w.advance_to(S)
    rng = np.random.default_rng(1)
    for k in range(300):  # 3 s of 100 Hz MOVs with up to 2 ms of jitter, integrated causally
        t_cmd = S + k * 10_000_000 + int(rng.uniform(0, 2_000_000))
        w.advance_to(t_cmd)
        hx.move(t_cmd, {2: z0 - 1.0 - amp * (1 - np.cos(2 * np.pi * f_hz * (k + 1) * 0.01))})
    f = np.array([np.linalg.norm(w.tip_force_at(t)) for t in range(S, 4 * S, w.dt_ns)])
    assert f.max() > 0.9  # it really pressed in, 1 to 3 mm
    step = np.abs(np.diff(f)) * 1000  # mN per ms; the sine itself gives up to ~4
    # (a platform that dashes to each target and stops, with an instant damper: ~40)
    assert step.max() < 12.0 and np.percentile(step, 99) < 8.0, (
        step.max(),
        np.percentile(step, 99),
    )


def test_the_world_takes_its_tool_and_surface_from_the_mock_truth_not_from_the_stack():
    """The default [mock] truth differs from [tool]/[session]: the sensor sees the true tool."""
    c = config.load(overrides={"mock": {"netft_drift_n": 0.0}})
    m = c["mock"]
    assert m["tool_mass_kg"] != c["tool"]["mass_kg"]
    assert m["surface_z_mm"] != c["session"]["surface_z_mm"]
    pose = np.array([0.0, 0.0, 5.0, 6.0, -4.0, 3.0])
    w = World(c, lambda t: pose, t0_ns=0)
    w.advance_to(S)
    got = w.wrench_provider(S)
    r_ws = rotation(*pose[3:]) @ rotation(*m["sensor_rotation_deg"])
    f = r_ws.T @ [0, 0, -m["tool_mass_kg"] * G]
    assert np.allclose(got[:3], f, atol=1e-12)
    assert np.allclose(got[3:], np.cross(np.asarray(m["tool_com_mm"]) * 1e-3, f), atol=1e-12)
    believed = tool_gravity_wrench(c["tool"], pose)
    assert np.linalg.norm(got[:3] - believed[:3]) > 0.01  # 15 % of 0.12 N and 1.5 deg: > 10 mN
    # the surface is the true one: tilted, and 0.3 mm below the expected height
    assert w.tilt_deg == tuple(m["surface_tilt_deg"])
    assert w.surface_point[2] == pytest.approx(
        c["tool"]["sensor_offset_mm"][2] - c["tool"]["needle_length_mm"] + m["surface_z_mm"]
    )


def test_a_touch_at_a_fresh_spot_meets_relaxed_material_and_the_same_spot_remembers(cfg):
    """Out of contact and moved more than FRESH_SPOT_MM sideways: no stress history."""
    from mocks.world import FRESH_SPOT_MM

    z0 = cfg["mock"]["surface_z_mm"]

    def second_touch(x: float, first_press: bool = True) -> float:
        def pose_at(t):  # (press 2 mm for 1 s,) lift, move sideways by x, press again at 1.5 s
            s = t * 1e-9
            pressed = (first_press and 0.1 <= s < 1.0) or s >= 1.5
            return np.array([x if s >= 1.2 else 0.0, 0.0, z0 - (2.0 if pressed else -0.5), 0, 0, 0])

        return force(World(cfg, pose_at, t0_ns=0), 1.6)

    never = second_touch(2 * FRESH_SPOT_MM, first_press=False)
    fresh = second_touch(2 * FRESH_SPOT_MM)
    same = second_touch(0.0)
    assert fresh == pytest.approx(never, rel=1e-9)  # as if the first press never happened
    assert same < 0.99 * fresh  # the old spot has not recovered yet (its slow branches)
