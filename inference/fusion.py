"""Graph fusion: an eval-only inference copy of a model, for the streaming estimator.

`inference_copy(model, dtype, channels_last)` deep-copies a model (the original stays untouched)
and rewrites it for inference:

- every eval-mode batch norm (a per-channel affine map from its running statistics) folded into
  the convolution or linear layer before it (float64 arithmetic, then fp32): `FusedConvBN` for the
  slim conv + BN (+ ReLU) units, `FusedConv4dBN` for Conv4d + BN (the taps concatenated into one
  Conv3d, the BN scale in each tap, the BN shift and the biases of the taps that exist for a frame
  added once per output frame), and the recurrent layers' input BN into their input projection;
- optionally bf16 multiply-adds (`LowpConv`: weights cast once, fp32 in and out, the bias and
  everything between convolutions in fp32) and channels-last 3D layouts;
- the first layer (one input channel) kept fp32 in the default layout (oneDNN's bf16 and
  channels-last kernels are slower there, measured).

The rewritten modules keep the faces the estimator relies on: a fused Conv4d stem still has
`fold` (per frame, cacheable) and `combine`, as the model's own `Conv4dBN`; a recurrent layer
keeps `project`/`step`/`recur`, and its state convolutions say what a zero state gives
(`LowpConv.bias_map`, used by `RecurrentLayer.step` for the first step).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from inference.models.blocks import Conv4dBN, ResBlock4d, SlimConvBN
from inference.models.recurrent import RecurrentLayer

__all__ = ["FusedConv4dBN", "FusedConvBN", "LowpConv", "bn_affine", "folded", "fuse_recurrent",
           "inference_copy", "to_channels_last"]  # fmt: skip


def bn_affine(bn: nn.modules.batchnorm._BatchNorm) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode batch norm as y = scale * x + shift (per channel)."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError(f"{bn}: batch norm without running statistics cannot be folded")
    scale = torch.rsqrt(bn.running_var.double() + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.double()
    shift = -bn.running_mean.double() * scale
    if bn.bias is not None:
        shift = shift + bn.bias.double()
    return scale, shift


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 5:
        return x.contiguous(memory_format=torch.channels_last_3d)
    if x.dim() == 4:
        return x.contiguous(memory_format=torch.channels_last)
    return x


class LowpConv(nn.Module):
    """A convolution whose multiply-adds run in `dtype` (bf16: AMX on CPU, tensor cores on CUDA)
    with fp32 in and out: the bias is added in fp32 after the product (a bf16 bias would round
    it), and everything between convolutions (shift-adds, pools, gates) stays fp32, as autocast
    does, but with the weights cast once instead of at every call."""

    def __init__(
        self,
        conv: nn.Module,
        weight: torch.Tensor,
        bias: torch.Tensor | None,
        dtype: torch.dtype = torch.float32,
        channels_last: bool = False,
    ) -> None:
        super().__init__()
        self.dims = weight.dim() - 2
        self.stride, self.padding = conv.stride, conv.padding
        self.dilation, self.groups = conv.dilation, conv.groups
        w = weight.detach().to(dtype)
        self.channels_last = channels_last and self.dims in (2, 3)
        if self.channels_last:
            w = to_channels_last(w)
        self.register_buffer("weight", w)
        self.register_buffer("bias", None if bias is None else bias.detach().float())
        self.dtype = dtype
        self._fn = torch.nn.functional.conv3d if self.dims == 3 else torch.nn.functional.conv2d

    def forward(self, x: torch.Tensor, with_bias: bool = True, raw: bool = False) -> torch.Tensor:
        """fp32 out, unless `raw` (no bias, the product in `dtype`: its consumer converts)."""
        x = x.to(self.dtype)
        if self.channels_last:
            x = to_channels_last(x)
        if self.dtype == torch.float32:
            b = self.bias if with_bias and not raw else None
            return self._fn(
                x, self.weight, b, self.stride, self.padding, self.dilation, self.groups
            )
        y = self._fn(x, self.weight, None, self.stride, self.padding, self.dilation, self.groups)
        if raw:
            return y
        y = y.float()
        if with_bias and self.bias is not None:
            y = y + self.bias.view((1, -1) + (1,) * self.dims)
        return y

    def bias_map(self) -> torch.Tensor:
        """What the convolution of an all-zero input gives: its bias everywhere (broadcastable)."""
        return self.bias.view((1, -1) + (1,) * self.dims)


def folded(conv: nn.Module, bn: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """conv's weight and bias with the eval BN after it folded in (no BN: as they are)."""
    if bn is None:
        return conv.weight.detach(), None if conv.bias is None else conv.bias.detach()
    scale, shift = bn_affine(bn)
    view = (-1,) + (1,) * (conv.weight.dim() - 1)
    weight = (conv.weight.double() * scale.view(view)).float()
    bias = shift if conv.bias is None else conv.bias.double() * scale + shift
    return weight, bias.float()


class FusedConvBN(nn.Module):
    """conv (no bias) -> eval BN -> optional ReLU as one biased conv (SlimConvBN, Conv3d/2d)."""

    def __init__(self, m: SlimConvBN, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.relu = len(m) > 2
        self.conv = LowpConv(m[0], *folded(m[0], m[1]), dtype, channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        return torch.relu_(y) if self.relu else y


class FusedConv4dBN(nn.Module):
    """Conv4d (per-tap biases) -> eval BN -> optional ReLU: the BN scale is in every tap's kernel
    and bias; the BN shift and the biases of the taps that exist for an output frame are added
    once per output frame (border frames sum fewer taps). `fold` / `combine` split it like
    Conv4d's; `fold` gives the bare product (no bias, in the conv's dtype: cached in bf16) and
    `combine` accumulates in fp32."""

    def __init__(
        self,
        m: Conv4dBN,
        dtype: torch.dtype,
        channels_last: bool,
        out_channels_last: bool | None = None,
    ) -> None:
        super().__init__()
        conv, bn = m[0], m[1]
        self.out_channels_last = channels_last if out_channels_last is None else out_channels_last
        self.relu = len(m) > 2
        scale, shift = bn_affine(bn)
        self.kt, self.cout = len(conv.taps), conv.cout
        self.stride_t = conv.stride[0]
        w = torch.cat([t.weight.double() * scale.view(-1, 1, 1, 1, 1) for t in conv.taps])
        b = torch.stack([t.bias.double() * scale for t in conv.taps])  # (kt, cout)
        self.conv = LowpConv(conv.taps[0], w.float(), None, dtype, channels_last)
        self.register_buffer("tap_bias", b.float())
        self.register_buffer("shift", shift.float())
        self._const: dict[int, torch.Tensor] = {}

    def fold(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, C, D, H, W) -> (B, T, kt, cout, D', H', W'): every tap on every frame."""
        b, t = x.shape[:2]
        y = self.conv(x.flatten(0, 1), raw=True)
        return y.view(b, t, self.kt, self.cout, *y.shape[2:])

    def _constants(self, t: int) -> torch.Tensor:
        """(t, cout, 1, 1, 1): BN shift plus the biases of the taps that exist for each frame."""
        c = self._const.get(t)
        if c is None:
            p = self.kt // 2
            rows = []
            for o in range(t):
                taps = [i for i in range(self.kt) if 0 <= o + i - p < t]
                rows.append(self.shift + self.tap_bias[taps].sum(0) if taps else self.shift)
            c = self._const[t] = torch.stack(rows).view(t, -1, 1, 1, 1)
        return c

    def combine(self, y: torch.Tensor) -> torch.Tensor:
        """Shift-add of the taps (zero frames outside the window) plus constants, ReLU; fp32.
        Output frame o sums tap i of input frame o + i - kt//2 over the frames that exist."""
        kt, t = y.shape[2], y.shape[1]
        p = kt // 2
        if self.out_channels_last:
            # channels innermost, like the conv's output and the next conv's input: the adds run
            # over contiguous channel runs, pools take their channels-last kernels, no reorders
            b, sp = y.shape[0], y.shape[4:]
            out = torch.empty((b, t, *sp, self.cout), dtype=torch.float32, device=y.device)
            out = out.permute(0, 1, 5, 2, 3, 4)
            out.copy_(y[:, :, p])
            out += self._constants(t)
        else:
            out = y[:, :, p].float() + self._constants(t)
        for i in range(kt):
            s = i - p  # input frame = output frame + s
            if i == p or abs(s) >= t:
                continue
            if s > 0:
                out[:, : t - s] += y[:, s:, i]
            else:
                out[:, -s:] += y[:, : t + s, i]
        if self.stride_t > 1:
            out = out[:, :: self.stride_t]
        return torch.relu_(out) if self.relu else out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.combine(self.fold(x))


def pool2(x: torch.Tensor) -> torch.Tensor:
    """avg_pool3d(window 2, stride 2) over the last three axes of (..., C, D, H, W) as three
    pairwise sums of strided views, in any layout (a fresh tensor). Measured: 4-6x faster than
    F.avg_pool3d on (6, 16, 16^3) fp32, channels-last or not; equal to it within fp32 rounding."""
    d, h, w = (2 * (n // 2) for n in x.shape[-3:])
    a = x[..., 0:d:2, :, :] + x[..., 1:d:2, :, :]
    a = a[..., 0:h:2, :] + a[..., 1:h:2, :]
    a = a[..., 0:w:2] + a[..., 1:w:2]
    return a.mul_(0.125)


class FusedResBlock4d(nn.Module):
    """ResBlock4d over fused Conv4d units: the same sum, without the temporaries of the
    model's form: the pool4d shortcut is added into its channel slice of the body's output in
    place (the centred zero channel padding adds nothing elsewhere) and the ReLU runs in place,
    in whatever layout the body gives (channels-last with bf16)."""

    def __init__(self, block: ResBlock4d) -> None:
        super().__init__()
        self.body = block.body
        self.cout = block.cout
        self.downsample = block.downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        if self.downsample:
            short = pool2(x)
            short[:, 1:] += short[:, :-1].clone()
            short *= 0.5  # pool4d: (p[t] + p[t-1]) / 2, p[-1] = 0
        else:
            short = x
        cin = short.shape[2]
        lo = math.ceil((self.cout - cin) / 2)
        y[:, :, lo : lo + cin] += short
        return torch.relu_(y)


def fuse_recurrent(
    layer: RecurrentLayer,
    dtype: torch.dtype,
    channels_last: bool,
    x_dtype: torch.dtype,
    x_channels_last: bool,
) -> None:
    """Fold the input BN into the input projection and make the convolutions low-precision, in
    place. The zero-state first step is the layer's own (`RecurrentLayer.step`): the fused state
    convolutions give their bias map for a zero state."""
    if layer.dims:  # convolutional cell; the fully connected ones stay fp32 nn.Linear (tiny)
        layer.x_proj = LowpConv(layer.x_proj, *folded(layer.x_proj, layer.x_bn), x_dtype,
                                x_channels_last)  # fmt: skip
        layer.h_gates = LowpConv(layer.h_gates, *folded(layer.h_gates, None), dtype,
                                 channels_last)  # fmt: skip
        if layer.kind == "gru":
            layer.h_cand = LowpConv(layer.h_cand, *folded(layer.h_cand, None), dtype,
                                    channels_last)  # fmt: skip
    else:
        w, b = folded(layer.x_proj, layer.x_bn)
        fused = nn.Linear(w.shape[1], w.shape[0]).to(w.device)
        fused.weight.data.copy_(w)
        fused.bias.data.copy_(b)
        layer.x_proj = fused.requires_grad_(False)
    layer.x_bn = nn.Identity()


def inference_copy(
    model: nn.Module,
    dtype: torch.dtype = torch.float32,
    channels_last: bool = False,
    first_fp32: bool = True,
    blocks: bool = True,
) -> nn.Module:
    """An eval-only copy of `model`: every BN folded into the layer before it, convolutions
    multiplying in `dtype` (see LowpConv). With `first_fp32` the first layer (one input channel:
    oneDNN's bf16 and channels-last kernels are slower there than plain fp32, measured; it runs
    once per frame) stays fp32 in the default layout. With `blocks` (issue #13) the 4D
    residual blocks become FusedResBlock4d and a Conv4d stem's output is channels-last with the
    rest; `blocks=False` is the earlier form, kept for before/after benchmarks. Raises if a batch norm is left unfolded (a
    model this code does not know)."""
    fused = copy.deepcopy(model).eval()
    for p in fused.parameters():
        p.requires_grad_(False)
    first = [first_fp32]

    def kind() -> tuple[torch.dtype, bool]:
        if first[0]:
            first[0] = False
            return torch.float32, False
        return dtype, channels_last

    for parent in list(fused.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, Conv4dBN):
                # the stem's output is channels-last like everything after it (its cached taps
                # are kept channels-last by the estimator: the shift-add reads them in order)
                out_cl = channels_last if blocks else None
                setattr(parent, name, FusedConv4dBN(child, *kind(), out_channels_last=out_cl))
            elif isinstance(child, SlimConvBN):
                setattr(parent, name, FusedConvBN(child, *kind()))
            elif isinstance(child, RecurrentLayer):
                fuse_recurrent(child, dtype, channels_last, *kind())
            elif isinstance(child, nn.Conv2d | nn.Conv3d):  # a conv without BN after it
                setattr(parent, name, LowpConv(child, *folded(child, None), *kind()))
    for parent in list(fused.modules()):
        for name, child in list(parent.named_children()):
            if (
                blocks
                and isinstance(child, ResBlock4d)
                and all(isinstance(m, FusedConv4dBN) for m in child.body)
            ):
                setattr(parent, name, FusedResBlock4d(child))
    bad = [n for n, m in fused.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if bad:
        raise ValueError(f"inference_copy: batch norms left unfolded: {', '.join(bad)}")
    return fused
