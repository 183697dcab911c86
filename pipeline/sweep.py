"""The gamma x lambda sweep (Figure 5) and the choice of the Balanced and MinMSE operating points.

Every grid point is a full autoregressive rollout (the trajectories diverge after the first window). The gamma = 0
row is the GNN-Only prior for every lambda (a zero residual has nothing to smooth), so it is rolled out once.

Selection, on the sweep split only (validation by default):
- MinMSE   = argmin over the grid of the 15-step Global MSE.
- Balanced = argmin of  w * Global / Global_prior + (1 - w) * Edge / Edge_prior,  where Global_prior and Edge_prior
  are the gamma = 0 (GNN-Only) values and w = eval.balanced_global_weight (0.5): each error as a fraction of the
  prior's, weighed equally. Ties go to the smaller gamma, then the smaller lambda.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pipeline.rollout import Predictor

BALANCED_RULE = ("Balanced = argmin over the grid of w * Global/Global_prior + (1 - w) * Edge/Edge_prior, with "
                 "*_prior the gamma = 0 (GNN-Only) values and w = {w}; MinMSE = argmin of Global MSE. "
                 "Both chosen on the {split} split at {h} steps; ties go to the smaller gamma, then lambda.")


def sweep_grid(score: Callable[[Predictor], dict], make_predictor: Callable[[float, float], Predictor],
               gammas: Sequence[float], lambdas: Sequence[float], horizon: int,
               on_point: Callable[[float, float, dict], None] | None = None) -> dict:
    """Score every (gamma, lambda); returns (G, L) arrays `global_mse`, `edge_mse` and per-task summaries."""
    G, L = len(gammas), len(lambdas)
    global_mse, edge_mse = np.zeros((G, L)), np.zeros((G, L))
    per_task: dict[str, dict[str, list[list[float]]]] = {}
    prior_summary = None
    for i, gamma in enumerate(gammas):
        for j, lam in enumerate(lambdas):
            if gamma == 0.0 and prior_summary is not None:
                summary = prior_summary
            else:
                summary = score(make_predictor(float(gamma), float(lam)))
                if gamma == 0.0:
                    prior_summary = summary
            global_mse[i, j] = summary["overall"]["global_mse"][str(horizon)]
            edge_mse[i, j] = summary["overall"]["edge_mse"][str(horizon)]
            for task, node in summary["per_task"].items():
                cell = per_task.setdefault(task, {"global_mse": np.zeros((G, L)).tolist(),
                                                  "edge_mse": np.zeros((G, L)).tolist()})
                cell["global_mse"][i][j] = node["global_mse"][str(horizon)]
                cell["edge_mse"][i][j] = node["edge_mse"][str(horizon)]
            if on_point is not None:
                on_point(float(gamma), float(lam), summary)
    return {"global_mse": global_mse, "edge_mse": edge_mse, "per_task": per_task}


def select_operating_points(global_mse: np.ndarray, edge_mse: np.ndarray, gammas: Sequence[float],
                            lambdas: Sequence[float], global_weight: float = 0.5) -> dict:
    """Balanced and MinMSE (gamma, lambda) from (G, L) grids (module docstring has the rule)."""
    global_mse, edge_mse = np.asarray(global_mse, float), np.asarray(edge_mse, float)
    if global_mse.shape != (len(gammas), len(lambdas)) or edge_mse.shape != global_mse.shape:
        raise ValueError(f"sweep grids must be {len(gammas)}x{len(lambdas)}, got {global_mse.shape} and {edge_mse.shape}")
    if 0.0 not in list(gammas):
        raise ValueError("the Balanced rule needs the gamma = 0 (GNN-Only) row in the sweep")
    if not (np.isfinite(global_mse).all() and np.isfinite(edge_mse).all()):
        raise ValueError("sweep produced non-finite errors; refusing to select operating points")
    row = list(gammas).index(0.0)
    tiny = np.finfo(float).tiny
    prior_global, prior_edge = max(global_mse[row].mean(), tiny), max(edge_mse[row].mean(), tiny)
    score = global_weight * global_mse / prior_global + (1.0 - global_weight) * edge_mse / prior_edge
    # np.argmin on the row-major flattening returns the first minimum: smallest gamma, then smallest lambda.
    bi, bj = np.unravel_index(int(np.argmin(score)), score.shape)
    mi, mj = np.unravel_index(int(np.argmin(global_mse)), global_mse.shape)

    def point(i: int, j: int) -> dict:
        return {"gamma": float(gammas[i]), "lambda": float(lambdas[j]), "global_mse": float(global_mse[i, j]),
                "edge_mse": float(edge_mse[i, j]), "balanced_score": float(score[i, j])}

    return {"balanced": point(bi, bj), "minmse": point(mi, mj),
            "prior": {"global_mse": float(prior_global), "edge_mse": float(prior_edge)},
            "balanced_score": score.tolist()}
