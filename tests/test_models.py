"""The model zoo: shapes, the 4D convolution against brute force, shortcuts, cells, parameters."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from inference import models
from inference.models.blocks import pad_channels, shortcut_temporal
from inference.models.conv4d import Conv4d, pool4d
from inference.models.recurrent import RecurrentLayer

EXPECTED_NAMES = [
    "resnet4d", "facresnet4d", "resnet3d-gru", "resnet3d-lstm", "cgru-resnet3d", "clstm-resnet3d",
    "cgru-resnet3d-stream", "resnet3d-st", "resnet3d-st-w", "resnet3d-st-d", "facresnet3d-st",
    "resnet2d-gru", "resnet2d-lstm", "cgru-resnet2d", "clstm-resnet2d", "cgru-resnet2d-stream",
    "resnet3d-s", "resnet3d-s-w", "resnet3d-s-d", "resnet2d-s", "resnet2d-s-w", "resnet2d-s-d",
]  # fmt: skip


def test_registry_lists_exactly_the_paper_models():
    assert models.NAMES == EXPECTED_NAMES
    assert set(models.INPUTS.values()) == {"volume", "depth", "volume1", "depth1"}
    with pytest.raises(ValueError, match="unknown model 'resnet5d'"):
        models.build("resnet5d")


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_every_model_maps_its_input_to_one_force_per_sample(name):
    torch.manual_seed(0)
    model = models.build(name, history=6)
    x = torch.rand(2, *models.input_shape(name, 6))
    y = model(x)
    assert y.shape == (2,)
    assert torch.isfinite(y).all()
    assert model.name == name and model.input_kind == models.INPUTS[name]


def brute_conv4d(x, taps, stride):
    """Direct 4D cross-correlation, zero padded in all four axes, one bias per existing tap."""
    b, t, c, d, h, w = x.shape
    kt = len(taps)
    kd, kh, kw = taps[0].weight.shape[2:]
    pt, pd, ph, pw = kt // 2, kd // 2, kh // 2, kw // 2
    xp = F.pad(x, (pw, pw, ph, ph, pd, pd, 0, 0, pt, kt - 1 - pt))
    st, sd, sh, sw = stride
    to = range(0, t, st)
    do, ho, wo = ((n + 2 * p - k) // s + 1 for n, p, k, s in
                  ((d, pd, kd, sd), (h, ph, kh, sh), (w, pw, kw, sw)))  # fmt: skip
    out = torch.zeros(b, len(to), taps[0].weight.shape[0], do, ho, wo, dtype=x.dtype)
    for oi, o in enumerate(to):
        for i, a, e, g in itertools.product(range(kt), range(kd), range(kh), range(kw)):
            patch = xp[
                :, o + i, :, a : a + sd * do : sd, e : e + sh * ho : sh, g : g + sw * wo : sw
            ]
            out[:, oi] += torch.einsum("bcdhw,kc->bkdhw", patch, taps[i].weight[:, :, a, e, g])
        for i in range(kt):
            if 0 <= o + i - pt < t:
                out[:, oi] += taps[i].bias.view(1, -1, 1, 1, 1)
    return out


@pytest.mark.parametrize(
    "kernel,stride",
    [(3, 1), ((5, 3, 3, 3), (1, 2, 2, 2)), ((1, 3, 3, 3), 1), ((2, 1, 3, 1), (2, 1, 2, 1))],
)
def test_conv4d_fold_and_loop_forms_equal_brute_force_4d_convolution(kernel, stride):
    torch.manual_seed(1)
    conv = Conv4d(2, 3, kernel, stride).double()
    for tap in conv.taps:  # non-zero biases, so the border-frame bias rule is checked
        torch.nn.init.uniform_(tap.bias, -1, 1)
    x = torch.randn(2, 5, 2, 6, 6, 4, dtype=torch.double)
    ref = brute_conv4d(x, conv.taps, conv.stride)
    torch.testing.assert_close(conv(x), ref)
    torch.testing.assert_close(conv.forward_loop(x), ref)


def test_pool4d_averages_frame_with_its_predecessor_and_halves_frame_zero():
    x = torch.arange(3.0).view(1, 3, 1, 1, 1, 1).expand(1, 3, 1, 2, 2, 2)
    y = pool4d(x)
    assert y.shape == (1, 3, 1, 1, 1, 1)
    assert y.flatten().tolist() == [0.0, 0.5, 1.5]


def test_temporal_shortcut_averages_next_frame_and_keeps_the_last_alone():
    x = torch.tensor([1.0, 3.0, 7.0]).view(1, 1, 3, 1, 1).expand(1, 1, 3, 2, 2)
    assert shortcut_temporal(x).flatten().tolist() == [2.0, 5.0, 7.0]


def test_channel_padding_is_centred():
    x = torch.ones(1, 16, 2)
    y = pad_channels(x, 32)
    assert y[0, :, 0].tolist() == [0.0] * 8 + [1.0] * 16 + [0.0] * 8
    assert pad_channels(torch.ones(1, 3, 1), 6)[0, :, 0].tolist() == [0, 0, 1, 1, 1, 0]


def test_gru_layer_follows_the_original_gate_equations():
    torch.manual_seed(2)
    layer = RecurrentLayer("gru", 0, 3, 4).eval()
    x = torch.randn(2, 3, 3)
    got = layer(x)
    f = 4
    bn = layer.x_bn
    h = torch.zeros(2, f)
    for t in range(3):
        xp = (x[:, t] @ layer.x_proj.weight.T - bn.running_mean) / torch.sqrt(
            bn.running_var + bn.eps
        ) * bn.weight + bn.bias
        ru = torch.sigmoid(xp[:, :8] + h @ layer.h_gates.weight.T + layer.h_gates.bias)
        r, u = ru[:, :f], ru[:, f:]
        c = torch.tanh(xp[:, 8:] + (r * h) @ layer.h_cand.weight.T + layer.h_cand.bias)
        h = u * h + (1 - u) * c
        torch.testing.assert_close(got[:, t], h)


def test_lstm_layer_uses_jifo_order_and_forget_bias_one():
    torch.manual_seed(3)
    layer = RecurrentLayer("lstm", 0, 2, 3).eval()
    x = torch.randn(1, 1, 2)
    z = layer.project(x)[:, 0] + layer.h_gates.bias  # h = 0 at the first step
    j, i, f, o = z.split(3, dim=1)
    c = torch.sigmoid(i) * torch.tanh(j)  # c0 = 0, so the forget gate drops out
    torch.testing.assert_close(layer(x)[:, 0], torch.sigmoid(o) * torch.tanh(c))
    assert torch.allclose(layer.x_bn.weight, torch.full((12,), 0.1))


@pytest.mark.parametrize("name", ["resnet3d-gru", "resnet3d-lstm", "resnet2d-gru", "resnet2d-lstm"])
def test_cnn_rnn_models_feed_the_rnn_time_steps_not_channels(name):
    model = models.build(name).eval()
    seen = []
    model.rnn[0].register_forward_hook(lambda m, args, out: seen.append(args[0].shape))
    model(torch.rand(2, *models.input_shape(name, 5, size=16)))
    assert seen == [torch.Size([2, 5, 64])]  # (B, T, 4c); the original passed (B, 64, T)


@pytest.mark.parametrize(
    "name", ["resnet3d-gru", "resnet2d-gru", "cgru-resnet2d", "clstm-resnet2d"]
)
def test_recurrent_models_depend_on_frame_order(name):
    torch.manual_seed(4)
    model = models.build(name).eval()
    x = torch.rand(2, *models.input_shape(name, 4, size=16))
    assert not torch.allclose(model(x), model(x.flip(1)), rtol=1e-5, atol=0)


@pytest.mark.parametrize("name", [n for n in EXPECTED_NAMES if models.build(n).frame_stem])
def test_per_frame_split_reproduces_forward(name):
    torch.manual_seed(5)
    model = models.build(name).eval()
    x = torch.rand(1, *models.input_shape(name, 3, size=16))
    frames = torch.cat([model.encode_frames(x[:, t : t + 1]) for t in range(3)], dim=1)
    torch.testing.assert_close(model.forward_encoded(frames), model(x))


def test_parameter_counts_match_the_paper(capsys):
    counts = {n: models.count_parameters(models.build(n)) for n in EXPECTED_NAMES}
    with capsys.disabled():
        print("\ntrainable parameters:", ", ".join(f"{n} {c}" for n, c in counts.items()))
    assert counts["resnet4d"] == pytest.approx(1.5e6, rel=0.05)
    assert counts["resnet3d-st-w"] == pytest.approx(2.0e6, rel=0.05)
    assert counts["resnet3d-st-d"] == pytest.approx(1.0e6, rel=0.05)
    # the paper: convGRU-ResNet3D has substantially fewer parameters than ResNet4D, LSTMs slightly more
    assert counts["cgru-resnet3d"] < counts["resnet4d"] / 2
    assert counts["clstm-resnet3d"] > counts["cgru-resnet3d"]
    assert counts["facresnet4d"] < counts["resnet4d"]


def test_slim_convs_and_head_use_truncated_normal_std_001():
    model = models.build("resnet3d-st-w")
    w = torch.cat([p.flatten() for n, p in model.named_parameters() if n.endswith("weight")
                   and p.dim() > 1])  # fmt: skip
    assert w.abs().max() <= 0.02
    assert 0.006 < w.std() < 0.01  # std of N(0, .01) truncated at 2 sigma is 0.0088


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_the_declarative_table_agrees_with_the_built_model(name):
    """models.INFO is read without building anything; the built model must say the same."""
    info = models.info(name)
    model = models.build(name, history=4)
    assert type(model).__name__ == info.family and model.input_kind == info.input_kind
    assert model.frame_stem == info.frame_stem and model.tap_stem == info.tap_stem
    assert model.history == (4 if info.temporal else 1)
    shape = models.input_shape(name, 4, size=16)
    assert len(shape) == {"volume": 4, "depth": 3, "volume1": 3, "depth1": 2}[info.input_kind]
    if info.temporal:
        assert shape[0] == 4
    from inference.data import representation_for

    assert representation_for(info.input_kind) == info.representations[0]
    if info.input_kind == "volume":
        assert representation_for(info.input_kind, pseudo=True) in info.representations
    with torch.no_grad():
        assert model.eval()(torch.rand(1, *shape)).shape == (1,)  # it accepts that input


# sha256 of "key shape dtype" per state_dict entry, from the models of the checkpoint format
# as it was first released: any rename of a module holding parameters breaks old checkpoints
STATE_KEYS = {
    "resnet4d": "619be078ec990d92", "facresnet4d": "1da01e80d701d897",
    "resnet3d-gru": "757c87c93caeed34", "resnet3d-lstm": "2e491c2a62203caf",
    "cgru-resnet3d": "fba674a9d09e3e5b", "clstm-resnet3d": "699aafb1e115b94e",
    "resnet3d-st": "c5c030177f48aaa8", "resnet3d-st-w": "c79a8a7be930030a",
    "resnet3d-st-d": "6474d3778979e7c7", "facresnet3d-st": "73c75d5271c60ffd",
    "resnet2d-gru": "aa967248a0d6e677", "resnet2d-lstm": "d6c9d396697d4c9b",
    "cgru-resnet2d": "19e948aa1e131b82", "clstm-resnet2d": "cfeb03e681370c93",
    "resnet3d-s": "c5c030177f48aaa8", "resnet3d-s-w": "c79a8a7be930030a",
    "resnet3d-s-d": "6474d3778979e7c7", "resnet2d-s": "18fee511fb2d9ac9",
    "resnet2d-s-w": "58d96f99d8e3ee77", "resnet2d-s-d": "5929575ab6bb8de8",
    # the streams are their windowed siblings' networks: the same weights load into either
    "cgru-resnet3d-stream": "fba674a9d09e3e5b", "cgru-resnet2d-stream": "19e948aa1e131b82",
}  # fmt: skip


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_state_dict_keys_are_those_of_the_released_checkpoint_format(name):
    import hashlib

    sd = models.build(name).state_dict()
    text = "\n".join(f"{k} {tuple(v.shape)} {v.dtype}" for k, v in sd.items())
    assert hashlib.sha256(text.encode()).hexdigest()[:16] == STATE_KEYS[name]


def test_resnet4d_exposes_its_stem_taps_and_trunk():
    torch.manual_seed(6)
    model = models.build("resnet4d").eval()
    x = torch.rand(1, 4, 16, 16, 16)
    taps = model.stem.fold(x.unsqueeze(2))  # (B, T, kt, C, ...): every tap on every frame
    assert taps.shape[:4] == (1, 4, 5, 16)
    torch.testing.assert_close(model.trunk(model.stem.combine(taps)), model(x))
    per_frame = torch.cat([model.stem.fold(x[:, t : t + 1].unsqueeze(2)) for t in range(4)], 1)
    torch.testing.assert_close(per_frame, taps)


@pytest.mark.parametrize("kind,dims", [("gru", 0), ("lstm", 0), ("gru", 2), ("lstm", 3)])
def test_recurrent_step_from_the_zero_state_equals_a_step_from_explicit_zeros(kind, dims):
    torch.manual_seed(7)
    layer = RecurrentLayer(kind, dims, 2, 3, kernel=3 if dims else 1).eval()
    for m in (layer.h_gates, getattr(layer, "h_cand", None)):
        if m is not None:
            torch.nn.init.uniform_(m.bias, -1, 1)  # a zero state's response is the bias
    x = torch.randn(2, 4, 2, *(5,) * dims)
    xp = layer.project(x)
    zeros = xp.new_zeros((2, 3, *xp.shape[3:]))
    explicit = zeros if kind == "gru" else (zeros, zeros)
    first = layer.step(xp[:, 0], None)
    want = layer.step(xp[:, 0], explicit)
    for a, b in zip(first if kind == "lstm" else [first], want if kind == "lstm" else [want],
                    strict=True):  # fmt: skip
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    state, hs = None, []
    for t in range(4):
        state = layer.step(xp[:, t], state)
        hs.append(state if kind == "gru" else state[0])
    torch.testing.assert_close(torch.stack(hs, 1), layer(x), rtol=0, atol=0)
