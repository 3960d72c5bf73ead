"""The synthetic OCT volumes: speckle that belongs to the material, indentation that moves it,
tissue structure, a quantiser that never wraps; and the mock's fault switches."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mocks.oct import OCTMock, Renderer, Surface
from tests._oct_helpers import draining_client

DZ = 3.5 / 430
DX = 3.0 / 32


@pytest.fixture(scope="module")
def r():
    return Renderer(seed=11)


def bulk(v: np.ndarray, zs: np.ndarray, start: int = 4, n: int = 40) -> np.ndarray:
    """The n samples of each A-scan from `start` below the surface (speckle, above the noise)."""
    k = np.rint(zs).astype(int)[..., None] + start + np.arange(n)
    return np.take_along_axis(v.astype(np.float64), k, axis=-1)


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def test_same_surface_shows_the_same_speckle_and_fresh_noise(r):
    s = Surface(surface_depth_mm=1.0)
    a, b = r.render(s), r.render(s)
    zs, _ = r.surface_samples(s)
    assert corr(bulk(a, zs), bulk(b, zs)) > 0.95
    assert abs(corr(a[..., :60], b[..., :60])) < 0.1  # above the surface: only noise


def test_speckle_is_fixed_to_the_material_under_a_moving_region_of_interest(r):
    s0 = Surface(surface_depth_mm=1.0)
    s1 = s0._replace(roi_offset_mm=(DX, 0.0))  # one pixel along x
    far = s0._replace(roi_offset_mm=(0.8, -0.6))
    zs, _ = r.surface_samples(s0)
    a, b, c = (bulk(r.render(s), zs) for s in (s0, s1, far))
    assert corr(a[1:], b[:-1]) > 0.95  # the same material, one pixel over
    assert abs(corr(a, c)) < 0.2  # other material


def test_indentation_moves_the_material_down_under_the_tip(r):
    rest = Surface(surface_depth_mm=1.0)
    dip_mm = 0.2
    pressed = rest._replace(indentation_mm=dip_mm)
    zr, _ = r.surface_samples(rest)
    zp, dip = r.surface_samples(pressed)
    i, j = np.unravel_index(np.argmax(dip), dip.shape)
    assert abs(zp[i, j] - zr[i, j] - dip_mm / DZ) < 1.0
    col_rest = r.render(rest)[i, j].astype(float)
    col_pressed = r.render(pressed)[i, j].astype(float)
    seg = slice(int(zr[i, j]) + 4, int(zr[i, j]) + 34)  # shallow material below the resting surface
    lags = np.arange(0, 40)
    scores = [corr(col_rest[seg], col_pressed[seg.start + k : seg.stop + k]) for k in lags]
    best = lags[int(np.argmax(scores))]
    assert abs(best - dip_mm / DZ) <= 3  # shallow material follows the surface
    assert best < dip_mm / DZ + 1  # ...and never moves more than the surface


def test_far_from_the_tip_the_surface_is_not_indented(r):
    s = Surface(surface_depth_mm=1.0, indentation_mm=0.3, tip_x_mm=-1.0, tip_y_mm=-1.0)
    zs, dip = r.surface_samples(s)
    i, j = np.unravel_index(np.argmax(dip), dip.shape)
    assert (i, j) == (5, 5)  # the pixel centred nearest (-1, -1) mm
    assert dip[i, j] * DZ == pytest.approx(0.3, rel=0.02) and dip[-1, -1] < 0.01
    np.testing.assert_allclose(zs[-1, -1], 1.0 / DZ, atol=0.5)


def test_tissue_has_a_bright_subsurface_layer_the_phantom_lacks(r):
    zs, _ = r.surface_samples(Surface())
    k0, k1 = int(0.15 / DZ), int(0.27 / DZ)  # inside the band, in samples below the surface
    a0, a1 = int(0.35 / DZ), int(0.47 / DZ)  # below it
    ratios = {}
    for m in ("phantom", "tissue"):
        b = bulk(r.render(Surface(material=m)), zs, start=0, n=a1 + 1).mean(axis=(0, 1))
        ratios[m] = b[k0:k1].mean() - b[a0:a1].mean()
    assert ratios["tissue"] - ratios["phantom"] > 2000  # counts


def test_extreme_surfaces_stay_inside_uint16_without_wrapping(r):
    for s in (
        Surface(surface_depth_mm=0.0, tilt_deg=(20.0, 20.0)),
        Surface(surface_depth_mm=3.4, indentation_mm=3.0),
        Surface(surface_depth_mm=-1.0),
        Surface(material="tissue", indentation_mm=1.5, roi_offset_mm=(9.0, -9.0)),
    ):
        v = r.render(s)
        assert v.dtype == np.uint16 and v.shape == (32, 32, 430)
        assert 0 < v.min() and v.max() < 65535


def test_unknown_material_and_fault_are_refused_by_name(r):
    with pytest.raises(ValueError, match="material = 'rubber'"):
        r.render(Surface(material="rubber"))
    m = OCTMock(shape=(4, 4, 16))
    with pytest.raises(ValueError, match="fault 'explode'"):
        m.set_faults(explode=1)


def test_frames_acquired_with_no_client_are_counted_not_sent():
    m = OCTMock(shape=(4, 4, 16), rate_hz=200.0)
    m.start()
    try:
        time.sleep(0.2)
    finally:
        m.close()
    assert m.stats["no_client"] >= 10 and m.stats["sent"] == 0
    assert m.stats["frames"] >= m.stats["no_client"]


class _SentLog:
    """The truth writer's oct_sent, kept in memory."""

    def __init__(self):
        self.sent: list[tuple[int, int, int]] = []

    def oct_sent(self, t_send_ns: int, frame_index: int, t_mid_ns: int) -> None:
        self.sent.append((t_send_ns, frame_index, t_mid_ns))


def test_a_starved_sender_loses_old_frames_and_never_falls_seconds_behind():
    """Each surface takes 3 periods to compute (a host too loaded to render in time): the mock
    keeps only BACKLOG_FRAMES, so what it sends stays a few periods late, with gaps counted as
    overrun; without that bound the lag grows by 2 periods per frame, to ~0.9 s in 1.5 s."""
    from mocks.oct.server import BACKLOG_FRAMES

    rate, period_ns = 200.0, 5_000_000
    log = _SentLog()

    def slow_surface(t_ns: int) -> Surface:
        time.sleep(3 * period_ns / 1e9)
        return Surface()

    m = OCTMock(shape=(4, 4, 16), rate_hz=rate, surface_provider=slow_surface, truth=log)
    with m, draining_client(m.port):
        time.sleep(1.5)
    assert len(log.sent) >= 10, m.stats
    lag_ns = np.array([t_send - (t_mid + period_ns // 2) for t_send, _, t_mid in log.sent])
    # the frames held, the one being made, its 3-period surface and the render
    assert lag_ns.max() < (BACKLOG_FRAMES + 8) * period_ns, (lag_ns.max() / 1e6, m.stats)
    index = np.array([k for _, k, _ in log.sent])
    skipped = int(np.sum(np.diff(index) - 1))
    assert m.stats["overrun"] > len(log.sent)  # most frames could not be made in time
    # every gap is an overrun; the rest were skipped before the first frame sent or after the last
    assert skipped <= m.stats["overrun"] <= skipped + index[0] + 6


def test_the_render_process_gives_the_volumes_of_an_in_thread_renderer_and_names_a_failure():
    from mocks.oct.render_process import RenderError, RenderProcess

    shape, fov = (8, 8, 64), (3.0, 3.0, 3.5)
    rp = RenderProcess(shape, fov, seed=4, material="tissue")
    try:
        local = Renderer(shape, fov, seed=4)
        local.render(Surface(material="tissue"))  # the same first frame the child renders
        for s in (
            Surface(material="tissue"),
            Surface(indentation_mm=0.4, tip_x_mm=0.2, roi_offset_mm=(0.3, -0.2),
                    material="tissue", tilt_deg=(2.0, -1.0)),
        ):  # fmt: skip
            np.testing.assert_array_equal(rp.render(s), local.render(s))
        with pytest.raises(RenderError, match="material = 'rubber'"):
            rp.render(Surface(material="rubber"))
        assert rp.render(Surface()).shape == shape  # a refused request leaves it serving
        rp._proc.kill()
        rp._proc.wait()
        with pytest.raises(RenderError, match="died during a render: exit code -9"):
            rp.render(Surface())
    finally:
        rp.close()


def test_an_oct_mock_whose_render_process_dies_renders_in_its_own_thread_and_counts_it():
    log = _SentLog()
    m = OCTMock(shape=(4, 4, 16), rate_hz=100.0, truth=log, render_process=True)
    with m, draining_client(m.port):
        assert m._render_process is not None and m.renderer is None
        time.sleep(0.3)
        m._render_process._proc.kill()
        time.sleep(0.5)
        before = len(log.sent)
        time.sleep(0.3)
        assert len(log.sent) > before  # still sending, rendered here
    assert m.stats["render_fallbacks"] == 1 and "exit code -9" in m.render_error
    assert m._render_process is None and m.renderer is not None


def test_an_oct_mock_without_room_for_a_render_buffer_starts_rendering_in_its_own_thread(
    monkeypatch,
):
    import errno

    from mocks.oct import render_process

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(render_process.shared_memory, "SharedMemory", full)
    log = _SentLog()
    m = OCTMock(shape=(4, 4, 16), rate_hz=100.0, truth=log, render_process=True)
    with m, draining_client(m.port):
        time.sleep(0.3)
    assert m.stats["render_fallbacks"] == 1 and len(log.sent) > 5
    assert "no room for its 512 byte buffer" in m.render_error and "No space" in m.render_error
