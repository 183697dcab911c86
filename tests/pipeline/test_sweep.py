"""gamma-lambda sweep: the grid is filled point by point, gamma = 0 is rolled out once, selection rules."""

import numpy as np
import pytest

from pipeline.sweep import select_operating_points, sweep_grid

GAMMAS = (0.0, 0.5, 1.0)
LAMBDAS = (0.0, 0.5, 1.0)


def summary(g, e):
    return {"overall": {"global_mse": {"15": g}, "edge_mse": {"15": e}},
            "per_task": {"t": {"global_mse": {"15": 2 * g}, "edge_mse": {"15": 2 * e}}}}


def test_sweep_grid_fills_cells_and_reuses_the_prior_row():
    calls = []

    class Point:
        def __init__(self, gamma, lam):
            self.gamma, self.lam = gamma, lam

    def score(p):
        calls.append((p.gamma, p.lam))
        return summary(10.0 - 4 * p.gamma + p.lam, 1.0 + 3 * p.gamma ** 2 - p.lam)

    grid = sweep_grid(score, Point, GAMMAS, LAMBDAS, horizon=15)
    assert len(calls) == 1 + 2 * 3                     # one gamma = 0 rollout for all lambdas
    assert grid["global_mse"][2, 1] == pytest.approx(10 - 4 + 0.5)
    assert grid["edge_mse"][1, 2] == pytest.approx(1 + 0.75 - 1)
    np.testing.assert_allclose(grid["global_mse"][0], [10.0, 10.0, 10.0])
    assert grid["per_task"]["t"]["global_mse"][2][1] == pytest.approx(2 * (10 - 4 + 0.5))


def test_select_minmse_and_balanced_hand_checked():
    # Global falls with gamma, edge strain rises with gamma and falls with lambda.
    global_mse = np.array([[4.0, 4.0, 4.0],
                           [2.0, 1.9, 2.2],
                           [1.0, 0.9, 1.1]])
    edge_mse = np.array([[1.0, 1.0, 1.0],
                         [1.5, 1.1, 1.2],
                         [4.0, 2.5, 2.0]])
    sel = select_operating_points(global_mse, edge_mse, GAMMAS, LAMBDAS, global_weight=0.5)
    assert (sel["minmse"]["gamma"], sel["minmse"]["lambda"]) == (1.0, 0.5)
    # Scores 0.5 * G / 4 + 0.5 * E / 1: (0.5, 0.5) -> 0.2375 + 0.55 = 0.7875 is the smallest.
    assert (sel["balanced"]["gamma"], sel["balanced"]["lambda"]) == (0.5, 0.5)
    assert sel["balanced"]["balanced_score"] == pytest.approx(0.5 * 1.9 / 4 + 0.5 * 1.1)
    # All weight on Global -> Balanced becomes MinMSE; all on Edge -> the prior (first minimum: lambda 0).
    only_global = select_operating_points(global_mse, edge_mse, GAMMAS, LAMBDAS, global_weight=1.0)
    assert only_global["balanced"]["gamma"] == 1.0 and only_global["balanced"]["lambda"] == 0.5
    only_edge = select_operating_points(global_mse, edge_mse, GAMMAS, LAMBDAS, global_weight=0.0)
    assert (only_edge["balanced"]["gamma"], only_edge["balanced"]["lambda"]) == (0.0, 0.0)


def test_selection_rejects_bad_grids():
    with pytest.raises(ValueError, match="3x3"):
        select_operating_points(np.zeros((2, 3)), np.zeros((2, 3)), GAMMAS, LAMBDAS)
    with pytest.raises(ValueError, match="gamma = 0"):
        select_operating_points(np.ones((1, 3)), np.ones((1, 3)), (0.5,), LAMBDAS)
    bad = np.ones((3, 3))
    bad[1, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        select_operating_points(bad, np.ones((3, 3)), GAMMAS, LAMBDAS)
