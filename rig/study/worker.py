"""One run of a study, in its own process: `rig train` on the fold's training experiments, then
the held-out experiments through `inference.evaluate.predictions`.

    python -m rig.study.worker RUN_DIR     # RUN_DIR/run.json written by rig.study.runs

Writes RUN_DIR/predictions.npz (experiment id, frame, target, prediction per held-out frame)
and then RUN_DIR/metrics.json (the mark of a finished run), each aside and renamed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rig.study.runs import CHECKPOINT, METRICS, PREDICTIONS, RUN_SPEC, _atomic_json, train_command


def bias_by_experiment(exp: np.ndarray, y: np.ndarray, yhat: np.ndarray) -> dict[str, dict]:
    """Per experiment: frames, mean residual (prediction - target) and MAE, in mN."""
    out = {}
    for name in dict.fromkeys(exp.tolist()):
        sel = exp == name
        r = (yhat[sel] - y[sel]).astype(np.float64)
        out[name] = {"n": int(sel.sum()), "bias_mN": float(r.mean() * 1e3),
                     "mae_mN": float(np.abs(r).mean() * 1e3)}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    from inference.checkpoint import load_model
    from inference.evaluate import metrics, predictions

    run_dir = Path((argv or sys.argv[1:])[0])
    spec = json.loads((run_dir / RUN_SPEC).read_text())
    torch.set_num_threads(int(spec.get("threads", 1)))
    key, ids = spec["key"], spec["ids"]
    t0 = time.monotonic()
    cmd = train_command(spec, run_dir)
    print("$", " ".join(cmd), flush=True)
    rc = subprocess.call(cmd, stdout=sys.stdout, stderr=sys.stderr)
    if rc != 0:
        print(f"rig train: exit status {rc}", flush=True)
        return rc
    t_train = time.monotonic() - t0
    ckpt_path = run_dir / CHECKPOINT
    loaded = load_model(ckpt_path, spec["device"])
    trained_on = set(loaded[1]["train_experiments"]) | set(loaded[1]["val_experiments"])
    leaked = trained_on & {Path(p).stem for p in key["test"]}
    if leaked and len({Path(p).stem for p in key["data"]}) == len(key["data"]):
        print(f"held-out experiments {sorted(leaked)} were trained on", flush=True)
        return 1
    exp, frame, ys, yhats = [], [], [], []
    for path in key["test"]:  # one file at a time: ids stay unique across data folders
        r = predictions(ckpt_path, [path], spec["device"], spec["cache_dir"], loaded)
        exp += [ids[path]] * len(r["y"])
        frame += [int(k[1]) for k in r["keys"]]
        ys.append(np.asarray(r["y"], np.float64))
        yhats.append(np.asarray(r["yhat"], np.float64))
    y, yhat = np.concatenate(ys), np.concatenate(yhats)
    exp_arr = np.array(exp, dtype=str)
    tmp = run_dir / f".{PREDICTIONS}.{os.getpid()}.tmp.npz"
    np.savez(tmp, experiment=exp_arr, frame=np.array(frame, np.int64), y=y, yhat=yhat)
    os.replace(tmp, run_dir / PREDICTIONS)
    result = {
        "digest": spec["digest"], "model": key["model"], "fold": key["fold"], "seed": key["seed"],
        "test": [ids[p] for p in key["test"]], "val": key["val"],
        "train_experiments": loaded[1]["train_experiments"],
        "steps": loaded[1]["metrics"].get("step"), "train_s": round(t_train, 2),
        "metrics": metrics(y, yhat), "experiments": bias_by_experiment(exp_arr, y, yhat),
    }  # fmt: skip
    _atomic_json(run_dir / METRICS, result)
    print(f"{key['model']} fold {key['fold']} seed {key['seed']}: "
          f"MAE {result['metrics']['mae_mN']:.2f} mN on {len(y)} held-out frames", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
