"""The run matrix of a study (model x fold x seed) and its runner.

A fold holds whole experiments (`inference.data.kfold`, the same split `rig train --folds K
--fold I` makes), so no window crosses a fold boundary. Each run lives in DIR/runs/<model>-f<i>-s<s>/:
`run.json` (what it is), the checkpoint, `train.log`, then `predictions.npz` and last
`metrics.json`, both written aside and renamed. `metrics.json` is the mark of a finished run: a
run that has it (with the same settings) is skipped, one without it is removed and redone. Each
run is one worker process (`python -m rig.study.worker RUN_DIR`, which calls `rig train` and then
evaluates the held-out fold), so runs go in parallel with `jobs` > 1 and an interrupted study
resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

RUNS = "runs"
RUN_SPEC, METRICS, PREDICTIONS, CHECKPOINT, LOG = (
    "run.json", "metrics.json", "predictions.npz", "model.pt", "train.log",
)  # fmt: skip


class StudyError(Exception):
    """Bad study input (a model, a fold count, a data or out dir): exit status 2."""

    exit_code = 2


class RunFailed(RuntimeError):
    """A run's worker failed: exit status 1, naming the run and its log."""

    exit_code = 1


@dataclass(frozen=True)
class Settings:
    """Everything that makes a run's result what it is (stored in every run, compared on reuse)."""

    models: tuple[str, ...]
    folds: int = 5
    seeds: int = 1
    max_steps: int | None = None
    epochs: int = 100
    p: int = 6
    f: int = 0
    batch: int = 8
    lr: float = 5e-5
    val: int = 0  # training experiments per fold kept out for checkpoint selection
    nproc: int = 1  # processes per run (torchrun, DistributedDataParallel; --batch per process)
    device: str = "cpu"
    tbptt: int = 16  # stateful (*-stream) models: frames per back-propagation segment

    def run_key(self, model: str | None = None) -> dict:
        """The settings one run of `model` depends on (not the model list, the seed count or
        the device; `tbptt` only for a stateful model)."""
        from inference.models import info

        d = asdict(self)
        for k in ("models", "seeds", "device"):
            d.pop(k)
        if d["nproc"] == 1:  # the default adds nothing to the key (older runs stay valid)
            d.pop("nproc")
        if model is None or not info(model).stateful:
            d.pop("tbptt")
        return d


@dataclass(frozen=True)
class Run:
    model: str
    fold: int
    seed: int
    test: tuple[str, ...]  # held-out experiment files
    val: tuple[str, ...] = ()  # validation experiment stems (from the training files)

    @property
    def name(self) -> str:
        return f"{self.model}-f{self.fold}-s{self.seed}"


@dataclass
class Study:
    """The experiments, their folds and the run matrix."""

    data: list[str]  # experiment files, sorted as kfold sorts them
    ids: dict[str, str]  # file -> experiment id in tables (the stem, or parent/stem if ambiguous)
    settings: Settings
    out: Path
    folds: list[tuple[list[str], list[str]]] = field(default_factory=list)  # (train, test)

    @property
    def runs(self) -> list[Run]:
        out = []
        for seed in range(self.settings.seeds):
            for k, (train, test) in enumerate(self.folds):
                val = tuple(Path(p).stem for p in train[len(train) - self.settings.val :])
                val = val if self.settings.val else ()
                for m in self.settings.models:
                    out.append(Run(m, k, seed, tuple(test), val))
        return out

    def run_dir(self, run: Run) -> Path:
        return self.out / RUNS / run.name


def experiment_ids(paths: Sequence[str]) -> dict[str, str]:
    """A name per experiment file for the tables: its stem, or parent/stem where stems repeat."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return dict(zip(paths, stems, strict=True))
    two = [f"{Path(p).parent.name}/{Path(p).stem}" for p in paths]
    if len(set(two)) == len(two):
        return dict(zip(paths, two, strict=True))
    return {p: str(p) for p in paths}


def plan(data: Sequence[str], settings: Settings, out: str | Path) -> Study:
    """Check the input and build the folds; bad input is a StudyError naming value and limit."""
    from inference.data import find_experiments, kfold
    from inference.models import NAMES

    if not settings.models:
        raise StudyError("--models: no model named")
    for m in settings.models:
        if m not in NAMES:
            raise StudyError(f"--models: unknown model {m!r}; choose from {', '.join(NAMES)}")
    if len(set(settings.models)) != len(settings.models):
        raise StudyError(f"--models {','.join(settings.models)}: a model is named twice")
    try:
        files = [str(p) for p in find_experiments(data)]
    except FileNotFoundError as e:
        raise StudyError(f"--data: {e}") from None
    files = sorted(files)
    if len(set(files)) != len(files):
        raise StudyError("--data: an experiment file is named twice")
    if not 2 <= settings.folds <= len(files):
        raise StudyError(f"--folds {settings.folds}: need 2 <= K <= {len(files)} (the number "
                         f"of experiment files in --data)")  # fmt: skip
    if settings.seeds < 1:
        raise StudyError(f"--seeds {settings.seeds}: need at least 1")
    if settings.max_steps is not None and settings.max_steps < 1:
        raise StudyError(f"--max-steps {settings.max_steps}: need at least 1")
    if settings.tbptt < 1:
        raise StudyError(f"--tbptt {settings.tbptt}: need at least 1")
    if settings.nproc < 1:
        raise StudyError(f"--nproc {settings.nproc}: need at least 1")
    if settings.epochs < 1:
        raise StudyError(f"--epochs {settings.epochs}: need at least 1")
    folds = [kfold(files, settings.folds, k) for k in range(settings.folds)]
    smallest = min(len(tr) for tr, _ in folds)
    if not 0 <= settings.val < smallest:
        raise StudyError(f"--val {settings.val}: need 0 <= N < {smallest} (the training "
                         f"experiments of the smallest fold)")  # fmt: skip
    if settings.val and len({Path(p).stem for p in files}) != len(files):
        raise StudyError("--val: experiment file names repeat across --data folders; "
                         "validation experiments are named by file stem")  # fmt: skip
    out = Path(out)
    try:
        (out / RUNS).mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise StudyError(f"--out {out}: cannot write there ({e.strerror or e})") from None
    return Study(files, experiment_ids(files), settings, out, folds)


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def run_spec(study: Study, run: Run) -> dict:
    """What the worker reads (run.json), and what a finished run must match to be reused."""
    s = study.settings
    key = {"model": run.model, "fold": run.fold, "seed": run.seed, "folds": s.folds,
           "data": study.data, "test": list(run.test), "val": list(run.val),
           **s.run_key(run.model)}  # fmt: skip
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return {"key": key, "digest": digest, "ids": {p: study.ids[p] for p in study.data},
            "device": s.device, "cache_dir": str(study.out / "cache")}  # fmt: skip


def finished(study: Study, run: Run) -> dict | None:
    """The metrics of a finished run with the same settings; None when it must (re)run. A
    finished run made with other settings is refused: its folder is someone's result."""
    d = study.run_dir(run)
    try:
        metrics = json.loads((d / METRICS).read_text())
    except (OSError, ValueError):
        return None
    if not (d / PREDICTIONS).is_file():
        return None
    want = run_spec(study, run)["digest"]
    if metrics.get("digest") != want:
        raise StudyError(f"{d}: a finished run with other settings (digest "
                         f"{metrics.get('digest')}, these are {want}); use another --out")  # fmt: skip
    return metrics


def train_command(spec: dict, run_dir: Path) -> list[str]:
    """`rig train` for one run: its fold held out, its seed, the study's recipe."""
    k = spec["key"]
    launch = [sys.executable, "-m", "rig.cli"]
    if k.get("nproc", 1) > 1:  # torchrun: one process per GPU (or CPU rank), rank 0 writes
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                  "--nproc_per_node", str(k["nproc"]), "-m", "rig.cli"]  # fmt: skip
    cmd = [*launch, "train", "--data", *k["data"], "--model", k["model"],
           "--folds", str(k["folds"]), "--fold", str(k["fold"]), "--seed", str(k["seed"]),
           "--p", str(k["p"]), "--f", str(k["f"]), "--batch", str(k["batch"]),
           "--lr", repr(k["lr"]), "--epochs", str(k["epochs"]), "--device", spec["device"],
           "--cache-dir", spec["cache_dir"], "--no-progress", "--out", str(run_dir / CHECKPOINT)]  # fmt: skip
    if k["max_steps"] is not None:
        cmd += ["--max-steps", str(k["max_steps"])]
    if k["val"]:
        cmd += ["--val", *k["val"]]
    if "tbptt" in k:
        cmd += ["--tbptt", str(k["tbptt"])]
    return cmd


def default_threads(jobs: int) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, jobs))


def run_all(study: Study, jobs: int = 1, threads: int | None = None,
            log: Callable[[str], None] = print) -> list[dict]:  # fmt: skip
    """Every run of the matrix, `jobs` at a time (finished ones skipped); the metrics of each.
    Torch threads per job: `threads` (default cores // jobs). On CUDA with jobs > 1 and device
    "cuda", job slot j trains on cuda:j (one run per device); with nproc > 1 each run is a
    torchrun of nproc processes (then keep jobs x nproc <= the GPUs). Raises RunFailed when a
    run failed (the others still run). One study process per folder (DIR/.lock)."""
    if jobs < 1:
        raise StudyError(f"--jobs {jobs}: need at least 1")
    with _folder_lock(study.out):
        return _run_all(study, jobs, threads, log)


@contextlib.contextmanager
def _folder_lock(out: Path):
    """DIR/.lock holds the pid of the study process running there; a second one is refused
    (it would clear the runs the first has in progress); a lock left by a dead process is
    taken over."""
    path = out / ".lock"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or 0)
                if pid <= 0:
                    raise ValueError(pid)
                os.kill(pid, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            except PermissionError:
                pass  # alive, someone else's
            raise StudyError(f"--out {out}: another rig study (pid {pid}) is running there; "
                             f"wait for it or remove {path}") from None  # fmt: skip
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        try:
            yield
        finally:
            path.unlink(missing_ok=True)
        return
    raise StudyError(f"--out {out}: cannot take {path}")


def _run_all(study: Study, jobs: int, threads: int | None, log) -> list[dict]:
    threads = threads or default_threads(jobs)
    runs = study.runs
    done: dict[str, dict] = {}
    todo = []
    for run in runs:
        m = finished(study, run)
        if m is not None:
            done[run.name] = m
        else:
            todo.append(run)
    log(f"study: {len(runs)} runs, {len(done)} finished, {len(todo)} to run "
        f"({jobs} at a time, {threads} torch threads each)")  # fmt: skip
    slots = list(range(jobs))
    lock = threading.Lock()
    failures: list[str] = []

    def one(run: Run) -> None:
        with lock:
            slot = slots.pop()
        try:
            device = study.settings.device
            if device == "cuda" and jobs > 1:
                device = f"cuda:{slot}"
            m = execute(study, run, threads, device)
            with lock:
                done[run.name] = m
                log(f"  {run.name}: MAE {m['metrics']['mae_mN']:.2f} mN "
                    f"({len(done)}/{len(runs)})")  # fmt: skip
        except RunFailed as e:
            with lock:
                failures.append(str(e))
                log(f"  {run.name}: FAILED ({e})")
        finally:
            with lock:
                slots.append(slot)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(one, todo))
    if failures:
        raise RunFailed(f"{len(failures)} of {len(runs)} runs failed; first: {failures[0]}")
    return [done[r.name] for r in runs]


def execute(study: Study, run: Run, threads: int, device: str) -> dict:
    """One run from scratch in its worker process (a half-written run folder is cleared)."""
    d = study.run_dir(run)
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    spec = run_spec(study, run) | {"device": device, "threads": threads}
    _atomic_json(d / RUN_SPEC, spec)
    env = os.environ | {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with open(d / LOG, "w") as log:
        rc = subprocess.call([sys.executable, "-m", "rig.study.worker", str(d)], stdout=log,
                             stderr=subprocess.STDOUT, env=env)  # fmt: skip
    if rc != 0:
        tail = (d / LOG).read_text(errors="replace").strip().splitlines()[-1:] or [""]
        raise RunFailed(f"{run.name}: exit status {rc} ({tail[0][:200]}); log {d / LOG}")
    return json.loads((d / METRICS).read_text())
