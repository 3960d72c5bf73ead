"""Training and evaluating stateful models (`ModelInfo.stateful`, e.g. cgru-resnet3d-stream) as
they run live: over whole experiments, one frame after another, with the hidden state carried.

Training is truncated back-propagation through time. `Lanes` keeps `batch` lanes; each walks
one training experiment in order, `length` frames per optimiser step, and the state one lane
ends a step with is where it starts the next (detached: gradients flow back `length` frames at
most). A lane restarts at a random point of a random experiment with a zero state when its
experiment ends or after `lifetime` frames, so the model learns both the warm-up after a reset
and a state that has seen seconds of history. The first `warmup` - 1 frames after a reset carry
no loss: the live estimator publishes nothing before it has stepped `warmup` frames (the
checkpoint's p), so training and use agree on when an estimate counts.

`predict_stream` evaluates the same way the estimator runs: every experiment from a zero state
to its end, estimates from its p-th frame on, the labels of frame i + f.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import nn


class Lanes:
    """Batches (x (B, L, *frame), y (B, L), mask (B, L), keep (B,)) over `experiments`
    (`inference.data.Experiment`); keep[b] False: lane b restarted (its state must be zeroed)."""

    def __init__(self, experiments: Sequence, batch: int, length: int, warmup: int,
                 horizon: int = 0, lifetime: int = 600, seed: int = 0) -> None:  # fmt: skip
        if batch < 1 or length < 1 or warmup < 1 or horizon < 0:
            raise ValueError(f"lanes: batch {batch}, length {length}, warmup {warmup} must be "
                             f">= 1 and horizon {horizon} >= 0")  # fmt: skip
        self.experiments = list(experiments)
        self.batch, self.length, self.warmup, self.f = batch, length, warmup, horizon
        self.lifetime = max(int(lifetime), length)
        # experiments long enough for one segment, picked in proportion to their frames
        self._usable = [k for k, e in enumerate(self.experiments) if self._frames(k) >= length]
        if not self._usable:
            raise ValueError(f"no experiment holds {length} frames with labels {horizon} ahead "
                             f"(experiments {[e.name for e in self.experiments]})")  # fmt: skip
        sizes = np.array([self._frames(k) for k in self._usable], float)
        self._weights = sizes / sizes.sum()
        self._rng = np.random.default_rng(seed)
        self._lane: list[list[int] | None] = [None] * batch  # [experiment, next frame, age]

    def _frames(self, k: int) -> int:
        return len(self.experiments[k].frames) - self.f

    def labelled_frames(self) -> int:
        return sum(int(np.sum(e.valid & np.isfinite(e.force))) for e in self.experiments)

    def steps_per_epoch(self) -> int:
        """Optimiser steps that see about every labelled frame once."""
        return max(1, self.labelled_frames() // (self.batch * self.length))

    def _restart(self) -> list[int]:
        k = int(self._usable[self._rng.choice(len(self._usable), p=self._weights)])
        start = int(self._rng.integers(0, self._frames(k) - self.length + 1))
        return [k, start, 0]

    def next_batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        xs, ys, masks, keep = [], [], [], []
        for b in range(self.batch):
            lane = self._lane[b]
            fresh = (lane is None or lane[1] + self.length > self._frames(lane[0])
                     or lane[2] >= self.lifetime)  # fmt: skip
            if fresh:
                lane = self._lane[b] = self._restart()
            k, i, age = lane
            exp = self.experiments[k]
            x = exp.frames[i : i + self.length]
            y = exp.force[i + self.f : i + self.f + self.length].astype(np.float32)
            ok = exp.valid[i + self.f : i + self.f + self.length] & np.isfinite(y)
            ok &= age + np.arange(self.length) >= self.warmup - 1  # no loss in the warm-up
            xs.append(x)
            ys.append(np.where(ok, y, 0.0))
            masks.append(ok)
            keep.append(not fresh)
            lane[1], lane[2] = i + self.length, age + self.length
        return (torch.from_numpy(np.ascontiguousarray(np.stack(xs))),
                torch.from_numpy(np.stack(ys).astype(np.float32)),
                torch.from_numpy(np.stack(masks)), torch.tensor(keep))  # fmt: skip

    def __iter__(self) -> Iterator:
        while True:
            yield self.next_batch()


class SequenceForward(nn.Module):
    """`model.forward_sequence` as a module's forward, so DistributedDataParallel (which hooks
    `forward`) synchronises its gradients."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x, state=None, keep=None):
        return self.model.forward_sequence(x, state, keep)


class TBPTT:
    """One optimiser step's loss over a lane batch, carrying each lane's state to the next."""

    def __init__(self, net: nn.Module) -> None:
        self.net = net
        self.state: torch.Tensor | None = None

    def loss(self, x, y, mask, keep) -> torch.Tensor:
        """Masked mean squared error; the state for the next step is kept, detached."""
        yhat, state = self.net(x, self.state, keep.to(x.device))
        yhat = yhat.float()
        self.state = state.detach()
        m = mask.to(yhat.dtype)
        return (((yhat - y) ** 2) * m).sum() / m.sum().clamp(min=1.0)


@torch.no_grad()
def stream_experiment(model: nn.Module, frames: np.ndarray, device="cpu",
                      chunk: int = 64) -> np.ndarray:  # fmt: skip
    """The model's force for every frame of one experiment (N,), run from a zero state."""
    out, state = [], None
    for i in range(0, len(frames), chunk):
        x = torch.from_numpy(np.ascontiguousarray(frames[i : i + chunk]))[None].to(device)
        yhat, state = model.forward_sequence(x, state)
        out.append(yhat[0].float().cpu())
    return torch.cat(out).numpy() if out else np.zeros(0, np.float32)


def predict_stream(model: nn.Module, dataset, device="cpu") -> tuple[np.ndarray, np.ndarray, list]:
    """(targets, predictions, keys) over a `ForceDataset`'s experiments, run as the estimator
    does: each experiment from a zero state, estimates from frame p - 1 on, labelled with the
    force of frame i + f. The keys are the dataset's own (`ForceDataset.key`): the same frames a
    windowed model of the same p and f is scored on."""
    model.eval()
    ys, ps, keys = [], [], []
    by_exp: dict[int, list[int]] = {}
    for k, i in dataset.index:
        by_exp.setdefault(int(k), []).append(int(i))
    for k, ends in by_exp.items():
        exp = dataset.experiments[k]
        yhat = stream_experiment(model, exp.frames, device)
        for i in ends:
            ys.append(exp.force[i + dataset.f])
            ps.append(yhat[i])
            keys.append((exp.name, i + dataset.f))
    return np.asarray(ys, np.float32), np.asarray(ps, np.float32), keys
