"""The paper's model families, after the original `models.py` (see docs/models.md).

Backbone everywhere: a stride-2 stem, three modules of ResBlocks A (`sizes` blocks, widths
c, 2c, 4c, stride 2 in the first block of every module), global average pooling, one linear unit.
Every model returns (B,) forces. `frame_stem` tells a streaming estimator whether the first layers
work on each frame alone: then `encode_frames(x)` is that per-frame part (per-frame in eval mode;
in training its batch norm pools statistics over the whole batch) and `forward_encoded(z)` the rest,
with `forward(x) == forward_encoded(encode_frames(x))`. `tap_stem` (ResNet4D) tells it that the
stem is one Conv4dBN whose temporal taps are per frame: `forward(x) == trunk(stem(x[:, :, None]))`
and `stem(x) == stem.combine(stem.fold(x))`, where `stem.fold` runs every tap on every frame.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import Conv4dBN, ResBlock, ResBlock4d, SlimConvBN, make_stages, trunc_normal_
from .recurrent import RecurrentLayer


def _head(channels: int) -> nn.Linear:
    fc = nn.Linear(channels, 1)
    trunc_normal_(fc.weight)
    nn.init.zeros_(fc.bias)
    return fc


class ForceModel(nn.Module):
    """Base: `input_kind` ("volume", "depth", "volume1", "depth1") and the per-frame split."""

    input_kind = "volume"
    frame_stem = False
    tap_stem = False
    stateful = False  # runs as a stream with its state carried (ConvGRUStream)

    def encode_frames(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no per-frame first layers")

    def forward_encoded(self, z: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no per-frame first layers")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_encoded(self.encode_frames(x))


class ResNet4D(ForceModel):
    """ResNet4D / facResNet4D. Input (B, T, D, H, W) volumes (or pseudo volumes), oldest first.

    Stem: Conv4d 5x5x5x5 stride (1,2,2,2) + BN, no ReLU (factorised: (1,5,5,5) + BN, then
    (5,1,1,1) + BN, no ReLU). Blocks: ResBlock4d 3^4 (factorised (1,3,3,3)/(3,1,1,1)), pool4d
    shortcuts. T is kept through the network; head pools over T, D, H, W.
    """

    def __init__(self, c: int = 16, sizes=(1, 2, 2), factorize: bool = False) -> None:
        super().__init__()
        self.factorize = factorize
        self.frame_stem = factorize  # its first conv has temporal kernel 1
        self.tap_stem = not factorize  # its stem's taps are per frame (stem.fold / stem.combine)
        if factorize:
            self.stem_frame = Conv4dBN(1, c, (1, 5, 5, 5), (1, 2, 2, 2))
            self.stem_time = Conv4dBN(c, c, (5, 1, 1, 1))
        else:
            self.stem = Conv4dBN(1, c, 5, (1, 2, 2, 2))
        self.stages, width = make_stages(
            ResBlock4d, c, (c, 2 * c, 4 * c), sizes, 2, factorize=factorize
        )
        self.fc = _head(width)

    def encode_frames(self, x: torch.Tensor) -> torch.Tensor:
        if not self.factorize:
            return super().encode_frames(x)
        return self.stem_frame(x.unsqueeze(2))

    def forward_encoded(self, z: torch.Tensor) -> torch.Tensor:
        if not self.factorize:
            return super().forward_encoded(z)
        return self.trunk(self.stem_time(z))

    def trunk(self, z: torch.Tensor) -> torch.Tensor:
        """Everything after the stem: the residual stages, pooling over (T, D, H, W), the head.
        z: the stem's output (B, T, C, D', H', W') -> (B,) force."""
        return self.fc(self.stages(z).mean(dim=(1, 3, 4, 5))).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.factorize:
            return super().forward(x)
        return self.trunk(self.stem(x.unsqueeze(2)))


class CNNRNN(ForceModel):
    """ResNet3D-GRU/-LSTM (dims 3, input (B, T, D, H, W)) and ResNet2D-GRU/-LSTM (dims 2, input
    (B, T, H, W) depth maps): a per-frame CNN, spatial average pooling to (B, T, 4c), two BN-GRU
    (or BN-LSTM) layers of 128 units over time, a linear unit on the last step.

    3D: stem Conv4d (1,3,3,3) stride (1,2,2,2) + BN (no ReLU), ResBlock4d with kernel (1,3,3,3)
    and pool4d shortcuts (which mix frames t-1 and t, as in the original). 2D: slim conv (1,3,3)
    stride (1,2,2) + BN + ReLU over (T, H, W), ResBlocks with kernel (1,3,3) and the 3D-ST
    temporal shortcut.
    """

    frame_stem = True

    def __init__(self, dims: int, kind: str = "gru", c: int = 16, sizes=(1, 2, 2), units=128):
        super().__init__()
        self.dims = dims
        self.input_kind = "volume" if dims == 3 else "depth"
        widths = (c, 2 * c, 4 * c)
        if dims == 3:
            self.stem = Conv4dBN(1, c, (1, 3, 3, 3), (1, 2, 2, 2))
            self.stages, width = make_stages(ResBlock4d, c, widths, sizes, 2, kernel=(1, 3, 3, 3))
        else:
            self.stem = SlimConvBN(3, 1, c, (1, 3, 3), (1, 2, 2))
            self.stages, width = make_stages(
                ResBlock, c, widths, sizes, (1, 2, 2), dims=3, kernel=(1, 3, 3), shortcut="temporal"
            )
        self.rnn = nn.ModuleList(
            [RecurrentLayer(kind, 0, width, units), RecurrentLayer(kind, 0, units, units)]
        )
        self.fc = _head(units)

    def encode_frames(self, x: torch.Tensor) -> torch.Tensor:
        if self.dims == 3:
            return self.stem(x.unsqueeze(2))
        return self.stem(x.unsqueeze(1)).transpose(1, 2)  # frame-major (B, T, C, H, W)

    def forward_encoded(self, z: torch.Tensor) -> torch.Tensor:
        f = self.stages(z if self.dims == 3 else z.transpose(1, 2))
        # (B, T, C) over time, the paper's intent (the original ran over channels, see recurrent.py)
        seq = f.mean(dim=(3, 4, 5)) if self.dims == 3 else f.mean(dim=(3, 4)).transpose(1, 2)
        for layer in self.rnn:
            seq = layer(seq)
        return self.fc(seq[:, -1]).squeeze(-1)


class ConvRNNResNet(ForceModel):
    """convGRU/convLSTM-ResNet3D (dims 3, input (B, T, D, H, W)) and -ResNet2D (dims 2, input
    (B, T, H, W)): one BN-convGRU (convLSTM) layer, 12 channels, kernel 5, at full resolution over
    time; its last hidden state goes through a ResNet (stem 3x3(x3) stride 2 + BN + ReLU, ResBlocks
    with average-pool shortcuts)."""

    frame_stem = True

    def __init__(self, dims: int, kind: str = "gru", c: int = 16, sizes=(1, 2, 2), hidden=12):
        super().__init__()
        self.input_kind = "volume" if dims == 3 else "depth"
        self.rnn = RecurrentLayer(kind, dims, 1, hidden, kernel=5)
        self.stem = SlimConvBN(dims, hidden, c, 3, 2)
        self.stages, width = make_stages(ResBlock, c, (c, 2 * c, 4 * c), sizes, 2, dims=dims)
        self.fc = _head(width)
        self.dims = dims

    def encode_frames(self, x: torch.Tensor) -> torch.Tensor:
        return self.rnn.project(x.unsqueeze(2))

    def trunk(self, h: torch.Tensor) -> torch.Tensor:
        """Hidden states (N, hidden, *spatial) -> (N,) forces: the ResNet after the cell."""
        f = self.stages(self.stem(h))
        return self.fc(f.flatten(2).mean(-1)).squeeze(-1)

    def forward_encoded(self, z: torch.Tensor) -> torch.Tensor:
        return self.trunk(self.rnn.recur(z)[:, -1])


class ConvGRUStream(ConvRNNResNet):
    """cgru-resnet3d-stream (and its 2D sibling): the convGRU-ResNet network run as a stream.
    One recurrent step per new frame, with the hidden state carried from frame to frame, instead
    of the window's p steps from a zero state: about a sixth of the work per estimate at p = 6.

    `forward(x)` is the window form (p steps from zero, the force of the newest frame), so the
    model still fits every windowed tool; `forward_sequence` is what training (truncated
    back-propagation through time, `inference.sequences`) and the streaming estimator run.
    """

    stateful = True

    def __init__(self, dims: int, **kw) -> None:
        super().__init__(dims, "gru", **kw)

    def forward_sequence(
        self, x: torch.Tensor, state: torch.Tensor | None = None, keep: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames x (B, T, *frame) from the carried `state` (B, hidden, *spatial; None: zero) ->
        (forces (B, T), the state after the last frame). `keep` (B,) bool: lanes whose state
        carries on; False resets that lane to the zero state first (a new experiment or a gap).
        """
        z = self.encode_frames(x)
        if state is not None and keep is not None:
            state = state * keep.to(state.dtype).view(-1, *(1,) * (state.dim() - 1))
        hidden = []
        for t in range(z.shape[1]):
            state = self.rnn.step(z[:, t], state)
            hidden.append(state)
        h = torch.stack(hidden, dim=1)
        return self.trunk(h.flatten(0, 1)).view(h.shape[:2]), state


class ResNetST(ForceModel):
    """ResNet3D-ST (-W, -D) and facResNet3D-ST. Input (B, T, H, W) depth maps: 3D convs over
    (T, H, W). Stem 5x5x5 stride (1,2,2) + BN + ReLU; ResBlocks 3x3x3 (factorised (1,3,3)/(3,1,1))
    with strides (1,2,2) and the temporal shortcut."""

    input_kind = "depth"

    def __init__(self, c: int = 16, sizes=(1, 2, 2), factorize: bool = False) -> None:
        super().__init__()
        self.stem = SlimConvBN(3, 1, c, 5, (1, 2, 2))
        self.stages, width = make_stages(
            ResBlock, c, (c, 2 * c, 4 * c), sizes, (1, 2, 2), dims=3, shortcut="temporal",
            factorize=factorize,
        )  # fmt: skip
        self.fc = _head(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.stages(self.stem(x.unsqueeze(1)))
        return self.fc(f.flatten(2).mean(-1)).squeeze(-1)


class ResNetS(ForceModel):
    """ResNet3D-S (dims 3, input (B, D, H, W): the newest volume) and ResNet2D-S (dims 2, input
    (B, H, W): the newest depth map), with -W / -D variants. Stem 5^dims stride 2 + BN + ReLU;
    ResBlocks 3^dims with average-pool shortcuts."""

    def __init__(self, dims: int, c: int = 16, sizes=(1, 2, 2)) -> None:
        super().__init__()
        self.input_kind = "volume1" if dims == 3 else "depth1"
        self.stem = SlimConvBN(dims, 1, c, 5, 2)
        self.stages, width = make_stages(ResBlock, c, (c, 2 * c, 4 * c), sizes, 2, dims=dims)
        self.fc = _head(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.stages(self.stem(x.unsqueeze(1)))
        return self.fc(f.flatten(2).mean(-1)).squeeze(-1)
