"""Residual blocks of the original (`resneta_block`, `resneta_block_4d`): post-activation "A" blocks
whose shortcut is parameter-free (average pool window 2, then centred zero channel padding).

3D and 2D blocks are channels-first (B, C, ...) with bias-free slim-style convs (truncated normal
std 0.01); 4D blocks are frame-major (B, T, C, D, H, W) built from `Conv4d` (per-tap biases).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .conv4d import BatchNorm4d, Conv4d, pool4d

BN_EPS = 1e-4
BN_MOMENTUM = 0.1  # TF decay 0.9


def trunc_normal_(w: torch.Tensor, std: float = 0.01) -> torch.Tensor:
    """The paper's init: normal(0, std), redrawn beyond two standard deviations."""
    return nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std)


def _tup(v, n: int) -> tuple[int, ...]:
    return (v,) * n if isinstance(v, int) else tuple(v)


def slim_conv(dims: int, cin: int, cout: int, kernel, stride=1) -> nn.Module:
    """`slim.convolution`: SAME padding, no bias, truncated-normal weights."""
    conv_cls = nn.Conv3d if dims == 3 else nn.Conv2d
    k = _tup(kernel, dims)
    conv = conv_cls(cin, cout, k, _tup(stride, dims), padding=tuple(x // 2 for x in k), bias=False)
    trunc_normal_(conv.weight)
    return conv


def batch_norm(dims: int, channels: int) -> nn.Module:
    cls = nn.BatchNorm3d if dims == 3 else nn.BatchNorm2d
    return cls(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class SlimConvBN(nn.Sequential):
    """conv (no bias) -> BN -> optional ReLU, the slim arg_scope unit."""

    def __init__(self, dims: int, cin: int, cout: int, kernel, stride=1, relu: bool = True):
        layers: list[nn.Module] = [
            slim_conv(dims, cin, cout, kernel, stride),
            batch_norm(dims, cout),
        ]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class Conv4dBN(nn.Sequential):
    """`conv4d_BatchNorm`: Conv4d (per-tap biases) -> BN over (B,T,D,H,W) -> optional ReLU."""

    def __init__(self, cin: int, cout: int, kernel, stride=1, relu: bool = False):
        layers: list[nn.Module] = [Conv4d(cin, cout, kernel, stride), BatchNorm4d(cout, BN_EPS)]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)

    def fold(self, x: torch.Tensor) -> torch.Tensor:
        """Every temporal tap on every frame (per frame: cacheable), Conv4d.fold."""
        return self[0].fold(x)

    def combine(self, y: torch.Tensor) -> torch.Tensor:
        """The rest, from the folded taps: shift-add, BN, ReLU. `combine(fold(x)) == self(x)`."""
        z = self[0].combine(y)
        for m in list(self)[1:]:
            z = m(z)
        return z


def pad_channels(x: torch.Tensor, cout: int, dim: int = 1) -> torch.Tensor:
    """Zero-pad the channel axis centred: lower ceil(delta/2), upper the rest (16 -> 32: 8 + 8)."""
    delta = cout - x.shape[dim]
    if delta == 0:
        return x
    if delta < 0:
        raise ValueError(f"pad_channels: cannot shrink {x.shape[dim]} channels to {cout}")
    lo = math.ceil(delta / 2)
    pad = [0, 0] * (x.dim() - 1 - dim) + [lo, delta - lo]
    return F.pad(x, pad)


def shortcut_spatial(x: torch.Tensor) -> torch.Tensor:
    """3D-S / 2D-S shortcut for a stride-2 block: average pool window 2, stride 2."""
    return F.avg_pool3d(x, 2, 2) if x.dim() == 5 else F.avg_pool2d(x, 2, 2)


def shortcut_temporal(x: torch.Tensor) -> torch.Tensor:
    """3D-ST shortcut (`is_temporal`): window (2,2,2), stride (1,2,2), SAME over (T, H, W):
    `avg(x[t], x[t+1])` spatially pooled, the last frame alone (TF's SAME pool ignores padding)."""
    return F.avg_pool3d(F.pad(x, (0, 0, 0, 0, 0, 1), mode="replicate"), 2, (1, 2, 2))


class ResBlock(nn.Module):
    """ResBlock A, 3D or 2D: conv(k, s)-BN-ReLU-conv(k)-BN (+ shortcut) -ReLU.

    `shortcut` is "spatial" (3D-S, 2D-S, ResNet3D after the convGRU) or "temporal" (3D-ST, where the
    first axis is time and strides are (1, 2, 2)). With `factorize`, each conv is split into a spatial
    (1, k, k) and a temporal (k, 1, 1) conv, each followed by BN and ReLU, all at the output width.
    """

    def __init__(
        self,
        dims: int,
        cin: int,
        cout: int,
        stride=1,
        kernel=3,
        shortcut: str = "spatial",
        factorize: bool = False,
    ) -> None:
        super().__init__()
        if shortcut not in ("spatial", "temporal"):
            raise ValueError(
                f"ResBlock: shortcut must be 'spatial' or 'temporal', got {shortcut!r}"
            )
        self.cout = cout
        self.downsample = any(s > 1 for s in _tup(stride, dims))
        self.shortcut = shortcut_temporal if shortcut == "temporal" else shortcut_spatial
        if factorize:
            if dims != 3:
                raise ValueError("ResBlock: factorize needs dims=3 (time + 2 spatial axes)")
            sp, tm = (1, kernel, kernel), (kernel, 1, 1)
            self.body = nn.Sequential(
                SlimConvBN(3, cin, cout, sp, stride),
                SlimConvBN(3, cout, cout, tm),
                SlimConvBN(3, cout, cout, sp),
                SlimConvBN(3, cout, cout, tm, relu=False),
            )
        else:
            self.body = nn.Sequential(
                SlimConvBN(dims, cin, cout, kernel, stride),
                SlimConvBN(dims, cout, cout, kernel, relu=False),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        short = self.shortcut(x) if self.downsample else x
        return F.relu(self.body(x) + pad_channels(short, self.cout))


class ResBlock4d(nn.Module):
    """ResBlock A in 4D (`resneta_block_4d`), frame-major (B, T, C, D, H, W); shortcut pool4d.

    `kernel` is the Conv4d kernel: (3,3,3,3) for ResNet4D, (1,3,3,3) for the per-frame CNN of
    ResNet3D-GRU. With `factorize`: (1,3,3,3) and (3,1,1,1) convs alternate (facResNet4D).
    """

    def __init__(self, cin: int, cout: int, stride: int = 1, kernel=3, factorize: bool = False):
        super().__init__()
        self.cout = cout
        self.downsample = stride > 1
        st = (1, stride, stride, stride)
        if factorize:
            sp, tm = (1, 3, 3, 3), (3, 1, 1, 1)
            self.body = nn.Sequential(
                Conv4dBN(cin, cout, sp, st, relu=True),
                Conv4dBN(cout, cout, tm, relu=True),
                Conv4dBN(cout, cout, sp, relu=True),
                Conv4dBN(cout, cout, tm),
            )
        else:
            self.body = nn.Sequential(
                Conv4dBN(cin, cout, kernel, st, relu=True), Conv4dBN(cout, cout, kernel)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        short = pool4d(x) if self.downsample else x
        return F.relu(self.body(x) + pad_channels(short, self.cout, dim=2))


def make_stages(block, cin: int, widths, sizes, stride, **kw) -> tuple[nn.Sequential, int]:
    """`ResNet_Size` blocks per module, `ResNet_FM` widths, stride in the first block of every
    module (module 0 included)."""
    layers = []
    for width, n in zip(widths, sizes, strict=True):
        for i in range(n):
            layers.append(block(cin=cin, cout=width, stride=stride if i == 0 else 1, **kw))
            cin = width
    return nn.Sequential(*layers), cin
