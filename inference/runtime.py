"""The streaming force estimator: raw OCT volumes in one at a time, one force estimate out.

Why it is faster than the plain forward of the window per volume, while computing the same:

- Preprocessing runs once per frame, as `inference.preprocess.model_frame` (the function the
  training datasets run: one matrix product along depth, then min-max), and the window keeps
  preprocessed frames.
- Per-frame work is cached across the overlapping windows wherever it is exactly per-frame:
  ResNet4D's stem (every temporal tap's 3D convolution of a frame is computed once, at the first
  estimate after the frame arrives; the window's stem output is the shift-add of the cached
  taps: the model's `tap_stem`, `stem.fold` / `stem.combine` and `trunk`), and for models with a
  per-frame first part (`frame_stem`: facResNet4D's spatial stem, ResNet3D-GRU's stem, the
  convGRU's input convolutions) that part's output per frame (`encode_frames` /
  `forward_encoded`). Other models run the plain forward of the window.
- An inference copy of the model (`inference.fusion.inference_copy`: batch norms folded, Conv4d
  taps concatenated, optionally bf16 multiply-adds and channels-last layouts) runs the rest.

The original model is kept untouched: `reference()` is its plain fp32 forward on the current
window. `reuse=False, fuse=False, bf16=False` gives the naive estimator (eager fp32 forward of
the whole window per estimate) that `rig bench serve` compares against.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from inference import preprocess as pp
from inference.fusion import inference_copy

__all__ = ["MODES", "StreamingEstimator", "amx_available", "flops_per_estimate",
           "inference_copy", "resolve_bf16"]  # fmt: skip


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


MODES = ("stem-taps", "frames", "single", "window", "state")
MAX_GAP = 3  # a stateful model's state is reset after more missing frames than this (50 ms)
MAX_UNSTEPPED = 64  # frames a stateful model holds unstepped before push() steps them itself


class StreamingEstimator:
    """`push(data, frame_index, t_ns)` one raw (32, 32, 430) uint16 volume at a time; `ready()`
    once `history` frames are held; `estimate()` the force (N) for time t + horizon of the newest
    window. The protocol of `rig.serve.EstimateService`.

    A frame index that does not grow (a new experiment or a restarted stream) resets the window,
    so a window never mixes experiments; `reset()` does the same explicitly. Missing frame
    indices (volumes dropped upstream) are counted in `gaps`; the window then holds the newest
    `history` volumes received.

    A stateful model (`model.stateful`, mode "state": cgru-resnet3d-stream) carries its hidden
    state instead of a window: every pushed frame is one recurrent step (run at the next
    estimate, the frames pushed since then in order), and an estimate is the trunk on the
    newest state. `history` is its warm-up: `ready()` once that many frames were stepped since
    the last reset. Besides the resets above, more than `max_gap` missing frames reset it
    (counted in `state_resets`): a state that skipped them would describe a world gone by.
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
        blocks: bool = True,
        freeze: bool | str = "auto",
        max_gap: int = MAX_GAP,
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
        self.base = pp.base_representation(self.representation)  # ValueError for unknown ones
        self.depth = int(depth)
        self.bf16 = resolve_bf16(bf16, self.device)
        self.dtype = torch.bfloat16 if self.bf16 else torch.float32
        if channels_last == "auto":
            channels_last = self.bf16  # measured: pays with bf16 (oneDNN AMX kernels), not fp32
        self.channels_last = bool(channels_last) and fuse
        self.fuse = fuse
        self.net = (
            inference_copy(self.model, self.dtype, self.channels_last, blocks=blocks)
            if fuse
            else self.model
        )
        # unfused bf16 (a baseline): autocast does the casting
        self._autocast = self.bf16 and not fuse
        self.mode = self._choose_mode(reuse)
        self._taps_cl = self.mode == "stem-taps" and self.channels_last and blocks
        self.blocks = bool(blocks) and fuse
        self._rest = self._rest_fn()
        if compile:
            self._rest = torch.compile(self._rest, dynamic=False)
        self.compiled = bool(compile)
        if freeze == "auto":  # measured: pays for ResNet4D's per-estimate network (see docs)
            freeze = self.mode == "stem-taps" and fuse and self.device.type == "cpu"
        self.freeze = bool(freeze) and not self.compiled
        self._frozen = None  # the traced, frozen rest: built at the first estimate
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
        self.max_gap = int(max_gap)
        self._state: torch.Tensor | None = None  # mode "state": the carried hidden state
        self._unstepped: list[torch.Tensor] = []  # mode "state": frames pushed, not stepped yet
        self._stepped = 0  # mode "state": frames stepped since the last reset
        self.state_resets = 0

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
        if getattr(self.net, "stateful", False):
            return "state"
        if getattr(self.net, "tap_stem", False):
            return "stem-taps"
        if getattr(self.net, "frame_stem", False):
            return "frames"
        return "window"

    def _rest_fn(self):
        """What runs per estimate on the window of cached encodings (or of frames)."""
        net = self.net
        if self.mode == "frames":
            return net.forward_encoded
        if self.mode != "stem-taps":
            return net
        stem, trunk = net.stem, net.trunk  # fused or the model's own Conv4dBN: the same faces

        def rest(codes: torch.Tensor) -> torch.Tensor:
            return trunk(stem.combine(codes))

        return rest

    # -- the protocol

    def reset(self) -> None:
        """Forget the window (a new experiment starts)."""
        self._frames.reset()
        self._codes.reset()
        self._encoded = 0
        self.last_frame_index = None
        self._state, self._stepped = None, 0
        self._unstepped.clear()

    def ready(self) -> bool:
        if self.mode == "state":
            return self._stepped + len(self._unstepped) >= self.history
        return self._frames.full()

    def preprocess(self, data: np.ndarray) -> torch.Tensor:
        """One raw volume (H, W, n_depth) -> the model's frame (float32, on the device): the
        training datasets' `inference.preprocess.model_frame` (bit for bit on the CPU)."""
        if self.device.type == "cpu":
            return torch.from_numpy(pp.model_frame(data, self.base, self.depth))
        return pp.model_frame(data, self.base, self.depth, device=self.device)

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
                missing = frame_index - self.last_frame_index - 1
                self.gaps += missing
                if self.mode == "state" and missing > self.max_gap:
                    self.state_resets += 1
                    self.reset()
        t0 = time.monotonic_ns()
        frame = self.preprocess(data)
        self._frames.push(frame)
        if self.mode == "state":
            self._unstepped.append(frame)
            if len(self._unstepped) >= MAX_UNSTEPPED:  # pushed without estimates: bounded
                self._advance()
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
            # stem taps (kt, C, D, H, W) kept channels-last, (kt, D, H, W, C): the shift-add
            # and the first block then read and write channels in order (one reorder per frame)
            self._codes.push(code.permute(0, 2, 3, 4, 1) if self._taps_cl else code)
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
                return self.net.stem.fold(x.unsqueeze(2))[0]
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
                codes = self._codes.window()
                if self._taps_cl:
                    codes = codes.permute(0, 1, 5, 2, 3, 4)
                y = self._frozen_rest(codes[None]) if self.freeze else self._rest(codes[None])
            elif self.mode == "state":
                y = self._step_unstepped()
            elif self.mode == "single":
                y = self._rest(self._frames.newest()[None])
            else:
                y = self._rest(self._frames.window()[None])
        force = float(y.float().reshape(-1)[0])
        self.compute_ns = time.monotonic_ns() - t0
        return force

    def _step_unstepped(self) -> torch.Tensor:
        """Mode "state": one recurrent step per frame pushed since the last estimate (their
        input convolutions in one call), then the trunk on the newest state."""
        self.encoded_last = self._advance()
        return self.net.trunk(self._state)

    def _advance(self) -> int:
        """Mode "state": step the frames pushed and not stepped yet; how many."""
        if not self._unstepped:  # nothing new since the last estimate: the same state again
            return 0
        frames = torch.stack(self._unstepped)[None]
        self._unstepped.clear()
        with self._precision():
            z = self.net.encode_frames(frames)
            for t in range(z.shape[1]):
                self._state = self.net.rnn.step(z[:, t], self._state)
        self.encoded_total += z.shape[1]
        self._stepped += z.shape[1]
        return z.shape[1]

    def _frozen_rest(self, x: torch.Tensor) -> torch.Tensor:
        """The per-estimate network traced once (TorchScript) on the window's shape and frozen:
        the same operations without Python between them (weights and per-frame constants
        folded in). Built at the first estimate; the window's shape never changes."""
        if self._frozen is None:
            self._frozen = freeze_rest(self._rest, x)
        return self._frozen(x)

    @torch.inference_mode()
    def reference(self) -> float:
        """The untouched model's plain fp32 forward on the current window (the yardstick). For a
        stateful model, its window form: `history` steps from a zero state (equal to the stream
        right after a reset, before any frame beyond the warm-up)."""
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
            "blocks": self.blocks,
            "frozen": self.freeze,
            "threads": torch.get_num_threads(),
            **({"max_gap": self.max_gap} if self.mode == "state" else {}),
        }


class _Rest(nn.Module):
    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fn(x)


def freeze_rest(fn, example: torch.Tensor):
    """`fn` traced with torch.jit on `example` (the shapes it will always get) and frozen.
    Tracing needs ordinary tensors: it runs outside inference mode, on a copy of the input."""
    import warnings

    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit's deprecation notices
        x = example.clone()
        traced = torch.jit.trace(_Rest(fn).eval(), x, check_trace=False)
        return torch.jit.freeze(traced)


def flops_per_estimate(est: StreamingEstimator, raw: np.ndarray | None = None) -> dict:
    """FLOPs (2 per multiply-add, torch's FlopCounterMode) of one estimate on an encoded window,
    of the per-frame work of one new frame (`push` plus its encoding at the next estimate;
    preprocessing included when a raw volume is given) and of the plain forward of the whole
    window, on the estimator's current window."""
    from torch.utils.flop_counter import FlopCounterMode

    if not est.ready():
        raise RuntimeError("flops_per_estimate: push a full window first")
    if est.mode == "state":
        return _stream_flops(est, raw)
    with torch.inference_mode():
        est._encode_pending()  # the window's frames encoded: what follows is one estimate's own
        frozen, est.freeze = est.freeze, False  # the counter sees no op inside a frozen graph
        try:
            with FlopCounterMode(display=False) as fc:
                est.estimate()
        finally:
            est.freeze = frozen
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


def _stream_flops(est: StreamingEstimator, raw: np.ndarray | None) -> dict:
    """flops_per_estimate for mode "state": a pushed frame costs its input convolutions and its
    recurrent step (each frame is stepped, estimated or not), an estimate the trunk on the
    state. The newest frame is stepped once more to count it: the state moves on by one frame."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode():
        est.estimate()  # everything pushed is stepped
        frame = est.preprocess(raw) if raw is not None else est._frames.newest()
        est._unstepped.append(frame)
        with FlopCounterMode(display=False) as fc:
            est._advance()
        push = float(fc.get_total_flops())
        if raw is not None and est.base == "volume" and est.device.type == "cpu":
            push += 2.0 * np.asarray(raw).size * est.depth  # the depth operator, in numpy
        with FlopCounterMode(display=False) as fc:
            est.net.trunk(est._state)
        estimate = float(fc.get_total_flops())
        with FlopCounterMode(display=False) as fc:
            est.model(est._frames.window()[None].float())
        window = float(fc.get_total_flops())
    return {"estimate": estimate, "push": push, "window_forward": window}
