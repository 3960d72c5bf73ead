"""Evaluation: the metrics against hand-computed values, the Wilcoxon comparison, the CLI's
Markdown/JSON report and the regression plot."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from inference.evaluate import metrics, wilcoxon
from inference.train import TrainConfig, train
from rig.cli import main
from tests._model_data import write_experiments


def test_metrics_match_hand_computed_values():
    y = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    yhat = np.array([0.01, 0.08, 0.23, 0.30, 0.36])
    m = metrics(y, yhat)
    err = np.array([0.01, 0.02, 0.03, 0.0, 0.04])
    assert m["n"] == 5
    assert m["mae_mN"] == pytest.approx(20.0)
    assert m["p25_mN"] == pytest.approx(10.0) and m["p75_mN"] == pytest.approx(30.0)
    assert m["rel_mae"] == pytest.approx(err.mean() / np.std(y))
    assert m["pearson_r"] == pytest.approx(stats.pearsonr(y, yhat).statistic)
    assert m["r2"] == pytest.approx(1 - np.sum((y - yhat) ** 2) / np.sum((y - 0.2) ** 2))


def test_perfect_predictions_give_zero_error_and_unit_r2():
    y = np.linspace(0, 1, 10)
    m = metrics(y, y)
    assert m["mae_mN"] == 0 and m["r2"] == 1 and m["pearson_r"] == pytest.approx(1)


def test_wilcoxon_detects_uniformly_larger_errors():
    rng = np.random.default_rng(0)
    a = rng.random(50)
    assert wilcoxon(a, a + 0.1)["p_value"] < 1e-6
    assert wilcoxon(a, a[::-1])["p_value"] > 0.05


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    write_experiments(root / "data", count=3, n=30)
    ckpts = []
    for steps in (2, 60):
        out = root / f"m{steps}.pt"
        train(TrainConfig(data=[str(root / "data")], model="resnet2d-s", out=str(out), p=1,
                          max_steps=steps, lr=1e-3, val=["exp-002"], progress=False))  # fmt: skip
        ckpts.append(out)
    return root, ckpts


def test_cli_writes_markdown_json_and_plots_and_compares_two_checkpoints(trained, capsys):
    root, (weak, strong) = trained
    plots = root / "plots"
    rc = main(["evaluate", "--checkpoint", str(strong), "--data", str(root / "data" / "exp-002.h5"),
               "--compare", str(weak), "--plots", str(plots)])  # fmt: skip
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    # it ran tens of seconds with no output: progress goes to stderr, the report stays on stdout
    assert f"{strong}: estimating " in captured.err and f"{weak}: done in " in captured.err
    assert "| resnet2d-s | m60.pt | 30 |" in printed and "Wilcoxon" in printed
    report = json.loads((plots / "evaluation.json").read_text())
    assert [m["checkpoint"][-6:] for m in report["models"]] == ["m60.pt", "/m2.pt"]
    assert report["wilcoxon"]["n"] == 30
    strong_m, weak_m = report["models"]
    assert strong_m["mae_mN"] < weak_m["mae_mN"]
    assert (plots / "evaluation.md").read_text().startswith("| model |")
    for png in report["plots"]:
        with open(png, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
