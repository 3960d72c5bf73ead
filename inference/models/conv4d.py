"""4D convolution as the original's per-temporal-tap 3D convolutions (conv4d.py of the TF code).

Layout is frame-major, `(B, T, C, D, H, W)`: the fold `(B*T, C, D, H, W)` is then a free view, so
frame-independent work (every tap's 3D convolution) runs as one batched Conv3d and a streaming
estimator can reuse it per frame. Each tap keeps its own kernel *and bias*, as in the original:
an output frame sums the taps whose input frame exists, so border frames get fewer bias terms
(zero temporal padding, "same" length).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _tuple4(v: int | tuple[int, ...]) -> tuple[int, int, int, int]:
    t = (v,) * 4 if isinstance(v, int) else tuple(v)
    if len(t) != 4:
        raise ValueError(f"Conv4d: expected 4 values (t, d, h, w), got {v!r}")
    return t  # type: ignore[return-value]


class Conv4d(nn.Module):
    """`y[o] = sum_i conv3d_i(x[o*st + i - kt//2])` over existing frames; input (B, T, C, D, H, W).

    Spatial padding is "same" (k//2 per side; TF pads stride-2 convs asymmetrically, which shifts the
    grid by one voxel but gives the same sizes). Taps are Glorot-uniform with zero bias, as TF's
    `tf.layers.conv3d` defaults.
    """

    def __init__(self, cin: int, cout: int, kernel=3, stride=1) -> None:
        super().__init__()
        self.kernel = _tuple4(kernel)
        self.stride = _tuple4(stride)
        self.cin, self.cout = cin, cout
        k, s = self.kernel, self.stride
        self.taps = nn.ModuleList(
            nn.Conv3d(cin, cout, k[1:], s[1:], padding=tuple(x // 2 for x in k[1:]), bias=True)
            for _ in range(k[0])
        )
        for tap in self.taps:
            nn.init.xavier_uniform_(tap.weight)
            nn.init.zeros_(tap.bias)

    def extra_repr(self) -> str:
        return f"{self.cin}, {self.cout}, kernel={self.kernel}, stride={self.stride}"

    def fold(self, x: torch.Tensor) -> torch.Tensor:
        """Every tap on every frame: (B, T, C, D, H, W) -> (B, T, kt, cout, D', H', W')."""
        b, t = x.shape[:2]
        if len(self.taps) == 1:
            w, bias = self.taps[0].weight, self.taps[0].bias
        else:
            w = torch.cat([tap.weight for tap in self.taps])
            bias = torch.cat([tap.bias for tap in self.taps])
        tap = self.taps[0]
        y = F.conv3d(x.flatten(0, 1), w, bias, tap.stride, tap.padding)
        return y.view(b, t, len(self.taps), self.cout, *y.shape[2:])

    def combine(self, y: torch.Tensor) -> torch.Tensor:
        """Shift-add the taps: (B, T, kt, cout, ...) -> (B, T', cout, ...)."""
        kt, t = y.shape[2], y.shape[1]
        if kt == 1:
            out = y[:, :, 0]
        else:
            p = kt // 2
            # zero frames before and after, so tap i of output o reads input frame o + i - p
            pad = [0, 0] * (y.dim() - 2) + [p, kt - 1 - p]
            yp = F.pad(y, pad)
            out = sum(yp[:, i : i + t, i] for i in range(kt))
        return out[:, :: self.stride[0]] if self.stride[0] > 1 else out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.combine(self.fold(x))

    def forward_loop(self, x: torch.Tensor) -> torch.Tensor:
        """The original's loop over output frames and taps (slow; the reference for the fold form)."""
        t, kt = x.shape[1], len(self.taps)
        frames = []
        for o in range(0, t, self.stride[0]):
            acc = None
            for i in range(kt):
                j = o + i - kt // 2
                if 0 <= j < t:
                    y = self.taps[i](x[:, j])
                    acc = y if acc is None else acc + y
            frames.append(acc)
        return torch.stack(frames, dim=1)


class BatchNorm4d(nn.BatchNorm3d):
    """Per-channel batch norm of (B, T, C, D, H, W): statistics over B, T, D, H, W (eps 1e-4)."""

    def __init__(self, channels: int, eps: float = 1e-4, momentum: float = 0.1) -> None:
        super().__init__(channels, eps=eps, momentum=momentum)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.flatten(0, 1)).view(x.shape)


def pool4d(x: torch.Tensor) -> torch.Tensor:
    """The original's 4D average pool, window (2,2,2,2), strides (1,2,2,2), SAME, causal in time:
    `out[t] = (avgpool3d_2(x[t-1]) + avgpool3d_2(x[t])) / 2` with `x[-1] = 0` (frame 0 halved)."""
    b, t = x.shape[:2]
    p = F.avg_pool3d(x.flatten(0, 1), 2, 2)
    p = p.view(b, t, *p.shape[1:])
    prev = F.pad(p[:, :-1], [0, 0] * (p.dim() - 2) + [1, 0])
    return (p + prev) * 0.5
