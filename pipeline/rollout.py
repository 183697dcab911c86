"""Long-horizon autoregressive rollout: T = W * H steps over W non-overlapping H-step windows.

Only the first window sees observed states; every later window takes the last K *predicted* states as its history,
and the predictor recomputes prior, residual and grasp constraints from scratch each window. `rollout_batch` is
handed only the K observed frames, so it cannot read ground truth past the first window even by mistake.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol

import numpy as np
import torch

from dataset.windows import H_FUTURE, K_HIST, check_rollout_horizon


class Predictor(Protocol):
    """Anything that maps one window batch (DESIGN.md "Window", without `future`) to future positions."""

    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:  # (B, H, N, 3)
        ...


# ------------------------------------------------------------------------------------------------
#                                      Checks
# ------------------------------------------------------------------------------------------------

def check_horizon(horizon: int, start_frame: int, num_frames: int) -> int:
    """Validate a rollout length; returns the number of windows W."""
    check_rollout_horizon(horizon)
    if start_frame < 0 or start_frame + K_HIST + horizon > num_frames:
        raise ValueError(f"a {horizon}-step rollout from frame {start_frame} needs {start_frame + K_HIST + horizon} "
                         f"frames; episodes have {num_frames}")
    return horizon // H_FUTURE


# ------------------------------------------------------------------------------------------------
#                                      Rollout
# ------------------------------------------------------------------------------------------------

@torch.no_grad()
def rollout_batch(predictor: Predictor, observed: torch.Tensor, actions: torch.Tensor, grasp_mask: torch.Tensor,
                  task: torch.Tensor, episode: torch.Tensor, start_frame: int, horizon: int) -> torch.Tensor:
    """Roll B episodes forward `horizon` steps.

    observed (B, K, N, 3) the only states used; actions (B, >= horizon + K - 1, 3) the episode's planned actions
    indexed by frame (actions[:, t] moves frame t to t+1); returns predicted positions (B, horizon, N, 3).
    """
    B, K, N, _ = observed.shape
    if K != K_HIST:
        raise ValueError(f"rollout needs K={K_HIST} observed frames, got {K}")
    num_windows = horizon // H_FUTURE
    hist = observed.float()                                          # (B, K, N, 3)
    windows = []
    for w in range(num_windows):
        t = start_frame + K_HIST - 1 + w * H_FUTURE                  # last frame the window conditions on
        batch = {
            "hist": hist,
            "actions": actions[:, t : t + H_FUTURE].float(),         # (B, H, 3) = a_{t+1..t+H}
            "grasp_mask": grasp_mask,
            "task": task,
            "episode": episode,
            "start": torch.full_like(episode, t - K_HIST + 1),
        }
        future = predictor.predict(batch)
        if tuple(future.shape) != (B, H_FUTURE, N, 3):
            raise ValueError(f"predictor returned {tuple(future.shape)}, expected {(B, H_FUTURE, N, 3)}")
        future = future.float()                                      # (B, H, N, 3)
        windows.append(future)
        hist = torch.cat([hist, future], dim=1)[:, -K_HIST:]         # last K predicted states
    return torch.cat(windows, dim=1)                                 # (B, T, N, 3)


def episode_chunks(num_episodes: int, batch_size: int) -> Iterator[slice]:
    for lo in range(0, num_episodes, batch_size):
        yield slice(lo, min(lo + batch_size, num_episodes))


def rollout_episodes(predictor: Predictor, episodes: dict[str, torch.Tensor], horizon: int, start_frame: int = 0,
                     rows: slice | torch.Tensor = slice(None)) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll out the episodes `rows` of an `EpisodeDataset.as_tensors` dict.

    Returns (prediction, ground truth), each (B, horizon, N, 3); ground truth is cut here, after the rollout.
    """
    positions = episodes["positions"][rows]                          # (B, T_frames, N, 3)
    check_horizon(horizon, start_frame, positions.shape[1])
    observed = positions[:, start_frame : start_frame + K_HIST]      # (B, K, N, 3)
    pred = rollout_batch(predictor, observed, episodes["actions"][rows], episodes["grasp_mask"][rows],
                         episodes["task"][rows], episodes["episode"][rows], start_frame, horizon)
    target = positions[:, start_frame + K_HIST : start_frame + K_HIST + horizon].float()
    return pred, target


def select_episodes(tasks: np.ndarray, max_episodes: int, num_tasks: int = 3) -> np.ndarray:
    """Row indices of a task-balanced subset (round-robin over tasks, in split order); 0 = all rows."""
    if max_episodes <= 0 or max_episodes >= len(tasks):
        return np.arange(len(tasks))
    per_task = [list(np.flatnonzero(tasks == k)) for k in range(num_tasks)]
    chosen: list[int] = []
    while len(chosen) < max_episodes and any(per_task):
        for rows in per_task:
            if rows and len(chosen) < max_episodes:
                chosen.append(rows.pop(0))
    return np.sort(np.asarray(chosen, dtype=np.int64))
