"""Rollout metrics in physical units (metres).

- Per-step MSE: mean over all vertices and coordinates of (q_hat - q*)^2 at one rollout step, per episode.
- h-step Global MSE: the mean of the per-step MSE over steps 1..h (then over episodes).
- Edge strain of material edge (i, j): (|q_i - q_j| - |u_i - u_j|) / |u_i - u_j|, u the template's material coordinates.
  h-step Edge-strain MSE: mean over edges and steps 1..h of (strain_hat - strain*)^2 (then over episodes).
Tables report Global MSE in units of 1e-5 and Edge-strain MSE in units of 1e-3, like the paper; everything stored is
unrounded, and relative improvements are computed from the stored values.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

GLOBAL_UNIT = 1e-5
EDGE_UNIT = 1e-3


# ------------------------------------------------------------------------------------------------
#                                      Per-step errors
# ------------------------------------------------------------------------------------------------

def per_step_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, T, N, 3) x2 -> (B, T): mean squared coordinate error over vertices and coordinates."""
    if pred.shape != target.shape or pred.dim() != 4:
        raise ValueError(f"per_step_mse needs two (B, T, N, 3) tensors, got {tuple(pred.shape)} and {tuple(target.shape)}")
    return (pred.double() - target.double()).pow(2).mean(dim=(2, 3))


def edge_strain(positions: torch.Tensor, edges: torch.Tensor, rest_lengths: torch.Tensor) -> torch.Tensor:
    """(..., N, 3) positions -> (..., E) strain (|q_i - q_j| - L_ij) / L_ij."""
    lengths = (positions[..., edges[:, 0], :] - positions[..., edges[:, 1], :]).norm(dim=-1)  # (..., E)
    return (lengths - rest_lengths) / rest_lengths


def per_step_edge_strain_mse(pred: torch.Tensor, target: torch.Tensor, edges: torch.Tensor,
                             rest_lengths: torch.Tensor) -> torch.Tensor:
    """(B, T, N, 3) x2 -> (B, T): mean over edges of the squared strain error."""
    if pred.shape != target.shape or pred.dim() != 4:
        raise ValueError(f"edge strain needs two (B, T, N, 3) tensors, got {tuple(pred.shape)} and {tuple(target.shape)}")
    edges = edges.to(pred.device).long()
    rest = rest_lengths.to(pred.device).double()
    diff = edge_strain(pred.double(), edges, rest) - edge_strain(target.double(), edges, rest)  # (B, T, E)
    return diff.pow(2).mean(dim=-1)


def horizon_mean(per_step: np.ndarray, h: int) -> np.ndarray:
    """(B, T) per-step values -> (B,) mean over steps 1..h."""
    if not 1 <= h <= per_step.shape[1]:
        raise ValueError(f"horizon {h} is outside the rollout's 1..{per_step.shape[1]} steps")
    return per_step[:, :h].mean(axis=1)


# ------------------------------------------------------------------------------------------------
#                                      Accumulation and summaries
# ------------------------------------------------------------------------------------------------

class MetricAccumulator:
    """Collects per-episode per-step errors batch by batch; `summary` averages them overall and per task."""

    def __init__(self, edges: torch.Tensor, rest_lengths: torch.Tensor):
        self.edges = edges.long()
        self.rest_lengths = rest_lengths
        self._mse: list[np.ndarray] = []
        self._strain: list[np.ndarray] = []
        self._task: list[np.ndarray] = []

    def add(self, pred: torch.Tensor, target: torch.Tensor, task: torch.Tensor) -> None:
        """pred/target (B, T, N, 3), task (B,)."""
        self._mse.append(per_step_mse(pred, target).cpu().numpy())
        self._strain.append(per_step_edge_strain_mse(pred, target, self.edges, self.rest_lengths).cpu().numpy())
        self._task.append(task.detach().cpu().numpy().astype(np.int64))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(E, T) per-step MSE, (E, T) per-step edge-strain MSE, (E,) task ids."""
        if not self._mse:
            raise ValueError("no rollouts were scored")
        return np.concatenate(self._mse), np.concatenate(self._strain), np.concatenate(self._task)

    def summary(self, horizons: Sequence[int], task_names: Sequence[str]) -> dict:
        return summarize(*self.arrays(), horizons=horizons, task_names=task_names)


def _group_summary(mse: np.ndarray, strain: np.ndarray, horizons: Sequence[int]) -> dict:
    return {
        "episodes": int(mse.shape[0]),
        "global_mse": {str(h): float(horizon_mean(mse, h).mean()) for h in horizons},
        "edge_mse": {str(h): float(horizon_mean(strain, h).mean()) for h in horizons},
        "per_step_mse": mse.mean(axis=0).tolist(),
        "per_step_edge_mse": strain.mean(axis=0).tolist(),
    }


def summarize(mse: np.ndarray, strain: np.ndarray, tasks: np.ndarray, horizons: Sequence[int],
              task_names: Sequence[str]) -> dict:
    """Episode-averaged metrics overall and per task (tasks with no episode are left out).

    Every episode weighs the same, so the overall value is the episode-weighted mean of the per-task values.
    """
    out = {"overall": _group_summary(mse, strain, horizons), "per_task": {}}
    for task_id, name in enumerate(task_names):
        rows = tasks == task_id
        if rows.any():
            out["per_task"][name] = _group_summary(mse[rows], strain[rows], horizons)
    return out


def episode_errors(mse: np.ndarray, strain: np.ndarray, horizons: Sequence[int]) -> dict[str, dict[str, np.ndarray]]:
    """Per-episode h-step errors: {"global_mse"|"edge_mse": {str(h): (E,)}}; their mean over a group's episodes is
    the group's value in `summarize` (the same array averaged the same way)."""
    return {"global_mse": {str(h): horizon_mean(mse, h) for h in horizons},
            "edge_mse": {str(h): horizon_mean(strain, h) for h in horizons}}


def relative_improvement(ours: float, baseline: float) -> float:
    """Percent reduction of `ours` relative to `baseline` (positive = better), from unrounded values."""
    if baseline == 0:
        return float("nan")
    return 100.0 * (baseline - ours) / baseline
