"""The mock rig with a matching configuration, and the `mock_rig` pytest fixture.

mocks/ knows nothing of rig (it imports only the drivers' codecs and itself): mocks.rig.MockRig
takes the sections it reads as plain values. This module composes the two for tests and users'
own CI: it loads and validates the configuration, hands the mocks plain copies of their sections,
and gives back a Config pointing at the mock's endpoints. The installed package registers it as a
pytest11 plugin (pyproject.toml), so `mock_rig` is available in every test suite:

    def test_my_pipeline(mock_rig):
        cfg = mock_rig.config()          # rig.config.Config pointing at the mock's endpoints
        mock_rig.cfg                     # the Config the mock rig was started with
        mock_rig.endpoints               # the `rig mock` ready line, as a dict
        mock_rig.truth_path              # the truth file (closed and complete after the test)
        mock_rig.netft.set_faults(stall_ms=300)   # device mocks for fault injection

Configure it per test with a marker, or with indirect parametrisation (which also works before
the plugin is registered, e.g. with `pytest_plugins = ["rig.testing"]` in a test module):

    @pytest.mark.mock_rig(overrides={"mock": {"material": "tissue"}}, serial=False, truth=True)
    @pytest.mark.parametrize("mock_rig", [{"overrides": {...}}], indirect=True)

See docs/mock-rig.md.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

import mocks.rig
from mocks.rig import SECTIONS, config_overrides
from rig.config import Config, load


def mock_sections(cfg: Config) -> dict[str, dict[str, Any]]:
    """The sections the mock rig reads, as plain dicts."""
    return {name: cfg[name].to_dict() for name in SECTIONS}


class MockRig(mocks.rig.MockRig):
    """mocks.rig.MockRig started from a validated Config (default: the default configuration)."""

    def __init__(self, cfg: Config | None = None, truth_path: str | Path | None = None, **kw: Any):
        self.cfg: Config = load() if cfg is None else cfg
        super().__init__(mock_sections(self.cfg), truth_path, **kw)

    def config(self) -> Config:
        """The rig config with every device pointed at this mock rig's real endpoints."""
        if self.endpoints is None:
            raise RuntimeError("MockRig.config(): start() the mock rig first")
        return self.cfg.replace(**config_overrides(self.endpoints))


def start_mock_rig(
    tmp_dir: str | Path,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    serial: bool = False,
    truth: bool = True,
    seed: int | None = None,
) -> MockRig:
    """A started MockRig (default config merged with overrides) with its truth file in tmp_dir;
    the caller closes it. The `mock_rig` fixture is this with a teardown."""
    cfg = load(overrides=overrides)
    path = (Path(tmp_dir) / "truth.h5") if truth else None
    rig = MockRig(cfg, path, host="127.0.0.1", serial=serial, seed=seed)
    rig.start()
    return rig


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "mock_rig(overrides=None, serial=False, truth=True, seed=None): configure the mock_rig "
        "fixture (config overrides by section, RS-232 pty, truth file, world seed)",
    )


@pytest.fixture
def mock_rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[MockRig]:
    """The whole mock rig (hexapod, Net F/T, OCT, world, truth) on ephemeral loopback ports."""
    marker = request.node.get_closest_marker("mock_rig")
    kw = dict(marker.kwargs) if marker else {}
    kw.update(getattr(request, "param", None) or {})
    rig = start_mock_rig(tmp_path, **kw)
    try:
        yield rig
    finally:
        rig.close()
