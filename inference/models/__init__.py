"""The paper's model zoo: `NAMES`, `INPUTS[name]`, `build(name, history=6)`.

Inputs: "volume" (B, T, D, H, W) volume (or pseudo-volume) sequences, "depth" (B, T, H, W)
depth-map sequences, "volume1" (B, D, H, W) and "depth1" (B, H, W) single frames; the output is
(B,) force. Pseudo-volume models are the "volume" models fed pseudo volumes.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from .conv4d import Conv4d, pool4d
from .resnet import CNNRNN, ConvRNNResNet, ForceModel, ResNet4D, ResNetS, ResNetST

WIDE = {"c": 32}
DEEP = {"sizes": (2, 3, 4)}

_BUILDERS: dict[str, Callable[[], ForceModel]] = {
    "resnet4d": lambda: ResNet4D(),
    "facresnet4d": lambda: ResNet4D(factorize=True),
    "resnet3d-gru": lambda: CNNRNN(3, "gru"),
    "resnet3d-lstm": lambda: CNNRNN(3, "lstm"),
    "cgru-resnet3d": lambda: ConvRNNResNet(3, "gru"),
    "clstm-resnet3d": lambda: ConvRNNResNet(3, "lstm"),
    "resnet3d-st": lambda: ResNetST(),
    "resnet3d-st-w": lambda: ResNetST(**WIDE),
    "resnet3d-st-d": lambda: ResNetST(**DEEP),
    "facresnet3d-st": lambda: ResNetST(factorize=True),
    "resnet2d-gru": lambda: CNNRNN(2, "gru"),
    "resnet2d-lstm": lambda: CNNRNN(2, "lstm"),
    "cgru-resnet2d": lambda: ConvRNNResNet(2, "gru"),
    "clstm-resnet2d": lambda: ConvRNNResNet(2, "lstm"),
    "resnet3d-s": lambda: ResNetS(3),
    "resnet3d-s-w": lambda: ResNetS(3, **WIDE),
    "resnet3d-s-d": lambda: ResNetS(3, **DEEP),
    "resnet2d-s": lambda: ResNetS(2),
    "resnet2d-s-w": lambda: ResNetS(2, **WIDE),
    "resnet2d-s-d": lambda: ResNetS(2, **DEEP),
}

NAMES: list[str] = list(_BUILDERS)
INPUTS: dict[str, str] = {name: build().input_kind for name, build in _BUILDERS.items()}


def build(name: str, history: int = 6) -> ForceModel:
    """A fresh model (original init). `history` is the window length T the model is used with;
    the networks are fully convolutional in time, so it is recorded on the module, not baked in."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(NAMES)}")
    if history < 1:
        raise ValueError(f"history must be >= 1 frame, got {history}")
    model = _BUILDERS[name]()
    model.name = name
    model.history = 1 if INPUTS[name].endswith("1") else history
    return model


def input_shape(name: str, history: int = 6, size: int = 32) -> tuple[int, ...]:
    """Shape of one sample (no batch axis) for model `name`."""
    kind = INPUTS[name]
    return {
        "volume": (history, size, size, size),
        "depth": (history, size, size),
        "volume1": (size, size, size),
        "depth1": (size, size),
    }[kind]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["NAMES", "INPUTS", "build", "input_shape", "count_parameters", "Conv4d", "pool4d"]
