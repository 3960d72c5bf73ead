"""The paper's model zoo: `NAMES`, `INFO[name]` / `INPUTS[name]` (a declarative table: nothing
is built to read them), `build(name, history=6)`.

Inputs: "volume" (B, T, D, H, W) volume (or pseudo-volume) sequences, "depth" (B, T, H, W)
depth-map sequences, "volume1" (B, D, H, W) and "depth1" (B, H, W) single frames; the output is
(B,) force. Pseudo-volume models are the "volume" models fed pseudo volumes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import nn

from .conv4d import Conv4d, pool4d
from .resnet import CNNRNN, ConvGRUStream, ConvRNNResNet, ForceModel, ResNet4D, ResNetS, ResNetST

WIDE = {"c": 32}
DEEP = {"sizes": (2, 3, 4)}


@dataclass(frozen=True)
class ModelInfo:
    """What a model is, known without building it (the table below; tests check it against the
    built models).

    input_kind: "volume" (B, T, D, H, W), "depth" (B, T, H, W), "volume1" (B, D, H, W) or
    "depth1" (B, H, W); representations: the dataset representations that feed it
    (`inference.preprocess.model_frame`); temporal: it takes a window of frames (not only the
    newest); family: the model class; frame_stem: its first layers work on each frame alone
    (`encode_frames` / `forward_encoded`); tap_stem: its stem is a Conv4d whose temporal taps a
    streaming estimator caches per frame (`stem.fold` / `stem.combine`, then `trunk`);
    stateful: it runs as a stream, one recurrent step per frame with the state carried
    (`forward_sequence`; trained by truncated back-propagation through time, and its history p
    is the warm-up after a reset rather than a window)."""

    name: str
    family: str
    input_kind: str
    frame_stem: bool = False
    tap_stem: bool = False
    stateful: bool = False

    @property
    def temporal(self) -> bool:
        return not self.input_kind.endswith("1")

    @property
    def representations(self) -> tuple[str, ...]:
        base, one = self.input_kind.removesuffix("1"), "1" if not self.temporal else ""
        return (base + one, "pseudo" + one) if base == "volume" else (base + one,)


def _info(name, family, kind, frame_stem=False, tap_stem=False, build=None, stateful=False):
    return ModelInfo(name, family.__name__, kind, frame_stem, tap_stem, stateful), build


_TABLE = [
    _info("resnet4d", ResNet4D, "volume", tap_stem=True, build=lambda: ResNet4D()),
    _info("facresnet4d", ResNet4D, "volume", True, build=lambda: ResNet4D(factorize=True)),
    _info("resnet3d-gru", CNNRNN, "volume", True, build=lambda: CNNRNN(3, "gru")),
    _info("resnet3d-lstm", CNNRNN, "volume", True, build=lambda: CNNRNN(3, "lstm")),
    _info("cgru-resnet3d", ConvRNNResNet, "volume", True, build=lambda: ConvRNNResNet(3, "gru")),
    _info("clstm-resnet3d", ConvRNNResNet, "volume", True, build=lambda: ConvRNNResNet(3, "lstm")),
    _info("cgru-resnet3d-stream", ConvGRUStream, "volume", True, build=lambda: ConvGRUStream(3),
          stateful=True),
    _info("resnet3d-st", ResNetST, "depth", build=lambda: ResNetST()),
    _info("resnet3d-st-w", ResNetST, "depth", build=lambda: ResNetST(**WIDE)),
    _info("resnet3d-st-d", ResNetST, "depth", build=lambda: ResNetST(**DEEP)),
    _info("facresnet3d-st", ResNetST, "depth", build=lambda: ResNetST(factorize=True)),
    _info("resnet2d-gru", CNNRNN, "depth", True, build=lambda: CNNRNN(2, "gru")),
    _info("resnet2d-lstm", CNNRNN, "depth", True, build=lambda: CNNRNN(2, "lstm")),
    _info("cgru-resnet2d", ConvRNNResNet, "depth", True, build=lambda: ConvRNNResNet(2, "gru")),
    _info("clstm-resnet2d", ConvRNNResNet, "depth", True, build=lambda: ConvRNNResNet(2, "lstm")),
    _info("cgru-resnet2d-stream", ConvGRUStream, "depth", True, build=lambda: ConvGRUStream(2),
          stateful=True),
    _info("resnet3d-s", ResNetS, "volume1", build=lambda: ResNetS(3)),
    _info("resnet3d-s-w", ResNetS, "volume1", build=lambda: ResNetS(3, **WIDE)),
    _info("resnet3d-s-d", ResNetS, "volume1", build=lambda: ResNetS(3, **DEEP)),
    _info("resnet2d-s", ResNetS, "depth1", build=lambda: ResNetS(2)),
    _info("resnet2d-s-w", ResNetS, "depth1", build=lambda: ResNetS(2, **WIDE)),
    _info("resnet2d-s-d", ResNetS, "depth1", build=lambda: ResNetS(2, **DEEP)),
]  # fmt: skip

INFO: dict[str, ModelInfo] = {info.name: info for info, _ in _TABLE}
_BUILDERS: dict[str, Callable[[], ForceModel]] = {info.name: b for info, b in _TABLE}
NAMES: list[str] = list(INFO)
INPUTS: dict[str, str] = {name: info.input_kind for name, info in INFO.items()}


def info(name: str) -> ModelInfo:
    """The table's entry for `name` (no model is built)."""
    if name not in INFO:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(NAMES)}")
    return INFO[name]


def build(name: str, history: int = 6) -> ForceModel:
    """A fresh model (original init). `history` is the window length T the model is used with;
    the networks are fully convolutional in time, so it is recorded on the module, not baked in."""
    meta = info(name)
    if history < 1:
        raise ValueError(f"history must be >= 1 frame, got {history}")
    model = _BUILDERS[name]()
    model.name = name
    model.history = history if meta.temporal else 1
    return model


def input_shape(name: str, history: int = 6, size: int = 32) -> tuple[int, ...]:
    """Shape of one sample (no batch axis) for model `name`."""
    kind = info(name).input_kind
    return {
        "volume": (history, size, size, size),
        "depth": (history, size, size),
        "volume1": (size, size, size),
        "depth1": (size, size),
    }[kind]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "INFO",
    "NAMES",
    "INPUTS",
    "ModelInfo",
    "build",
    "info",
    "input_shape",
    "count_parameters",
    "Conv4d",
    "pool4d",
]
