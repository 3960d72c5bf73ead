"""`rig export`: every model of the zoo, with tiny random weights in a checkpoint as `rig train`
writes it, exported to ONNX (run here in onnxruntime) and TorchScript (run by torch.jit.load) and
compared with the checkpoint's own forward on the same windows; the metadata read back; the
exported ONNX file gives the number the live estimator publishes; a stream model's recurrent step
(frame, state in; force, state out) steps as its forward_sequence and as the live estimator; and
every refusal (a bad
checkpoint, an unknown format, an existing output, a missing extra, an op ONNX lacks, a graph that
disagrees with the model)."""

from __future__ import annotations

import hashlib
import sys

import numpy as np
import pytest
import torch
from torch import nn

from inference import checkpoint, models
from inference import export as ex
from inference.checkpoint import load_model
from inference.data import Preprocessing, representation_for
from inference.train import TrainConfig, build_checkpoint
from rig.cli import main

TOL_N = 1e-4
XY, DEPTH = (16, 16), 16  # a small frame: export cost grows with it, the graph does not change


def randomize(model: nn.Module, seed: int = 1) -> nn.Module:
    """Weights and batch-norm statistics drawn at random (init leaves outputs near 0 N, where a
    wrong graph could still agree)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=g) * 0.1)
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=g) + 0.5)
    return model


def spread_outputs(model: nn.Module, name: str, p: int, depth: int, xy) -> nn.Module:
    """The head scaled (at most 50x, which scales float32 rounding alike) so that outputs on
    different windows spread over about 0.05 N: a graph that ignored its input would then miss
    the 1e-4 N tolerance."""
    model.eval()
    x = torch.from_numpy(window_of(name, p, 8, seed=99, depth=depth, xy=xy))
    with torch.no_grad():
        y = model(x if models.info(name).temporal else x[:, -1])
        spread = float(y.max() - y.min())
        model.fc.weight.mul_(min(max(0.05 / max(spread, 1e-12), 1.0), 50.0))
    return model


def write_checkpoint(tmp_path, name: str, p: int = 2, f: int = 1, depth: int = DEPTH, xy=XY):
    """A checkpoint of `name` as rig train writes it (build_checkpoint, checkpoint.save)."""
    model = spread_outputs(randomize(models.build(name, history=p)), name, p, depth, xy)
    out = tmp_path / f"{name}.pt"
    cfg = TrainConfig(data=["d"], model=name, out=str(out), p=p, f=f)
    rep = representation_for(models.INPUTS[name])
    ckpt = build_checkpoint(cfg, model.state_dict(), rep, Preprocessing(depth=depth), ["a"], [],
                            {})  # fmt: skip
    checkpoint.save(ckpt, out)
    return out


def window_of(name: str, p: int, n: int, seed: int, depth=DEPTH, xy=XY) -> np.ndarray:
    """(n, T, *frame) float32 in [0, 1], each window of another contrast: T = p, or 1 for a
    single-frame model."""
    t = p if models.info(name).temporal else 1
    frame = (*xy, depth) if models.INPUTS[name].startswith("volume") else xy
    rng = np.random.default_rng(seed)
    contrast = rng.uniform(0.2, 4.0, size=(n,) + (1,) * (1 + len(frame)))  # windows unalike
    return (rng.random((n, t, *frame)) ** contrast).astype(np.float32)


def checkpoint_forward(path, window: np.ndarray) -> np.ndarray:
    """The checkpoint's own forward (load_model) on the window (the newest frame for
    single-frame models)."""
    model, ckpt = load_model(path)
    x = torch.from_numpy(window)
    if not models.info(ckpt["model"]).temporal:
        x = x[:, -1]
    with torch.no_grad():
        return model(x).numpy()


def rig_export(ckpt, fmt, out, *extra) -> int:
    return main(["export", "--checkpoint", str(ckpt), "--format", fmt, "--out", str(out),
                 "--volume-xy", str(XY[0]), str(XY[1]), *extra])  # fmt: skip


@pytest.mark.parametrize("name", models.NAMES)
def test_every_model_exports_to_onnx_and_torchscript_equal_to_its_checkpoint(
    name, tmp_path, capsys
):
    import onnxruntime as ort

    p, f = 2, 1
    ckpt = write_checkpoint(tmp_path, name, p, f)
    onnx_path, ts_path = tmp_path / "m.onnx", tmp_path / "m.ts.pt"
    assert rig_export(ckpt, "onnx", onnx_path) == 0
    assert rig_export(ckpt, "torchscript", ts_path) == 0
    assert "exported" in capsys.readouterr().out
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
    assert (inp.name, outp.name, inp.type) == ("window", "force_n", "tensor(float)")
    assert isinstance(inp.shape[0], str) and isinstance(outp.shape[0], str)  # dynamic batch
    ts = torch.jit.load(str(ts_path))
    for n in (1, 4):  # the estimator's batch of 1, and another batch than the traced one
        window = window_of(name, p, n, seed=10 + n)
        want = checkpoint_forward(ckpt, window)
        assert want.shape == (n,) and (n == 1 or np.ptp(want) > 10 * TOL_N)  # unalike
        got_onnx = sess.run(["force_n"], {"window": window})[0]
        with torch.no_grad():
            got_ts = ts(torch.from_numpy(window)).numpy()
        assert got_onnx.shape == got_ts.shape == (n,)
        assert np.max(np.abs(got_onnx - want)) <= TOL_N
        assert np.max(np.abs(got_ts - want)) <= TOL_N
    digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    t = p if models.info(name).temporal else 1
    for path, kind in ((onnx_path, "onnx"), (ts_path, "torchscript")):
        meta = ex.read_metadata(path)
        assert meta["file_format"] == kind and meta["format"] == ex.EXPORT_FORMAT
        assert (meta["model"], meta["p"], meta["f"], meta["window"]) == (name, p, f, t)
        assert meta["representation"] == representation_for(models.INPUTS[name])
        assert meta["preprocessing"] == {"depth": DEPTH}
        assert meta["checkpoint_sha256"] == digest and meta["units"] == "N"
        assert meta["stack_version"] == ex.stack_version() != "unknown"
        assert meta["input_shape"] == ["batch", t, *window_of(name, p, 1, 0).shape[2:]]
    assert ex.read_metadata(onnx_path)["opset"] == ex.OPSET


@pytest.mark.parametrize("name,p", [("resnet4d", 3), ("resnet2d-s", 1)])
def test_exported_onnx_gives_the_number_the_live_estimator_publishes(name, p, tmp_path):
    """Raw (32, 32, 430) volumes into the streaming estimator (its own preprocessing and fused
    fp32 copy) and its window into the ONNX file: the same force."""
    import onnxruntime as ort

    from inference.runtime import StreamingEstimator
    from tests._model_data import render

    ckpt = write_checkpoint(tmp_path, name, p, 0, depth=32, xy=(32, 32))
    out = tmp_path / "m.onnx"
    ex.export_checkpoint(ckpt, "onnx", out, volume_xy=(32, 32))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    est = StreamingEstimator.from_checkpoint(ckpt, "cpu", bf16=False)
    rng = np.random.default_rng(3)
    published = []
    for i, force in enumerate([0.0, 0.1, 0.3, 0.2, 0.4]):
        est.push(render(force, rng, seed=i), i, 0)
        if est.ready():
            window = est.window().numpy()[None]  # (1, T, ...) oldest first
            onnx_force = float(sess.run(["force_n"], {"window": window})[0][0])
            published.append((est.estimate(), onnx_force))
    assert len(published) == 5 - (p - 1)
    for live, onnx_force in published:
        assert abs(live - onnx_force) <= TOL_N
    assert np.ptp([live for live, _ in published]) > 1e-3  # the windows differ


STREAM = [n for n in models.NAMES if models.info(n).stateful]


def frames_of(name: str, n: int, seed: int) -> np.ndarray:
    """(n, *frame) float32 in [0, 1]: the frames of one stream (a temporal model's window)."""
    return window_of(name, n, 1, seed)[0]


@pytest.mark.parametrize("name", STREAM)
def test_a_stream_models_step_exports_and_stepped_from_zeros_equals_its_forward_sequence(
    name, tmp_path, capsys
):
    """Each file fed its own state_out back, frame after frame: the forces the checkpoint's
    forward_sequence gives over the whole stream from a zero state, and the same final state."""
    import onnxruntime as ort

    p = 3
    ckpt = write_checkpoint(tmp_path, name, p, 0)
    onnx_path, ts_path = tmp_path / "step.onnx", tmp_path / "step.ts.pt"
    assert rig_export(ckpt, "onnx", onnx_path, "--step") == 0
    assert rig_export(ckpt, "torchscript", ts_path, "--step") == 0
    said = capsys.readouterr().out
    assert "inputs frame" in said and "state_out" in said and f"{p} frames before" in said
    frames = frames_of(name, 7, seed=4)
    model, _ = load_model(ckpt)
    with torch.no_grad():
        want, want_state = model.forward_sequence(torch.from_numpy(frames)[None])
    want = want[0].numpy()
    assert np.ptp(want) > 10 * TOL_N  # a step that ignored its frame or state would show
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["frame", "state"]
    assert [o.name for o in sess.get_outputs()] == ["force_n", "state_out"]
    ts = torch.jit.load(str(ts_path))
    meta = ex.read_metadata(onnx_path)
    assert meta == {**ex.read_metadata(ts_path), "file_format": "onnx", "opset": ex.OPSET}
    assert (meta["form"], meta["warmup"], meta["max_gap"]) == ("step", p, 3)
    assert meta["inputs"] == ["frame", "state"] and meta["outputs"] == ["force_n", "state_out"]
    assert meta["input_shape"] == ["batch", *frames.shape[1:]]
    assert meta["state_shape"] == ["batch", *want_state.shape[1:]]
    state = np.zeros((1, *meta["state_shape"][1:]), np.float32)
    ts_state = torch.from_numpy(state)
    for i, frame in enumerate(frames):
        force, state = sess.run(None, {"frame": frame[None], "state": state})
        with torch.no_grad():
            ts_force, ts_state = ts(torch.from_numpy(frame[None]), ts_state)
        assert abs(float(force[0]) - want[i]) <= TOL_N, (i, float(force[0]), want[i])
        assert abs(float(ts_force[0]) - want[i]) <= TOL_N, i
    assert np.max(np.abs(state - want_state.numpy())) <= TOL_N
    assert np.max(np.abs(ts_state.numpy() - want_state.numpy())) <= TOL_N


def test_the_exported_step_gives_the_numbers_the_live_estimator_publishes(tmp_path):
    """Raw (32, 32, 430) volumes into the streaming estimator (mode "state", fp32, its own
    preprocessing) and, preprocessed by it, frame by frame into the ONNX step: the same force
    at every estimate from the warm-up on, also when estimates skip frames."""
    import onnxruntime as ort

    from inference.runtime import StreamingEstimator
    from tests._model_data import render

    name, p = "cgru-resnet2d-stream", 2
    ckpt = write_checkpoint(tmp_path, name, p, 0, depth=32, xy=(32, 32))
    out = tmp_path / "step.onnx"
    meta = ex.export_checkpoint(ckpt, "onnx", out, volume_xy=(32, 32), form="step")
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    est = StreamingEstimator.from_checkpoint(ckpt, "cpu", bf16=False)
    assert est.mode == "state"
    state = np.zeros((1, *meta["state_shape"][1:]), np.float32)
    rng = np.random.default_rng(3)
    published = []
    for i, force in enumerate([0.0, 0.1, 0.3, 0.2, 0.4, 0.1, 0.35]):
        volume = render(force, rng, seed=i)
        est.push(volume, i, 0)
        frame = est.preprocess(volume).numpy()[None]
        onnx_force, state = sess.run(None, {"frame": frame, "state": state})
        if est.ready() and i != 3:  # no estimate at frame 3: two frames stepped at frame 4
            published.append((est.estimate(), float(onnx_force[0])))
    assert len(published) == 7 - (p - 1) - 1
    for live, onnx_force in published:
        assert abs(live - onnx_force) <= TOL_N
    assert np.ptp([live for live, _ in published]) > 1e-3


def test_the_step_form_of_a_windowed_model_is_refused_naming_it(tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path, "resnet2d-s", 1, 0)
    assert rig_export(ckpt, "onnx", tmp_path / "m.onnx", "--step") == 1
    err = capsys.readouterr().err
    assert "model resnet2d-s is not stateful" in err and "cgru-resnet3d-stream" in err
    assert not (tmp_path / "m.onnx").exists()


def test_missing_or_corrupt_checkpoint_is_exit_3_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "nope.pt"
    assert rig_export(missing, "onnx", tmp_path / "a.onnx") == 3
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    assert rig_export(corrupt, "torchscript", tmp_path / "b.pt") == 3
    assert str(corrupt) in capsys.readouterr().err
    state = tmp_path / "state.pt"  # a bare state dict is not a checkpoint
    torch.save(models.build("resnet2d-s").state_dict(), state)
    assert rig_export(state, "onnx", tmp_path / "c.onnx") == 3
    assert "only a state dict" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corrupt.pt", "state.pt"]


def test_unknown_format_is_a_usage_error(tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path, "resnet2d-s", 1, 0)
    with pytest.raises(SystemExit) as e:
        rig_export(ckpt, "tflite", tmp_path / "m.tflite")
    assert e.value.code == 2
    assert "invalid choice: 'tflite'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="format 'tflite'"):
        ex.export_checkpoint(ckpt, "tflite", tmp_path / "m.tflite")
    rc = main(["export", "--checkpoint", str(ckpt), "--format", "onnx", "--out",
               str(tmp_path / "m.onnx"), "--volume-xy", "0", "32"])  # fmt: skip
    assert rc == 2 and "--volume-xy 0 32: each must be 1..4096" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_existing_output_is_refused_unless_force_and_replaced_whole(tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path, "resnet2d-s", 1, 0)
    out = tmp_path / "m.onnx"
    out.write_bytes(b"the lab's old model")
    assert rig_export(ckpt, "onnx", out) == 3
    assert f"{out}: exists (--force replaces it)" in capsys.readouterr().err
    assert out.read_bytes() == b"the lab's old model"
    assert rig_export(ckpt, "onnx", out, "--force") == 0
    assert ex.read_metadata(out)["model"] == "resnet2d-s"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "resnet2d-s.pt"]  # no temp


def test_missing_export_extra_names_the_pip_command(tmp_path, monkeypatch, capsys):
    ckpt = write_checkpoint(tmp_path, "resnet2d-s", 1, 0)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed
    assert rig_export(ckpt, "onnx", tmp_path / "m.onnx") == 2
    err = capsys.readouterr().err
    assert "'export' extra" in err and "onnxruntime" in err
    assert "pip install 'octforce-rig[export]'" in err
    assert not (tmp_path / "m.onnx").exists()


@torch.library.custom_op("octforce_test::lab_filter", mutates_args=())
def lab_filter(x: torch.Tensor) -> torch.Tensor:
    """A lab's own op, with no ONNX translation."""
    return x.clone() * 2


@lab_filter.register_fake
def _(x):
    return torch.empty_like(x)


class CustomOpModel(nn.Module):
    def forward(self, window):
        return lab_filter(window).flatten(1).mean(1)


def test_a_model_with_an_op_onnx_lacks_is_an_export_error_naming_model_and_op(tmp_path):
    out = tmp_path / "m.onnx"
    with pytest.raises(ex.ExportError) as e:
        ex.export_module(CustomOpModel(), "onnx", out, {"model": "lab-model"},
                         torch.rand(2, 3, 4, 4))  # fmt: skip
    msg = str(e.value)
    assert "model lab-model cannot be exported to ONNX" in msg and "lab_filter" in msg
    assert e.value.exit_code == 1 and "\n" not in msg
    assert list(tmp_path.iterdir()) == []


class FrozenByTrace(nn.Module):
    """A Python-side counter in the forward: a trace freezes it, so the exported file and the
    model disagree on the next call."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, window):
        self.calls += 1
        return window.flatten(1).mean(1) + float(self.calls)


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_an_exported_graph_that_disagrees_with_the_model_is_refused_and_not_written(tmp_path, fmt):
    out = tmp_path / f"m.{fmt}"
    with pytest.raises(ex.ExportError, match="model frozen") as e:
        ex.export_module(FrozenByTrace(), fmt, out, {"model": "frozen"}, torch.rand(2, 3, 4))
    assert "differs from the checkpoint's forward" in str(e.value) or "traced" in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_read_metadata_refuses_files_that_are_not_exports(tmp_path):
    with pytest.raises(ex.ExportFileError, match="no such file"):
        ex.read_metadata(tmp_path / "none.onnx")
    ckpt = write_checkpoint(tmp_path, "resnet2d-s", 1, 0)  # a zip, but a checkpoint
    with pytest.raises(ex.ExportFileError, match="without extra/octforce.json"):
        ex.read_metadata(ckpt)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\xff" * 64)
    with pytest.raises(ex.ExportFileError) as e:
        ex.read_metadata(junk)
    assert e.value.exit_code == 3 and str(junk) in str(e.value)
