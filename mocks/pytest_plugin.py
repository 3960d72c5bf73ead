"""pytest plugin: a `mock_rig` fixture with the whole mock rig on ephemeral loopback ports.

    def test_my_pipeline(mock_rig):
        cfg = mock_rig.config()          # rig.config.Config pointing at the mock's endpoints
        mock_rig.endpoints               # the `rig mock` ready line, as a dict
        mock_rig.truth_path              # the truth file (closed and complete after the test)
        mock_rig.netft.set_faults(stall_ms=300)   # device mocks for fault injection

Configure it per test with a marker, or with indirect parametrisation (which also works before
the plugin is registered, e.g. with `pytest_plugins` in a test module):

    @pytest.mark.mock_rig(overrides={"mock": {"material": "tissue"}}, serial=False, truth=True)
    @pytest.mark.parametrize("mock_rig", [{"overrides": {...}}], indirect=True)

Enable it with `pytest_plugins = ["mocks.pytest_plugin"]` in a test module or conftest.py (the
installed package also registers it as a pytest11 entry point). See docs/mock-rig.md.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from mocks.rig import MockRig, start_mock_rig


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "mock_rig(overrides=None, serial=False, truth=True, seed=None): configure the mock_rig "
        "fixture (config overrides by section, RS-232 pty, truth file, world seed)",
    )


@pytest.fixture
def mock_rig(request: pytest.FixtureRequest, tmp_path) -> Iterator[MockRig]:
    """The whole mock rig (hexapod, Net F/T, OCT, world, truth) on ephemeral loopback ports."""
    marker = request.node.get_closest_marker("mock_rig")
    kw = dict(marker.kwargs) if marker else {}
    kw.update(getattr(request, "param", None) or {})
    rig = start_mock_rig(tmp_path, **kw)
    try:
        yield rig
    finally:
        rig.close()
