"""Windows of K observed + H future frames cut from whole episodes (DESIGN.md "Window").

A window starting at frame s has t = s + K - 1 as its last observed frame:
hist = positions[s : s+K], future = positions[s+K : s+K+H], actions = actions[t : t+H].
"""

from __future__ import annotations

import numpy as np

K_HIST = 3
H_FUTURE = 5
WINDOW_FRAMES = K_HIST + H_FUTURE


def window_starts(num_frames: int, stride: int) -> np.ndarray:
    """Valid start frames s (every `stride`-th) of an episode with `num_frames` frames.  # (S,) int64"""
    if stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    if num_frames < WINDOW_FRAMES:
        raise ValueError(f"episodes have {num_frames} frames; a window needs K+H = {WINDOW_FRAMES}")
    return np.arange(0, num_frames - WINDOW_FRAMES + 1, stride, dtype=np.int64)


def window_index(num_episodes: int, num_frames: int, stride: int) -> np.ndarray:
    """(episode row, start) of every window of every episode, row-major.  # (W, 2) int64"""
    starts = window_starts(num_frames, stride)
    rows = np.repeat(np.arange(num_episodes, dtype=np.int64), len(starts))
    return np.stack([rows, np.tile(starts, num_episodes)], axis=1)


def cut_window(positions: np.ndarray, actions: np.ndarray, start: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode's window at `start`: hist (K,N,3), future (H,N,3), actions (H,3)."""
    t = start + K_HIST - 1
    return (positions[start : start + K_HIST], positions[start + K_HIST : start + WINDOW_FRAMES],
            actions[t : t + H_FUTURE])


def check_rollout_horizon(horizon: int, what: str = "rollout horizon") -> int:
    """A rollout length must be a positive multiple of H (whole windows); ValueError naming `what` otherwise."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0 or horizon % H_FUTURE:
        raise ValueError(f"{what} must be a positive multiple of H={H_FUTURE}, got {horizon}")
    return horizon
