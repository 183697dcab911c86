"""experiments/residual_bound.py: its window error, Hold-still, and a regressor that learns a predictable residual."""

import dataclasses

import pytest
import torch
from residual_windows import OffsetPrior

from clothsim.template import grid_template
from experiments import residual_bound as bound
from models.decoder import future_displacements
from models.dit import DIT_SIZES
from models.graph import MeshGraph
from models.residual_dit import ResidualDiT, ResidualDiTConfig
from pipeline.trainer import TrainConfig


def windows(template, count: int, seed: int):
    from bench.synthetic import synthetic_windows

    return synthetic_windows(template, count, "cpu", seed)


def test_window_mse_is_zero_for_the_truth_and_is_the_mean_squared_error_of_the_positions():
    template = grid_template(4, 4)
    batch = windows(template, 3, 0)
    truth = future_displacements(batch["hist"], batch["future"])                  # (B, H, N, 3)
    assert bound.window_mse(batch, truth) < 1e-9
    grasp = batch["grasp_mask"][:, None, :, None].expand_as(truth)
    held = torch.where(grasp, truth, torch.zeros_like(truth))  # free vertices stay at q_t
    expected = (batch["future"] - batch["hist"][:, -1:]).pow(2)
    expected = torch.where(grasp, torch.zeros_like(expected), expected).mean() / 1e-5
    assert bound.window_mse(batch, held) == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("explained", [0.1, 0.5, 0.9])
def test_sampled_error_ratio_matches_independent_draws_from_the_residuals_distribution(explained):
    # R = m + sigma z, S = m + sigma z' (z, z' independent): |m|^2 is the explained share of E|R|^2.
    generator = torch.Generator().manual_seed(0)
    n = 400_000
    mean = torch.full((n,), explained**0.5)
    spread = (1 - explained) ** 0.5
    residual = mean + spread * torch.randn(n, generator=generator)
    draw = mean + spread * torch.randn(n, generator=generator)
    for gamma in (0.0, explained, 0.5, 1.0):
        measured = float((residual - gamma * draw).pow(2).mean() / residual.pow(2).mean())
        assert bound.sampled_error_ratio(explained, gamma) == pytest.approx(measured, abs=0.01)
    # its best gamma is the explained share, and the best gain its square
    gammas = torch.linspace(0, 1, 101).tolist()
    best = min(gammas, key=lambda g: bound.sampled_error_ratio(explained, g))
    assert best == pytest.approx(explained, abs=0.01)
    assert bound.sampled_error_ratio(explained, explained) == pytest.approx(1 - explained**2)


def test_the_regressor_learns_a_predictable_residual():
    torch.manual_seed(0)
    template = grid_template(4, 4)
    train, val = OffsetPrior(template, 32), OffsetPrior(template, 8)
    val_batch = val.get_batch(torch.arange(len(val)))
    config = ResidualDiTConfig(backbone=dataclasses.replace(DIT_SIZES["XS"], num_patches=4))
    net = ResidualDiT(config, MeshGraph.from_template(template))
    net.residual_scale.fill_(4e-3)
    net.scale_fitted.fill_(True)
    before = bound.window_mse(val_batch, val_batch["prior_disp"])
    tcfg = TrainConfig(steps=150, batch_size=16, lr=3e-3, warmup_steps=10, weight_decay=0.0)
    curve = bound.train_regressor(net, train, val_batch, tcfg, budget_s=120.0, eval_every=50, seed=0, chunk=8,
                                  max_steps=150)
    assert [p["step"] for p in curve] == [0, 50, 100, 150]
    assert curve[0]["mse"] == pytest.approx(before)  # a fresh network outputs 0: the prior's own error
    assert curve[-1]["mse"] < 0.1 * before  # a constant residual is explained almost whole


def test_a_run_without_checkpoints_is_one_line_and_exit_2(tmp_path, capsys):
    assert bound.main(["--config", "smoke", "--run-dir", str(tmp_path), "--out", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and not (tmp_path / "r.md").exists()
    assert bound.main(["--budget", "0"]) == 2
