"""Recurrent cells of the original (`BN_ConvGRUCell`, `BN_ConvLSTMCell`, `BN_GRUCell`,
`BN_LSTMCell`) with batch norm on the input path only, run over TIME.

Gate equations (original):
    GRU:  [r, u] = sigmoid(BN(Wx x) + Wh h + b);  c = tanh(BN(Wxc x) + Wrh (r*h) + b)
          h' = u*h + (1-u)*c                       (reset applied before the conv, Cho-style)
    LSTM: [j, i, f, o] = BN(Wx x) + Wh h + b;  c' = c*sigmoid(f + 1) + sigmoid(i)*tanh(j)
          h' = sigmoid(o)*tanh(c')                 (no peepholes)
Convolutional cells use SAME convs, stride 1; weights truncated normal (std 0.01); zero state.

Two faults of the original code, and what this port does instead (the paper's intent):
1. Its recurrent batch norm tests `is_training is True` on a placeholder, so it always took the
   inference branch with never-updated statistics: an inert affine `gamma*x/sqrt(1+1e-3)+beta`.
   Here the input path is batch-normalised with real batch statistics (recurrent BN, Cooijmans et
   al., gamma initialised to 0.1, beta 0, eps 1e-3). Because BN is on the input path only, the input
   projections of all T frames are computed in one folded call and normalised over (B, T, ...):
   one set of statistics shared by all time steps rather than Cooijmans' per-step statistics, which
   keeps the projection per-frame at inference (a streaming estimator reuses it frame by frame).
2. Its ResNet3D-GRU fed `[B, 64, T]` to a batch-major RNN without a transpose, so the GRU ran over
   64 channel "steps" with T features. Here every recurrent model runs over time: `[B, T, 64]`.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import trunc_normal_

RNN_BN_EPS = 1e-3
RNN_BN_GAMMA = 0.1


def _input_bn(dims: int, channels: int) -> nn.Module:
    cls = {0: nn.BatchNorm1d, 2: nn.BatchNorm2d, 3: nn.BatchNorm3d}[dims]
    bn = cls(channels, eps=RNN_BN_EPS, momentum=0.1)
    nn.init.constant_(bn.weight, RNN_BN_GAMMA)
    nn.init.zeros_(bn.bias)
    return bn


def _layer(dims: int, cin: int, cout: int, kernel: int, bias: bool) -> nn.Module:
    if dims == 0:
        m = nn.Linear(cin, cout, bias=bias)
    else:
        cls = nn.Conv3d if dims == 3 else nn.Conv2d
        m = cls(cin, cout, kernel, padding=kernel // 2, bias=bias)
    trunc_normal_(m.weight)
    if bias:
        nn.init.zeros_(m.bias)
    return m


def zero_response(m: nn.Module, like: torch.Tensor) -> torch.Tensor:
    """What the state layer `m` gives for an all-zero state: its bias at every position
    (broadcastable against `like`). A layer may say so itself (`bias_map()`, the fused convs of
    inference.fusion)."""
    if hasattr(m, "bias_map"):
        return m.bias_map()
    return m.bias.view((1, -1) + (1,) * (like.dim() - 2))


class RecurrentLayer(nn.Module):
    """One BN-GRU or BN-LSTM layer over a sequence (B, T, C, *spatial); dims 0 = fully connected.

    `project(x)` is the per-frame part (input convs + input BN, all frames at once);
    `step(x, state)` one time step on a projected frame (state None: the zero initial state);
    `recur(xp)` the sequential part (steps from the zero state). `forward` returns all hidden
    states (B, T, F, *spatial).

    The zero state is not materialised: a state convolution of zeros is its bias, and u*h, c*f
    vanish, so the first step skips the state convolutions and gives the same numbers.
    """

    def __init__(self, kind: str, dims: int, cin: int, hidden: int, kernel: int = 1) -> None:
        super().__init__()
        if kind not in ("gru", "lstm"):
            raise ValueError(f"RecurrentLayer: kind must be 'gru' or 'lstm', got {kind!r}")
        self.kind, self.dims, self.hidden = kind, dims, hidden
        gates = 3 if kind == "gru" else 4  # GRU: [r, u] and c;  LSTM: j, i, f, o
        # conv_x (2F) and conv_xc (F) of the GRU share one call; BN is per channel, so one BN over
        # the 3F channels equals two separate ones.
        self.x_proj = _layer(dims, cin, gates * hidden, kernel, bias=False)
        self.x_bn = _input_bn(dims, gates * hidden)
        if kind == "gru":
            self.h_gates = _layer(dims, hidden, 2 * hidden, kernel, bias=True)
            self.h_cand = _layer(dims, hidden, hidden, kernel, bias=True)
        else:
            self.h_gates = _layer(dims, hidden, 4 * hidden, kernel, bias=True)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        b, t = x.shape[:2]
        y = self.x_bn(self.x_proj(x.flatten(0, 1)))
        return y.view(b, t, *y.shape[1:])

    def step(self, x: torch.Tensor, state=None):
        """One time step on the projected frame x (B, gates*F, *spatial). state: GRU h, LSTM
        (h, c), or None for the zero initial state. Returns the new state (GRU: h; LSTM: (h, c));
        the hidden state is h."""
        f = self.hidden
        if self.kind == "gru":
            if state is None:
                ru = torch.sigmoid(x[:, : 2 * f] + zero_response(self.h_gates, x))
                cand = torch.tanh(x[:, 2 * f :] + zero_response(self.h_cand, x))
                return (1 - ru[:, f:]) * cand
            h = state
            ru = torch.sigmoid(x[:, : 2 * f] + self.h_gates(h))
            r, u = ru[:, :f], ru[:, f:]
            cand = torch.tanh(x[:, 2 * f :] + self.h_cand(r * h))
            return u * h + (1 - u) * cand
        h, c = (None, None) if state is None else state
        z = x + (zero_response(self.h_gates, x) if h is None else self.h_gates(h))
        j, i, fg, o = z.split(f, dim=1)
        ij = torch.sigmoid(i) * torch.tanh(j)
        c = ij if c is None else c * torch.sigmoid(fg + 1.0) + ij
        return torch.sigmoid(o) * torch.tanh(c), c

    def recur(self, xp: torch.Tensor) -> torch.Tensor:
        """All hidden states (B, T, F, *spatial) of the projected sequence xp, from zero."""
        out, state = [], None
        for t in range(xp.shape[1]):
            state = self.step(xp[:, t], state)
            out.append(state if self.kind == "gru" else state[0])
        return torch.stack(out, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.recur(self.project(x))
