"""Hostile checkpoint files: a crafted .pt whose pickle runs a command is refused by every path that
loads one (rig evaluate, rig serve and its estimator, rig session --estimate, rig train --resume)
and its code never runs; files that are not ours get one clear error naming the file and what is
wrong; a crash while saving leaves the previous checkpoint intact."""

from __future__ import annotations

import os
import pathlib
import pickle
import struct
import subprocess
import sys
import zipfile
import zlib

import pytest
import torch

from inference import checkpoint
from inference.checkpoint import (
    FORMAT,
    STATE_FORMAT,
    CheckpointError,
    load_checkpoint,
    load_model,
    load_state,
)
from inference.data import Preprocessing
from inference.train import TrainConfig, build_checkpoint, state_path, train
from tests._model_data import write_experiments

MODEL = "resnet2d-s"  # the cheapest model of the zoo
BAD_FILE = 3  # rig.cli's exit status for a bad file or path (CheckpointError.exit_code)


class TouchOnLoad:
    """Unpickling this calls pathlib.Path.touch(marker): what a crafted checkpoint would run."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


class SystemOnLoad:
    """Unpickling this runs a shell command through os.system."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _good_checkpoint_dict(p: int = 1) -> dict:
    from inference import models

    model = models.build(MODEL, history=p)
    cfg = TrainConfig(data=["d"], model=MODEL, out="x.pt", p=p)
    return build_checkpoint(cfg, model.state_dict(), "depth1", Preprocessing(), ["a"], [], {})


def craft(path: pathlib.Path, kind: str, marker: pathlib.Path) -> pathlib.Path:
    """A checkpoint-looking file whose loading with weights_only=False would touch `marker`."""
    if kind == "zip-touch":  # torch.save's zip format, the payload inside the checkpoint dict
        torch.save({**_good_checkpoint_dict(), "metrics": TouchOnLoad(marker)}, path)
    elif kind == "zip-system":
        torch.save({**_good_checkpoint_dict(), "state_dict": SystemOnLoad(marker)}, path)
    elif kind == "raw-pickle":  # a bare pickle: torch's legacy loader unpickles it at once
        path.write_bytes(pickle.dumps(SystemOnLoad(marker), protocol=2))
    elif kind == "state-zip":  # a training state (<out>.last.pt) carrying the payload
        torch.save({"format": STATE_FORMAT, "model_name": MODEL, "model": SystemOnLoad(marker),
                    "optimizer": {}, "ema": {}, "epoch": 0, "step": 0, "best": 1.0,
                    "history": []}, path)  # fmt: skip
    else:
        raise AssertionError(kind)
    return path


CRAFTS = ["zip-touch", "zip-system", "raw-pickle"]


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "code-ran.marker"
    yield m
    assert not m.exists(), "the crafted checkpoint's code ran"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile-data")
    write_experiments(folder, count=2, n=12)
    return folder


def test_the_crafted_files_really_run_code_when_loaded_unsafely(tmp_path):
    """The test payloads are live: an unsafe torch.load runs them (so their refusal means
    something)."""
    for kind in CRAFTS:
        m = tmp_path / f"{kind}.marker"
        path = craft(tmp_path / f"{kind}.pt", kind, m)
        try:
            torch.load(path, weights_only=False)
        except Exception:
            pass  # the legacy loader fails after the payload ran
        assert m.exists(), kind


@pytest.mark.parametrize("kind", CRAFTS)
def test_a_crafted_checkpoint_is_refused_by_the_loaders_and_runs_nothing(tmp_path, marker, kind):
    from inference import train as train_module
    from inference.runtime import StreamingEstimator
    from rig.commands.serve import load_estimator

    path = craft(tmp_path / "evil.pt", kind, marker)
    loaders = {
        "inference.checkpoint.load_model": lambda: load_model(path),
        "inference.train.load_model": lambda: train_module.load_model(path),
        "StreamingEstimator.from_checkpoint": lambda: StreamingEstimator.from_checkpoint(path),
        "rig serve's load_estimator": lambda: load_estimator(str(path), "cpu"),
    }
    for name, load in loaders.items():
        with pytest.raises(CheckpointError) as e:
            load()
        msg = str(e.value)
        assert str(path) in msg and "\n" not in msg, (name, msg)
        assert not marker.exists(), f"{name} ran the payload"
    if kind == "raw-pickle":
        assert "not a torch.save zip archive" in msg
    else:
        assert "refused" in msg and "GLOBAL" in msg and "allowlist" not in msg, msg


def test_rig_evaluate_refuses_a_crafted_checkpoint_and_a_crafted_comparison(
    tmp_path, marker, data_dir, capsys
):
    from inference.evaluate import evaluate
    from rig.cli import main

    evil = craft(tmp_path / "evil.pt", "zip-system", marker)
    good = checkpoint.save(_good_checkpoint_dict(), tmp_path / "good.pt")
    with pytest.raises(CheckpointError, match="refused"):
        evaluate(evil, [str(data_dir)])
    with pytest.raises(CheckpointError, match="refused"):
        evaluate(good, [str(data_dir)], compare=evil)  # refused before the first one runs
    assert main(["evaluate", "--checkpoint", str(evil), "--data", str(data_dir)]) == BAD_FILE
    err = capsys.readouterr().err
    assert err.startswith("rig evaluate: checkpoint ") and str(evil) in err
    assert err.count("\n") == 1
    rc = main(["evaluate", "--checkpoint", str(good), "--data", str(data_dir), "--compare",
               str(evil)])  # fmt: skip
    assert rc == BAD_FILE and str(evil) in capsys.readouterr().err


def test_rig_serve_refuses_a_crafted_checkpoint_with_one_line(tmp_path, marker, capsys):
    from rig.cli import main

    evil = craft(tmp_path / "evil.pt", "zip-system", marker)
    assert main(["serve", "--checkpoint", str(evil)]) == BAD_FILE
    err = capsys.readouterr().err
    assert err.startswith("rig serve: checkpoint ") and str(evil) in err and "refused" in err
    assert err.count("\n") == 1


def test_train_resume_refuses_a_crafted_training_state(tmp_path, marker, data_dir, capsys):
    from rig.cli import main

    out = tmp_path / "run.pt"
    evil = craft(state_path(out), "state-zip", marker)
    cfg = TrainConfig(data=[str(data_dir)], model=MODEL, out=str(out), p=1, max_steps=2,
                      val=["exp-001"], resume=True, progress=False)  # fmt: skip
    with pytest.raises(CheckpointError, match="refused") as e:
        train(cfg, log=lambda line: None)
    assert str(evil) in str(e.value)
    rc = main(["train", "--data", str(data_dir), "--model", MODEL, "--p", "1", "--max-steps",
               "2", "--val", "exp-001", "--resume", "--no-progress", "--out", str(out)])  # fmt: skip
    assert rc == BAD_FILE
    err = capsys.readouterr().err
    assert err.startswith("rig train: checkpoint ") and str(evil) in err
    assert not out.exists()  # nothing was trained over the refused state


def test_rig_session_with_a_crafted_estimate_checkpoint_aborts_before_any_motion(tmp_path, marker):
    """The session runs `rig serve` on the file as its child: the child refuses it, the session
    aborts with that message, and the payload never ran in either process."""
    import tomli_w

    evil = craft(tmp_path / "evil.pt", "zip-system", marker)
    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps({"bus": {"endpoint": "tcp://127.0.0.1:0",
                                          "estimate_endpoint": "tcp://127.0.0.1:0"}}))  # fmt: skip
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--experiments", "1", "--duration", "2", "--out", str(tmp_path / "runs"), "--quiet",
           "--estimate", str(evil)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "session aborted" in p.stdout and "refused" in p.stdout and str(evil) in p.stdout
    assert not any((tmp_path / "runs").rglob("*.h5"))  # no experiment ran


# -- files that are not ours: one clear error each -------------------------------------------


def _expect(path, fragment: str, loader=load_checkpoint) -> CheckpointError:
    with pytest.raises(CheckpointError) as e:
        loader(path)
    msg = str(e.value)
    assert msg.startswith(f"checkpoint {path}: ") and fragment in msg, msg
    assert "\n" not in msg and e.value.path == str(path)
    assert isinstance(e.value, ValueError) and e.value.exit_code == BAD_FILE
    return e.value


def test_a_missing_file_a_folder_garbage_and_an_empty_file_name_the_problem(tmp_path):
    _expect(tmp_path / "nope.pt", "no such file")
    _expect(tmp_path, "not a file")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(4096))
    _expect(garbage, "not a torch.save zip archive")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    _expect(empty, "not a torch.save zip archive")
    other_zip = tmp_path / "other.pt"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("readme.txt", "not a checkpoint")
    _expect(other_zip, "not a readable torch checkpoint")
    truncated = tmp_path / "truncated.pt"
    good = checkpoint.save(_good_checkpoint_dict(), tmp_path / "good.pt").read_bytes()
    truncated.write_bytes(good[: len(good) // 2])
    _expect(truncated, "not a torch.save zip archive")


def test_a_state_dict_only_file_is_not_a_checkpoint(tmp_path):
    from inference import models

    path = tmp_path / "weights.pt"
    torch.save(models.build(MODEL).state_dict(), path)
    _expect(path, "holds only a state dict")
    listed = tmp_path / "list.pt"
    torch.save([1, 2, 3], listed)
    _expect(listed, "holds a list, not a checkpoint dict")


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"format": "octforce-checkpoint/9"}, "format 'octforce-checkpoint/9'"),
        ({"format": None}, "no 'format' field"),
        ({"model": None}, "missing 'model'"),
        ({"model": "resnet99"}, "model 'resnet99' is not one of the zoo"),
        ({"model": "resnet4d"}, "its weights do not fit a resnet4d"),
        ({"p": 0}, "p = 0: must be an integer 1..1000"),
        ({"p": 10**9}, "p = 1000000000"),
        ({"p": "6"}, "'p' is str, must be int"),
        ({"f": -1}, "f = -1"),
        ({"representation": "voxels"}, "representation 'voxels'"),
        ({"preprocessing": {"depth": 32, "evil": 1}}, "preprocessing ['depth', 'evil']"),
        ({"model_args": {"history": 1, "width": 9}}, "only 'history' is known"),
        ({"state_dict": {"fc.weight": [1.0]}}, "'state_dict' must map parameter names to tensors"),
        ({"format": STATE_FORMAT}, "is a training state (<out>.last.pt), not a model checkpoint"),
    ],
    ids=lambda v: str(v)[:30],
)
def test_a_checkpoint_with_wrong_keys_or_version_is_refused_naming_what(tmp_path, change, fragment):
    ckpt = _good_checkpoint_dict()
    for k, v in change.items():
        if v is None:
            ckpt.pop(k)
        else:
            ckpt[k] = v
    path = tmp_path / "bad.pt"
    torch.save(ckpt, path)
    _expect(path, fragment, loader=load_model)


def test_resume_refuses_a_model_checkpoint_and_another_models_state(tmp_path):
    model_ckpt = checkpoint.save(_good_checkpoint_dict(), tmp_path / "m.pt")
    _expect(model_ckpt, "is a model checkpoint, not a training state", loader=load_state)
    other = tmp_path / "other.last.pt"
    checkpoint.save({"format": STATE_FORMAT, "model_name": "resnet4d", "model": {},
                     "optimizer": {}, "ema": {"decay": 0.9, "updates": 0, "shadow": {}},
                     "epoch": 0, "step": 0, "best": float("inf"), "history": []}, other)  # fmt: skip
    _expect(other, "a training state of 'resnet4d', not of 'resnet2d-s'",
            loader=lambda p: load_state(p, model_name=MODEL))  # fmt: skip


def test_checkpoints_hold_only_plain_values_and_older_ones_still_load(tmp_path):
    """Paths, numpy values and torch's version string are stored as plain values; a checkpoint
    written before (torch.__version__ as its TorchVersion class) still loads."""
    import numpy as np

    from inference import models

    cfg = TrainConfig(data=[pathlib.Path("/data/a")], model=MODEL, out=str(tmp_path / "x.pt"),
                      p=1, lr=np.float64(1e-3))  # fmt: skip
    ckpt = build_checkpoint(cfg, models.build(MODEL).state_dict(), "depth1", Preprocessing(),
                            ["a"], [], {"val_mae": np.float32(0.5), "n": np.int64(3)})  # fmt: skip
    path = checkpoint.save(ckpt, tmp_path / "plain.pt")
    got = torch.load(path, weights_only=True)  # plain torch, no allow-list
    assert got["config"]["data"] == ["/data/a"] and type(got["torch"]) is str
    assert got["metrics"] == {"val_mae": 0.5, "n": 3} and got["config"]["lr"] == 1e-3
    old = {**_good_checkpoint_dict(), "torch": torch.__version__}
    assert type(old["torch"]) is not str
    torch.save(old, tmp_path / "old.pt")
    model, loaded = load_model(tmp_path / "old.pt")
    assert loaded["format"] == FORMAT and loaded["model"] == MODEL
    with pytest.raises(TypeError, match="cannot go into a checkpoint"):
        checkpoint.to_plain({"x": object()})


# -- atomic writes --------------------------------------------------------------------------


def _broken_save(real):
    """torch.save that writes half of the file and then fails (a crash or a full disk)."""

    def save(obj, f, *a, **kw):
        import io

        buf = io.BytesIO()
        real(obj, buf, *a, **kw)
        data = buf.getvalue()
        if isinstance(f, str | os.PathLike):
            with open(f, "wb") as fh:
                fh.write(data[: len(data) // 2])
        else:
            f.write(data[: len(data) // 2])
            f.flush()
        raise OSError(28, "No space left on device")

    return save


def test_a_crash_while_saving_leaves_the_old_checkpoint_intact(tmp_path, monkeypatch):
    path = checkpoint.save(_good_checkpoint_dict(), tmp_path / "ckpt.pt")
    before = path.read_bytes()
    monkeypatch.setattr(torch, "save", _broken_save(torch.save))
    with pytest.raises(OSError, match="No space"):
        checkpoint.save(_good_checkpoint_dict(p=3), path)
    assert path.read_bytes() == before
    assert load_checkpoint(path)["p"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]  # no temporary left


def test_a_crash_while_training_saves_leaves_the_previous_run_intact(tmp_path, data_dir,
                                                                       monkeypatch):  # fmt: skip
    out = tmp_path / "run.pt"
    base = dict(data=[str(data_dir)], model=MODEL, out=str(out), p=1, batch=4, lr=1e-3,
                val=["exp-001"], progress=False)  # fmt: skip
    train(TrainConfig(**base, max_steps=2), log=lambda line: None)
    ckpt_bytes, state_bytes = out.read_bytes(), state_path(out).read_bytes()
    monkeypatch.setattr(torch, "save", _broken_save(torch.save))
    with pytest.raises(OSError, match="No space"):
        train(TrainConfig(**base, max_steps=4, seed=9), log=lambda line: None)
    assert out.read_bytes() == ckpt_bytes and state_path(out).read_bytes() == state_bytes
    assert load_checkpoint(out)["metrics"]["step"] == 2
    assert load_state(state_path(out), model_name=MODEL)["step"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.last.pt", "run.pt"]


# --- decompression bombs: what the archive declares is checked before torch.load allocates it --

BOMB_BYTES = 3 << 29  # 1.5 GiB of zeros, as in the issue


def _deflated_zeros(n_mib: int) -> tuple[bytes, int]:
    """A raw deflate stream of n_mib MiB of zeros and its CRC-32, built without holding them:
    after a full flush deflate starts afresh, so every MiB compresses to the same bytes."""
    mib = bytes(1 << 20)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = c.compress(mib) + c.flush(zlib.Z_FULL_FLUSH)
    crc = 0
    for _ in range(n_mib):
        crc = zlib.crc32(mib, crc)
    return block * n_mib + c.flush(), crc


def _zip_with_bomb(src: pathlib.Path, dst: pathlib.Path, member: str, n_mib: int) -> None:
    """`src`'s zip members (stored, as torch.save writes them), `member` replaced by deflated
    zeros declaring n_mib MiB: a real checkpoint's layout whose one tensor record is a bomb."""
    with zipfile.ZipFile(src) as z:
        members = [(i.filename, z.read(i)) for i in z.infolist()]
    assert member in dict(members)
    local, central = bytearray(), bytearray()
    for name, data in members:
        raw = name.encode()
        if name == member:
            body, crc = _deflated_zeros(n_mib)
            method, size = 8, n_mib << 20
        else:
            body, crc, method, size = data, zlib.crc32(data), 0, len(data)
        at = len(local)
        head = struct.pack("<HHHHHIIIHH", 20, 0, method, 0, 0x21, crc, len(body), size,
                           len(raw), 0)  # fmt: skip
        local += b"PK\x03\x04" + head + raw + body
        central += b"PK\x01\x02" + struct.pack("<H", 20) + head + struct.pack("<HHHII", 0, 0, 0,
                                                                             0, at) + raw  # fmt: skip
    end = struct.pack("<HHHHIIH", 0, 0, len(members), len(members), len(central), len(local), 0)
    dst.write_bytes(bytes(local + central + b"PK\x05\x06" + end))


@pytest.fixture
def bomb(tmp_path) -> pathlib.Path:
    good = checkpoint.save(_good_checkpoint_dict(), tmp_path / "good.pt")
    path = tmp_path / "bomb.pt"
    _zip_with_bomb(good, path, "archive/data/0", BOMB_BYTES >> 20)
    return path


def test_the_crafted_bomb_is_small_on_disk_and_really_declares_and_inflates_to_1_5_gib(bomb):
    """The payload is live: a few MB on disk, a member declaring 1.5 GiB whose first MiB
    inflates to zeros (read as a stream: nothing near its size is allocated here)."""
    assert bomb.stat().st_size < 3 << 20
    with zipfile.ZipFile(bomb) as z:
        info = z.getinfo("archive/data/0")
        assert info.file_size == BOMB_BYTES and info.compress_type == zipfile.ZIP_DEFLATED
        with z.open(info) as f:
            assert f.read(1 << 20) == bytes(1 << 20)


def test_a_checkpoint_declaring_1_5_gib_is_refused_before_torch_load_reads_it(bomb, monkeypatch):
    from inference.runtime import StreamingEstimator
    from rig.commands.serve import load_estimator

    def no_load(*args, **kwargs):
        raise AssertionError("torch.load was called on a checkpoint that declares 1.5 GiB")

    monkeypatch.setattr(torch, "load", no_load)
    loaders = {
        "checkpoint.read": lambda: checkpoint.read(bomb),
        "load_model (evaluate, export)": lambda: load_model(bomb),
        "load_state (train --resume)": lambda: load_state(bomb),
        "StreamingEstimator.from_checkpoint": lambda: StreamingEstimator.from_checkpoint(bomb),
        "rig serve's load_estimator": lambda: load_estimator(str(bomb), "cpu"),
    }
    for name, load in loaders.items():
        with pytest.raises(CheckpointError) as e:
            load()
        msg = str(e.value)
        assert msg.startswith(f"checkpoint {bomb}: refused before loading"), (name, msg)
        assert f"the largest 'archive/data/0' of {BOMB_BYTES} bytes" in msg, msg
        assert f"at most {checkpoint.MAX_ARCHIVE_BYTES} bytes" in msg and "\n" not in msg
        assert e.value.exit_code == BAD_FILE


@pytest.mark.parametrize("command", ["evaluate", "export"])
def test_rig_evaluate_and_export_refuse_the_bomb_with_one_line_and_exit_3(
    bomb, tmp_path, capsys, command
):
    from rig import cli

    args = {"evaluate": ["--data", str(tmp_path)],
            "export": ["--format", "onnx", "--out", str(tmp_path / "m.onnx")]}[command]  # fmt: skip
    assert cli.main([command, "--checkpoint", str(bomb), *args]) == BAD_FILE
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"rig {command}: checkpoint {bomb}: refused"), err
    assert not (tmp_path / "m.onnx").exists()


def test_members_each_under_the_limit_are_refused_when_their_declared_total_is_over_it(
    tmp_path, monkeypatch
):
    monkeypatch.setattr("inference.archive.MAX_ARCHIVE_BYTES", 3 << 20)  # where it is read
    path = tmp_path / "many.pt"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for i in range(4):  # 1 MiB each, 4 MiB in all
            z.writestr(f"archive/data/{i}", bytes(1 << 20))
    with pytest.raises(CheckpointError, match=rf"declares {4 << 20} bytes .* in 4 members"):
        checkpoint.read(path)


def test_the_zoos_largest_checkpoint_and_training_state_are_well_inside_the_limit(tmp_path):
    """The limit is chosen from what rig train writes: the largest model of the zoo, its
    checkpoint and its training state (weights, Adam moments, EMA) as train.py saves them."""
    from inference import models
    from inference.train import EMA

    def weights(name: str) -> int:
        with torch.device("meta"):  # sizes without allocating or initialising any weight
            model = models.build(name)
        return sum(t.numel() * t.element_size() for t in model.state_dict().values())

    largest = max(models.NAMES, key=weights)
    model = models.build(largest)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()  # the Adam moments exist, as in every saved state
    state = checkpoint.save({"format": STATE_FORMAT, "model_name": largest,
                             "model": model.state_dict(), "optimizer": opt.state_dict(),
                             "ema": EMA(model).state_dict(), "epoch": 0, "step": 1, "best": 1.0,
                             "history": []}, tmp_path / "largest.last.pt")  # fmt: skip
    with zipfile.ZipFile(state) as z:
        declared = sum(i.file_size for i in z.infolist())
    assert declared * 4 < checkpoint.MAX_ARCHIVE_BYTES, (largest, declared)
    assert load_state(state, model_name=largest)["step"] == 1
