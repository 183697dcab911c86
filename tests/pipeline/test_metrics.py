"""Metrics against hand-computed values; per-task summaries recombine into the overall value."""

import numpy as np
import pytest
import torch

from pipeline.metrics import (
    MetricAccumulator,
    edge_strain,
    horizon_mean,
    per_step_edge_strain_mse,
    per_step_mse,
    relative_improvement,
    summarize,
)


def test_per_step_mse_hand_computed():
    target = torch.zeros(1, 2, 2, 3)
    pred = target.clone()
    pred[0, 0, 0] = torch.tensor([1.0, 2.0, 0.0])      # step 1: (1 + 4) / 6
    pred[0, 1, 1] = torch.tensor([0.0, 0.0, 3.0])      # step 2: 9 / 6
    np.testing.assert_allclose(per_step_mse(pred, target).numpy(), [[5 / 6, 9 / 6]])
    # h-step Global MSE = mean of the per-step MSE over steps 1..h
    np.testing.assert_allclose(horizon_mean(per_step_mse(pred, target).numpy(), 2), [(5 / 6 + 9 / 6) / 2])
    np.testing.assert_allclose(horizon_mean(per_step_mse(pred, target).numpy(), 1), [5 / 6])


def test_edge_strain_hand_computed():
    # Two edges of rest length 1 and 2; stretch the first to 1.5 (strain 0.5), compress the second to 1 (-0.5).
    edges = torch.tensor([[0, 1], [1, 2]])
    rest = torch.tensor([1.0, 2.0])
    q = torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [1.5, 1.0, 0.0]])
    np.testing.assert_allclose(edge_strain(q, edges, rest).numpy(), [0.5, -0.5])
    gt = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 2.0]])  # strains 0, 0
    mse = per_step_edge_strain_mse(q[None, None], gt[None, None], edges, rest)
    np.testing.assert_allclose(mse.numpy(), [[(0.25 + 0.25) / 2]])


def test_rigid_motion_has_zero_edge_error_but_positive_global():
    edges = torch.tensor([[0, 1], [0, 2], [1, 2]])
    rest = torch.tensor([1.0, 1.0, 2 ** 0.5])
    gt = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])[None, None]
    shifted = gt + torch.tensor([0.1, -0.2, 0.3])
    assert per_step_edge_strain_mse(shifted, gt, edges, rest).abs().max() < 1e-12
    np.testing.assert_allclose(per_step_mse(shifted, gt).numpy(), [[(0.01 + 0.04 + 0.09) / 3]], rtol=1e-6)


def test_shape_mismatch_and_bad_horizon_raise():
    with pytest.raises(ValueError, match="per_step_mse"):
        per_step_mse(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 4, 3))
    with pytest.raises(ValueError, match="horizon 7"):
        horizon_mean(np.zeros((2, 5)), 7)


def test_per_task_summary_recombines_episode_weighted():
    rng = np.random.default_rng(0)
    mse, strain = rng.random((7, 10)), rng.random((7, 10))
    tasks = np.array([0, 0, 0, 1, 2, 2, 1])
    out = summarize(mse, strain, tasks, horizons=(5, 10), task_names=("a", "b", "c"))
    for metric in ("global_mse", "edge_mse"):
        for h in ("5", "10"):
            recombined = sum(out["per_task"][t]["episodes"] * out["per_task"][t][metric][h] for t in "abc") / 7
            assert recombined == pytest.approx(out["overall"][metric][h], rel=1e-12)
    assert out["overall"]["global_mse"]["5"] == pytest.approx(mse[:, :5].mean())
    assert out["per_task"]["b"]["episodes"] == 2
    np.testing.assert_allclose(out["per_task"]["c"]["per_step_mse"], mse[[4, 5]].mean(0))


def test_accumulator_batches_equal_one_pass_and_missing_task_is_absent():
    torch.manual_seed(0)
    edges, rest = torch.tensor([[0, 1], [1, 2]]), torch.tensor([0.1, 0.1])
    pred, gt = torch.randn(4, 5, 3, 3), torch.randn(4, 5, 3, 3)
    task = torch.tensor([0, 1, 0, 1])
    acc = MetricAccumulator(edges, rest)
    acc.add(pred[:3], gt[:3], task[:3])
    acc.add(pred[3:], gt[3:], task[3:])
    whole = MetricAccumulator(edges, rest)
    whole.add(pred, gt, task)
    a, b = acc.summary((5,), ("x", "y", "z")), whole.summary((5,), ("x", "y", "z"))
    assert a["overall"]["global_mse"]["5"] == pytest.approx(b["overall"]["global_mse"]["5"], rel=1e-12)
    assert set(a["per_task"]) == {"x", "y"}


def test_relative_improvement():
    assert relative_improvement(0.5, 2.0) == pytest.approx(75.0)
    assert relative_improvement(3.0, 2.0) == pytest.approx(-50.0)
