"""The streaming force estimator: raw OCT volumes in one at a time, one force estimate out.

Why it is faster than the plain forward of the window per volume, while computing the same:

- Preprocessing runs once per frame, as the fixed operator of `inference.preprocess` (one matrix
  product along depth, then min-max), and the window keeps preprocessed frames.
- Per-frame work is cached across the overlapping windows wherever it is exactly per-frame:
  ResNet4D's stem (every temporal tap's 3D convolution of a frame is computed once, at the first
  estimate after the frame arrives; the window's stem output is the shift-add of the cached
  taps), and for models with a
  per-frame first part (`frame_stem`: facResNet4D's spatial stem, ResNet3D-GRU's stem, the
  convGRU's input convolutions) that part's output per frame. Other models run the plain forward of
  the window.
- An inference copy of the model has every batch norm (eval mode: a per-channel affine map from
  its running statistics) folded into the convolution or linear layer before it, Conv4d taps
  concatenated once, the first recurrent step specialised for its zero state (a convolution of
  zeros is its bias), optionally bf16 multiply-adds (CPUs with AMX, CUDA; fp32 between layers)
  and channels-last 3D layouts.

The original model is kept untouched: `reference()` is its plain fp32 forward on the current
window. `reuse=False, fuse=False, bf16=False` gives the naive estimator (eager fp32 forward of
the whole window per estimate) that `rig bench serve` compares against.
"""

from __future__ import annotations

import copy
import time
import types
from pathlib import Path

import numpy as np
import torch
from torch import nn

from inference import preprocess as pp
from inference.models.blocks import Conv4dBN, SlimConvBN
from inference.models.recurrent import RecurrentLayer


def amx_available() -> bool:
    """True when this CPU has AMX tiles for bf16 (torch's capability or /proc/cpuinfo says so)."""
    try:
        if "AMX" in torch.backends.cpu.get_cpu_capability().upper():
            return True
    except Exception:  # older torch: no capability query
        pass
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags


def resolve_bf16(bf16: bool | str, device: torch.device) -> bool:
    """`"auto"`: bf16 on CUDA cards that support it and on CPUs with AMX, fp32 elsewhere."""
    if bf16 == "auto":
        if device.type == "cuda":
            return bool(torch.cuda.is_bf16_supported())
        return device.type == "cpu" and amx_available()
    if isinstance(bf16, str):
        raise ValueError(f"bf16 = {bf16!r}: must be True, False or 'auto'")
    return bool(bf16)


# ---------------------------------------------------------------- inference copy of a model


def _bn_affine(bn: nn.modules.batchnorm._BatchNorm) -> tuple[torch.Tensor, torch.Tensor]:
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


def _to_channels_last(x: torch.Tensor) -> torch.Tensor:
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
            w = _to_channels_last(w)
        self.register_buffer("weight", w)
        self.register_buffer("bias", None if bias is None else bias.detach().float())
        self.dtype = dtype
        self._fn = torch.nn.functional.conv3d if self.dims == 3 else torch.nn.functional.conv2d

    def forward(self, x: torch.Tensor, with_bias: bool = True, raw: bool = False) -> torch.Tensor:
        """fp32 out, unless `raw` (no bias, the product in `dtype`: its consumer converts)."""
        x = x.to(self.dtype)
        if self.channels_last:
            x = _to_channels_last(x)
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


def _folded(conv: nn.Module, bn: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """conv's weight and bias with the eval BN after it folded in (no BN: as they are)."""
    if bn is None:
        return conv.weight.detach(), None if conv.bias is None else conv.bias.detach()
    scale, shift = _bn_affine(bn)
    view = (-1,) + (1,) * (conv.weight.dim() - 1)
    weight = (conv.weight.double() * scale.view(view)).float()
    bias = shift if conv.bias is None else conv.bias.double() * scale + shift
    return weight, bias.float()


class FusedConvBN(nn.Module):
    """conv (no bias) -> eval BN -> optional ReLU as one biased conv (SlimConvBN, Conv3d/2d)."""

    def __init__(self, m: SlimConvBN, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.relu = len(m) > 2
        self.conv = LowpConv(m[0], *_folded(m[0], m[1]), dtype, channels_last)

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
        scale, shift = _bn_affine(bn)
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


def _fuse_recurrent(
    layer: RecurrentLayer,
    dtype: torch.dtype,
    channels_last: bool,
    x_dtype: torch.dtype,
    x_channels_last: bool,
) -> None:
    """Fold the input BN into the input projection, low-precision convs, zero-state first step."""
    if layer.dims:  # convolutional cell; the fully connected ones stay fp32 nn.Linear (tiny)
        layer.x_proj = LowpConv(layer.x_proj, *_folded(layer.x_proj, layer.x_bn), x_dtype,
                                x_channels_last)  # fmt: skip
        layer.h_gates = LowpConv(layer.h_gates, *_folded(layer.h_gates, None), dtype,
                                 channels_last)  # fmt: skip
        if layer.kind == "gru":
            layer.h_cand = LowpConv(layer.h_cand, *_folded(layer.h_cand, None), dtype,
                                    channels_last)  # fmt: skip
    else:
        w, b = _folded(layer.x_proj, layer.x_bn)
        fused = nn.Linear(w.shape[1], w.shape[0]).to(w.device)
        fused.weight.data.copy_(w)
        fused.bias.data.copy_(b)
        layer.x_proj = fused.requires_grad_(False)
    layer.x_bn = nn.Identity()
    layer.recur = types.MethodType(_recur_zero_start, layer)


def _bias_map(m: nn.Module, like: torch.Tensor) -> torch.Tensor:
    """What `m` gives for an all-zero input: its bias at every position."""
    if isinstance(m, LowpConv):
        return m.bias_map()
    return m.bias.view((1, -1) + (1,) * (like.dim() - 2))


def _recur_zero_start(self: RecurrentLayer, xp: torch.Tensor) -> torch.Tensor:
    """RecurrentLayer.recur with the first step specialised: the state is zero there, so the
    state convolutions give their biases and u*h, c*f vanish (the same numbers, without the two
    largest convolutions of that step)."""
    f = self.hidden
    out = []
    h = c = None
    for t in range(xp.shape[1]):
        x = xp[:, t]
        if self.kind == "gru":
            if h is None:
                ru = torch.sigmoid(x[:, : 2 * f] + _bias_map(self.h_gates, x))
                u = ru[:, f:]
                cand = torch.tanh(x[:, 2 * f :] + _bias_map(self.h_cand, x))
                h = (1 - u) * cand
            else:
                ru = torch.sigmoid(x[:, : 2 * f] + self.h_gates(h))
                r, u = ru[:, :f], ru[:, f:]
                cand = torch.tanh(x[:, 2 * f :] + self.h_cand(r * h))
                h = u * h + (1 - u) * cand
        else:
            z = x + (_bias_map(self.h_gates, x) if h is None else self.h_gates(h))
            j, i, fg, o = z.split(f, dim=1)
            ij = torch.sigmoid(i) * torch.tanh(j)
            c = ij if c is None else c * torch.sigmoid(fg + 1.0) + ij
            h = torch.sigmoid(o) * torch.tanh(c)
        out.append(h)
    return torch.stack(out, dim=1)


def inference_copy(
    model: nn.Module,
    dtype: torch.dtype = torch.float32,
    channels_last: bool = False,
    first_fp32: bool = True,
) -> nn.Module:
    """An eval-only copy of `model`: every BN folded into the layer before it, convolutions
    multiplying in `dtype` (see LowpConv). With `first_fp32` the first layer (one input channel:
    oneDNN's bf16 and channels-last kernels are slower there than plain fp32, measured; it runs
    once per frame) stays fp32 in the default layout. Raises if a batch norm is left unfolded (a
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
                setattr(parent, name, FusedConv4dBN(child, *kind()))
            elif isinstance(child, SlimConvBN):
                setattr(parent, name, FusedConvBN(child, *kind()))
            elif isinstance(child, RecurrentLayer):
                _fuse_recurrent(child, dtype, channels_last, *kind())
            elif isinstance(child, nn.Conv2d | nn.Conv3d):  # a conv without BN after it
                setattr(parent, name, LowpConv(child, *_folded(child, None), *kind()))
    bad = [n for n, m in fused.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if bad:
        raise ValueError(f"inference_copy: batch norms left unfolded: {', '.join(bad)}")
    return fused


# ---------------------------------------------------------------- window storage


class _Ring:
    """The newest `n` items, oldest first, as a contiguous view: every item is stored twice
    (slots k and k + n) so that any n consecutive slots hold a whole window."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.buf: torch.Tensor | None = None
        self.count = 0

    def reset(self) -> None:
        self.count = 0

    def push(self, item: torch.Tensor) -> None:
        if self.buf is None or self.buf.shape[1:] != item.shape or self.buf.dtype != item.dtype:
            self.buf = item.new_zeros((2 * self.n, *item.shape))
        k = self.count % self.n
        self.buf[k].copy_(item)
        self.buf[k + self.n].copy_(item)
        self.count += 1

    def full(self) -> bool:
        return self.count >= self.n

    def window(self) -> torch.Tensor:
        """(n, *item) oldest first; valid once full()."""
        if not self.full():
            raise RuntimeError(f"window: {self.count} of {self.n} frames held")
        k = self.count % self.n
        return self.buf[k : k + self.n]

    def item(self, j: int) -> torch.Tensor:
        """Item number j (0 = first pushed since reset); one of the newest n."""
        if not self.count - self.n <= j < self.count:
            raise IndexError(
                f"item {j}: the ring holds items {self.count - self.n}..{self.count - 1}"
            )
        return self.buf[j % self.n]

    def newest(self) -> torch.Tensor:
        return self.buf[(self.count - 1) % self.n]


# ---------------------------------------------------------------- the estimator


MODES = ("stem-taps", "frames", "single", "window")


class StreamingEstimator:
    """`push(data, frame_index, t_ns)` one raw (32, 32, 430) uint16 volume at a time; `ready()`
    once `history` frames are held; `estimate()` the force (N) for time t + horizon of the newest
    window. The protocol of `rig.serve.EstimateService`.

    A frame index that does not grow (a new experiment or a restarted stream) resets the window,
    so a window never mixes experiments; `reset()` does the same explicitly. Missing frame
    indices (volumes dropped upstream) are counted in `gaps`; the window then holds the newest
    `history` volumes received.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        history: int | None = None,
        horizon: int = 0,
        representation: str | None = None,
        depth: int = 32,
        device: str | torch.device = "cpu",
        bf16: bool | str = "auto",
        channels_last: bool | str = "auto",
        reuse: bool = True,
        fuse: bool = True,
        compile: bool = False,
        model_name: str | None = None,
        threads: int | None = None,
    ) -> None:
        if threads is not None:  # process-wide: torch has one intra-op pool
            if threads < 1:
                raise ValueError(f"threads = {threads}: must be >= 1")
            torch.set_num_threads(int(threads))
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.model_name = model_name or getattr(model, "name", type(model).__name__)
        kind = getattr(model, "input_kind", "volume")
        self.single = kind.endswith("1")
        self.history = 1 if self.single else int(history or getattr(model, "history", 6))
        if self.history < 1:
            raise ValueError(f"history = {self.history}: must be >= 1")
        self.horizon = int(horizon)
        if self.horizon < 0:
            raise ValueError(f"horizon = {self.horizon}: must be >= 0")
        self.representation = representation or kind
        base = self.representation.removesuffix("1")
        if base not in ("volume", "pseudo", "depth"):
            raise ValueError(
                f"representation {self.representation!r}: must be volume, pseudo or depth "
                f"(or their single-frame forms with a trailing 1)"
            )
        self.base = base
        self.depth = int(depth)
        self.bf16 = resolve_bf16(bf16, self.device)
        self.dtype = torch.bfloat16 if self.bf16 else torch.float32
        if channels_last == "auto":
            channels_last = self.bf16  # measured: pays with bf16 (oneDNN AMX kernels), not fp32
        self.channels_last = bool(channels_last) and fuse
        self.fuse = fuse
        self.net = (
            inference_copy(self.model, self.dtype, self.channels_last) if fuse else self.model
        )
        # unfused bf16 (a baseline): autocast does the casting
        self._autocast = self.bf16 and not fuse
        self.mode = self._choose_mode(reuse)
        self._rest = self._rest_fn()
        if compile:
            self._rest = torch.compile(self._rest, dynamic=False)
        self.compiled = bool(compile)
        self._frames = _Ring(self.history)  # preprocessed frames (float32), for reference()
        self._codes = _Ring(self.history)  # per-frame encodings (modes stem-taps, frames)
        self.pushed = 0
        self.gaps = 0
        self.restarts = 0
        self.last_frame_index: int | None = None
        self.last_t_ns: int | None = None
        self.preprocess_ns = 0
        self.encode_ns = 0
        self.encoded_last = 0
        self.encoded_total = 0
        self._encoded = 0  # frames (counted as _frames.count) whose per-frame layers ran
        self.compute_ns = 0

    # -- construction

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str = "cpu",
        bf16: bool | str = "auto",
        compile: bool = False,
        **kw,
    ) -> StreamingEstimator:
        """From a training checkpoint of `inference.train` (EMA weights, p, f, representation,
        preprocessing parameters), read by `inference.checkpoint` (weights_only; anything that
        is not one of our checkpoints is an `inference.checkpoint.CheckpointError`)."""
        from inference.checkpoint import load_model

        model, ckpt = load_model(path, device)
        prep = ckpt.get("preprocessing") or {}
        return cls(
            model,
            history=int(ckpt["p"]),
            horizon=int(ckpt["f"]),
            representation=ckpt.get("representation"),
            depth=int(prep.get("depth", 32)),
            device=device,
            bf16=bf16,
            compile=compile,
            model_name=str(ckpt["model"]),
            **kw,
        )

    def _choose_mode(self, reuse: bool) -> str:
        if self.single:
            return "single"
        if not reuse:
            return "window"
        net = self.net
        stem = getattr(net, "stem", None)
        if (
            not getattr(net, "frame_stem", False)
            and isinstance(stem, FusedConv4dBN | Conv4dBN)
            and hasattr(net, "_trunk")
        ):
            return "stem-taps"
        if getattr(net, "frame_stem", False):
            return "frames"
        return "window"

    def _rest_fn(self):
        """What runs per estimate on the window of cached encodings (or of frames)."""
        net = self.net
        if self.mode == "frames":
            return net.forward_encoded
        if self.mode != "stem-taps":
            return net
        if self.fuse:
            stem = net.stem

            def rest(codes: torch.Tensor) -> torch.Tensor:
                return net._trunk(stem.combine(codes))

        else:  # the model's own Conv4dBN: Conv4d, then BatchNorm4d
            conv, after = net.stem[0], net.stem[1:]

            def rest(codes: torch.Tensor) -> torch.Tensor:
                return net._trunk(after(conv.combine(codes)))

        return rest

    # -- the protocol

    def reset(self) -> None:
        """Forget the window (a new experiment starts)."""
        self._frames.reset()
        self._codes.reset()
        self._encoded = 0
        self.last_frame_index = None

    def ready(self) -> bool:
        return self._frames.full()

    def preprocess(self, data: np.ndarray) -> torch.Tensor:
        """One raw volume (H, W, n_depth) -> the model's frame (float32, on the device)."""
        if self.base == "volume":
            if self.device.type == "cpu":  # the datasets' own numpy operator, bit for bit
                v = pp.normalize_minmax(pp.downsample_depth(np.asarray(data), depth=self.depth))
                return torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
            x = torch.from_numpy(np.asarray(data, dtype=np.float32)).to(self.device)
            y = pp.downsample_depth(x, depth=self.depth)
            if np.issubdtype(np.asarray(data).dtype, np.integer):  # as the numpy operator does:
                info = np.iinfo(np.asarray(data).dtype)  # cubic overshoot clipped to the range
                y = y.clamp_(info.min, info.max)
            return pp.normalize_minmax(y)
        dmap = pp.depth_map(np.asarray(data))
        if self.base == "pseudo":
            dmap = pp.pseudo_volume(dmap, depth=self.depth)
        return torch.from_numpy(np.ascontiguousarray(dmap, dtype=np.float32)).to(self.device)

    @torch.inference_mode()
    def push(self, data: np.ndarray, frame_index: int = -1, t_ns: int = 0) -> None:
        """Preprocess one raw volume into the window (cheap). Its per-frame layers run at the
        next estimate, batched with any other frames pushed since (frames that leave the window
        before an estimate are never encoded)."""
        frame_index = int(frame_index)
        if frame_index >= 0 and self.last_frame_index is not None:
            if frame_index <= self.last_frame_index:
                self.restarts += 1
                self.reset()
            elif frame_index > self.last_frame_index + 1:
                self.gaps += frame_index - self.last_frame_index - 1
        t0 = time.monotonic_ns()
        self._frames.push(self.preprocess(data))
        self.preprocess_ns = time.monotonic_ns() - t0
        self.pushed += 1
        self.last_frame_index = frame_index if frame_index >= 0 else None
        self.last_t_ns = int(t_ns)

    def _encode_pending(self) -> int:
        """Encode the window's frames not encoded yet (one batched call); how many."""
        if self.mode not in ("stem-taps", "frames"):
            return 0
        n = self._frames.count
        first = max(self._encoded, n - self.history)
        if first >= n:
            return 0
        frames = torch.stack([self._frames.item(j) for j in range(first, n)])
        codes = self._encode(frames)
        for code in codes:
            self._codes.push(code)
        self._encoded = n
        self.encoded_total += n - first
        return n - first

    def _encode(self, frames: torch.Tensor) -> torch.Tensor | None:
        """The cached per-frame part of preprocessed frames (k, ...) -> (k, ...) codes."""
        if self.mode not in ("stem-taps", "frames"):
            return None
        x = frames[None]
        with self._precision():
            if self.mode == "stem-taps":
                fold = self.net.stem.fold if self.fuse else self.net.stem[0].fold
                return fold(x.unsqueeze(2))[0]
            return self.net.encode_frames(x)[0]

    def _precision(self):
        return torch.autocast(self.device.type, torch.bfloat16, enabled=self._autocast)

    @torch.inference_mode()
    def estimate(self) -> float:
        """The force (N) the model gives for the newest window."""
        t0 = time.monotonic_ns()
        if not self.ready():
            raise RuntimeError(
                f"estimate: the window holds {self._frames.count} of {self.history} frames"
            )
        self.encoded_last = self._encode_pending()
        self.encode_ns = time.monotonic_ns() - t0
        with self._precision():
            if self.mode in ("stem-taps", "frames"):
                y = self._rest(self._codes.window()[None])
            elif self.mode == "single":
                y = self._rest(self._frames.newest()[None])
            else:
                y = self._rest(self._frames.window()[None])
        force = float(y.float().reshape(-1)[0])
        self.compute_ns = time.monotonic_ns() - t0
        return force

    @torch.inference_mode()
    def reference(self) -> float:
        """The untouched model's plain fp32 forward on the current window (the yardstick)."""
        x = self._frames.newest()[None] if self.single else self._frames.window()[None]
        model = self.model.float()
        return float(model(x.float()).reshape(-1)[0])

    def window(self) -> torch.Tensor:
        """The preprocessed frames of the current window (history, ...), oldest first."""
        return self._frames.window().clone()

    def describe(self) -> dict:
        return {
            "model": self.model_name,
            "p": self.history,
            "f": self.horizon,
            "representation": self.representation,
            "device": str(self.device),
            "bf16": self.bf16,
            "channels_last": self.channels_last,
            "fused": self.fuse,
            "reuse": self.mode,
            "compiled": self.compiled,
            "threads": torch.get_num_threads(),
        }


def flops_per_estimate(est: StreamingEstimator, raw: np.ndarray | None = None) -> dict:
    """FLOPs (2 per multiply-add, torch's FlopCounterMode) of one estimate on an encoded window,
    of the per-frame work of one new frame (`push` plus its encoding at the next estimate;
    preprocessing included when a raw volume is given) and of the plain forward of the whole
    window, on the estimator's current window."""
    from torch.utils.flop_counter import FlopCounterMode

    if not est.ready():
        raise RuntimeError("flops_per_estimate: push a full window first")
    with torch.inference_mode():
        est._encode_pending()  # the window's frames encoded: what follows is one estimate's own
        with FlopCounterMode(display=False) as fc:
            est.estimate()
        estimate = float(fc.get_total_flops())
        with FlopCounterMode(display=False) as fc:
            frame = est.preprocess(raw) if raw is not None else est._frames.newest()
            est._encode(frame[None])
        push = float(fc.get_total_flops())
        if raw is not None and est.base == "volume" and est.device.type == "cpu":
            # the depth operator ran in numpy, out of FlopCounterMode's sight: one product
            raw = np.asarray(raw)
            push += 2.0 * raw.size * est.depth
        x = est._frames.newest() if est.single else est._frames.window()
        with FlopCounterMode(display=False) as fc:
            est.model(x[None].float())
        window = float(fc.get_total_flops())
    return {"estimate": estimate, "push": push, "window_forward": window}
