"""Standard mock studies: a recorded mock dataset with a fixed seed, and the models to compare.

`dataset(recipe)` records the data once with `rig session --mock` (as a user would) into a
folder keyed by the recipe's data settings and the mock's configuration, and reuses it after: a
folder without its `dataset.json` (an interrupted recording) is recorded again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path


class RecordingFailed(RuntimeError):
    """The recipe's mock session did not record its dataset whole: exit status 1."""

    exit_code = 1


@dataclass(frozen=True)
class Recipe:
    name: str
    models: tuple[str, ...]
    experiments: int = 10
    duration_s: float = 20.0
    trajectory: str = "spline"
    seed: int = 2020  # the session's experiment draws (docs/study.md)
    # the mock hides its tool, surface and OCT latency from the stack like a real rig: the
    # recording calibrates first, as a lab would (docs/calibration.md), so the labels are true
    calibrate: str = "tool,surface,latency"
    # the mock material reaches the 1.5 N force limit near 3 mm: plans to 2.5 mm keep every
    # experiment whole (a plan that trips the limit is cut short, and the dataset refused)
    depth_max_mm: float = 2.5
    folds: int = 5
    seeds: int = 1
    max_steps: int = 4000
    device: str = "cpu"
    jobs: int = 2  # runs in parallel (one torch thread each on a 2-core CPU)

    def data_key(self) -> dict:
        return {k: v for k, v in asdict(self).items()
                if k in ("experiments", "duration_s", "trajectory", "seed", "calibrate",
                         "depth_max_mm")}  # fmt: skip


RECIPES: dict[str, Recipe] = {
    # the 2D rows: about an hour on a 2-core CPU (docs/study.md): one torch thread per run,
    # 9 + 25 + 99 + 112 ms CPU per step of batch 8 for the four models, 5 folds x 4000 steps on
    # 2 cores is ~41 min, plus recording the data (~5 min), preprocessing and evaluation
    "mock-2d": Recipe("mock-2d", ("resnet2d-s", "resnet2d-gru", "cgru-resnet2d", "clstm-resnet2d")),
    # the 3D and 4D rows: meant for a GPU
    "mock-4d": Recipe(
        "mock-4d",
        ("resnet3d-s", "resnet3d-gru", "cgru-resnet3d", "resnet4d"),
        max_steps=8000,
        device="cuda",
        jobs=1,
    ),  # fmt: skip
}


def default_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "octforce-rig" / "datasets"


def dataset_key(recipe: Recipe) -> str:
    """The recipe's data settings and the mock world it is recorded in ([mock], [tool])."""
    from rig.config import load

    cfg = load().to_dict()
    blob = json.dumps([recipe.data_key(), cfg.get("mock"), cfg.get("tool")], sort_keys=True,
                      default=str)  # fmt: skip
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def _incomplete(data: Path, experiments: int) -> str:
    """What is wrong with a recording: missing experiments or one that did not complete."""
    from recorder import open_experiment

    files = sorted(p for p in data.glob("exp-*.h5") if ".cache-" not in p.name)
    if len(files) != experiments:
        return f"{len(files)} of {experiments} experiment files in {data}"
    for p in files:
        with open_experiment(p) as e:
            if e.status != "complete":
                return f"{p.name}: status {e.status!r}"
    return ""


def dataset(recipe: Recipe, root: str | Path | None = None) -> tuple[list[str], str]:
    """([the experiment folder], truth file) of the recipe, recorded when not there yet."""
    folder = Path(root) if root else default_root()
    folder = folder / f"{recipe.name}-{dataset_key(recipe)}"
    marker, data, truth = folder / "dataset.json", folder / "data", folder / "truth.h5"
    if marker.is_file():
        return [str(data)], str(truth)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--experiments",
           str(recipe.experiments), "--duration", str(recipe.duration_s), "--trajectory",
           recipe.trajectory, "--seed", str(recipe.seed), "--out", str(folder),
           "--session-id", "data", "--truth", str(truth), "--quiet"]  # fmt: skip
    if recipe.calibrate:
        cmd += ["--calibrate", recipe.calibrate]
    config = folder / "session.toml"  # the recipe's settings over the default
    config.write_text(f"[session]\ndepth_max_mm = {recipe.depth_max_mm}\n")
    cmd += ["--config", str(config)]
    print(f"recording the {recipe.name} dataset into {folder}: {' '.join(cmd[3:])}", flush=True)
    rc = subprocess.call(cmd)
    if rc != 0:
        raise RecordingFailed(f"recording the {recipe.name} dataset failed (rig session exit {rc}); "
                           f"{folder} is left for inspection and recorded again next time")  # fmt: skip
    incomplete = _incomplete(data, recipe.experiments)
    if incomplete:
        raise RecordingFailed(f"recording the {recipe.name} dataset: {incomplete} (a stale-stream "
                           f"stop: a loaded CPU starved the streams; a force-limit stop: a plan "
                           f"too deep for the material); it is recorded again next time")  # fmt: skip
    marker.write_text(json.dumps({"recipe": recipe.data_key(), "command": cmd[3:]}, indent=2))
    return [str(data)], str(truth)
