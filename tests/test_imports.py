"""Importing a pure codec loads no client, transport, driver, grabber, stream or thread of ours.

Each check runs in a fresh interpreter, so what an earlier import in this process loaded cannot
hide what the codec pulls in. The mocks import the codecs alone (docs/design.md): a codec that
dragged a client along would put our sockets and threads into every mock.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# our modules that own I/O or threads: none may load behind a codec
NOT_BEHIND_A_CODEC = (
    "drivers.source",
    "drivers.timing",
    "drivers.hexapod.client",
    "drivers.hexapod.driver",
    "drivers.hexapod.transport",
    "drivers.ftsensor.calibration",
    "drivers.ftsensor.can_client",
    "drivers.ftsensor.sensor",
    "drivers.ftsensor.stream",
    "drivers.ftsensor.udp",
    "drivers.oct.grabber",
    "drivers.oct.replay",
    "drivers.oct.stream",
)

# What a fresh interpreter imports: the codec's third-party and stdlib imports first (numpy, for
# the OCT codec, or the stdlib may load threading themselves), then the codec alone; it reports
# our modules loaded, and the modules the codec's own import added.
PROBE = """
import json, sys
import numpy, struct, zlib, ipaddress, math, re
before = set(sys.modules)
import {module}
ours = sorted(m for m in sys.modules if m == "drivers" or m.startswith("drivers."))
print(json.dumps({{"ours": ours, "added": sorted(set(sys.modules) - before)}}))
"""


def _probe(module: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(module=module)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    ("codec", "allowed"),
    [
        ("drivers.hexapod.codec", {"drivers.hexapod.errors"}),
        ("drivers.ftsensor.codec", set()),
        ("drivers.oct.protocol", set()),
    ],
)
def test_importing_a_codec_loads_no_client_transport_or_thread(codec, allowed):
    got = _probe(codec)
    package = codec.rsplit(".", 1)[0]
    # the codec, its package and drivers itself, and what the codec is allowed to need: nothing
    # else of ours
    assert set(got["ours"]) == {"drivers", "drivers.lazy", package, codec, *allowed}, got["ours"]
    assert not set(got["ours"]) & set(NOT_BEHIND_A_CODEC)
    # threading was not loaded by the codec's import (what the stdlib loaded earlier is theirs)
    assert "threading" not in got["added"], got["added"]


def test_package_names_still_load_on_first_use():
    """The packages' public names (rig and the benches use them) are there, loaded lazily."""
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, drivers.hexapod as h, drivers.ftsensor as f, drivers.oct as o\n"
            "assert 'drivers.hexapod.driver' not in sys.modules\n"
            "assert h.Hexapod.__module__ == 'drivers.hexapod.driver'\n"
            "assert f.ForceSensor.__module__ == 'drivers.ftsensor.sensor'\n"
            "assert o.StreamGrabber.__module__ == 'drivers.oct.stream'\n"
            "assert callable(o.from_config)\n"
            "for m in (h, f, o):\n"
            "    assert set(m.__all__) <= set(dir(m))\n"
            "    for name in m.__all__:\n"
            "        getattr(m, name)\n"
            "try:\n"
            "    h.NoSuchName\n"
            "except AttributeError:\n"
            "    print('ok')\n",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
