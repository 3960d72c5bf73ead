"""`rig doctor`: is each device there, and is it what the configuration says? Nothing moves.

- `devices`: the checks of each device (hexapod, Net F/T, OCT) and of the host, one table;
- `setup`: what the lab set up: the sensor's full scale in counts, calibration fragments, an
  estimator checkpoint;
- `probes`: `--confirm FACT`, the safe probes that settle what docs/protocols.md leaves open;
- `rows`: the table's rows and verdicts.
"""

from __future__ import annotations

from rig.doctor.devices import run_checks
from rig.doctor.rows import FAIL, OK, WARN, Check, failed

__all__ = ["FAIL", "OK", "WARN", "Check", "failed", "run_checks"]
