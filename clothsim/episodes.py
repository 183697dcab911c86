"""Whole episodes in memory: DESIGN.md's Episode contract (clothsim -> dataset), one container for the simulator's
batches and the dataset's store rows.

E episodes of T frames (one frame = one 0.08 s control step) of an N-vertex template, metres, y up:
    positions  (E, T, N, 3) float32
    actions    (E, T-1, 3)  float32   actions[e, t] moves the grasped vertices from frame t to t+1, exactly
    grasp_mask (E, N)       bool      fixed for the episode
    task       (E,)         int64     clothsim.tasks.TASK_NAMES
    episode_id (E,)         int64
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

# name -> dtype, in the order above (the dataset's stores hold exactly these arrays)
EPISODE_ARRAYS: dict[str, str] = {
    "positions": "float32",
    "actions": "float32",
    "grasp_mask": "bool",
    "task": "int64",
    "episode_id": "int64",
}


def episode_shapes(num_episodes: int, num_frames: int, num_vertices: int) -> dict[str, tuple[int, ...]]:
    """The shape of each episode array for E episodes of T frames and N vertices."""
    e, t, n = num_episodes, num_frames, num_vertices
    return {"positions": (e, t, n, 3), "actions": (e, t - 1, 3), "grasp_mask": (e, n), "task": (e,),
            "episode_id": (e,)}


def row_indices(rows) -> np.ndarray:
    """Row indices from indices or a boolean mask over the rows."""
    rows = np.asarray(rows)
    return np.flatnonzero(rows) if rows.dtype == bool else rows


@dataclass
class Episodes:
    """A batch of whole episodes as numpy arrays (shapes and meaning in the module docstring)."""

    positions: np.ndarray   # (E, T, N, 3) float32
    actions: np.ndarray     # (E, T-1, 3) float32
    grasp_mask: np.ndarray  # (E, N) bool
    task: np.ndarray        # (E,) int64
    episode_id: np.ndarray  # (E,) int64

    @classmethod
    def allocate(cls, num_episodes: int, num_frames: int, num_vertices: int) -> Episodes:
        """Zeroed arrays for E episodes, to be filled row by row."""
        shapes = episode_shapes(num_episodes, num_frames, num_vertices)
        return cls(**{name: np.zeros(shapes[name], dtype) for name, dtype in EPISODE_ARRAYS.items()})

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in EPISODE_ARRAYS}

    def select(self, rows) -> Episodes:
        """The episodes at `rows` (indices or a boolean mask), as the same kind of container."""
        rows = row_indices(rows)
        return dataclasses.replace(self, **{name: arr[rows] for name, arr in self.arrays().items()})

    @staticmethod
    def concat(parts: list[Episodes]) -> Episodes:
        return Episodes(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in EPISODE_ARRAYS})


@dataclass
class EpisodeBatch(Episodes):
    """What `clothsim.simulate` returns: the episodes and each one's validity verdict (dataset generation writes
    only the valid ones)."""

    valid: np.ndarray       # (E,) bool
    reject_reason: list[str] = field(default_factory=list)  # (E,) "" where valid
    seed: int = 0

    def select(self, rows) -> EpisodeBatch:
        rows = row_indices(rows)
        return dataclasses.replace(super().select(rows), valid=self.valid[rows],
                                   reject_reason=[self.reject_reason[i] for i in rows])

    @staticmethod
    def concat(parts: list[EpisodeBatch]) -> EpisodeBatch:
        """The batches one after another (all simulated from one seed)."""
        return EpisodeBatch(**Episodes.concat(parts).arrays(), valid=np.concatenate([p.valid for p in parts]),
                            reject_reason=[r for p in parts for r in p.reject_reason], seed=parts[0].seed)
