"""Train-split normalization statistics, accumulated in one streaming pass (never the whole split in memory).

Per coordinate (x, y, z) mean and population std of:
    velocity      q_t - q_{t-1}              every vertex, t = 1..T-1   (the prior's input feature)
    acceleration  q_{t+1} - 2 q_t + q_{t-1}  free vertices, t = 1..T-2  (the prior's target; loss on free vertices)
    displacement  q_{t+1} - q_t              free vertices, t = 0..T-2  (the per-step targets dQ of the residual
                                                                         and DDPM models; grasped rows are given)
    action        a_t                        every step, t = 0..T-2
Differences are taken in float32 (as the models compute them), moments are accumulated in float64 with Chan's
parallel update, so the result does not depend on how the data is chunked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from clothsim.episodes import Episodes
from clothsim.fileio import read_json, write_json_atomic

STD_FLOOR = 1e-8
TERMS = ("velocity", "accel", "disp", "action")
_EPISODES_PER_UPDATE = 16  # bounds the float64 temporaries at paper scale (~70 MB)


# ------------------------------------------------------------------------------------------------
#                                      NormStats
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class NormStats:
    velocity_mean: np.ndarray  # (3,) float64
    velocity_std: np.ndarray
    accel_mean: np.ndarray
    accel_std: np.ndarray
    disp_mean: np.ndarray
    disp_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    velocity_count: int = 0  # number of 3-vectors each moment was computed from
    accel_count: int = 0
    disp_count: int = 0
    action_count: int = 0
    num_episodes: int = 0

    def to_dict(self) -> dict:
        return {f.name: (getattr(self, f.name).tolist() if isinstance(getattr(self, f.name), np.ndarray)
                         else int(getattr(self, f.name))) for f in fields(self)}

    @staticmethod
    def from_dict(d: dict) -> NormStats:
        kwargs = {}
        for f in fields(NormStats):
            if f.name not in d:
                raise ValueError(f"normalization stats lack {f.name!r}")
            value = d[f.name]
            if f.name.endswith(("_mean", "_std")):
                value = np.asarray(value, dtype=np.float64)
                if value.shape != (3,) or not np.all(np.isfinite(value)):
                    raise ValueError(f"normalization stats {f.name!r} must be 3 finite numbers, got {d[f.name]}")
            kwargs[f.name] = value if f.name.endswith(("_mean", "_std")) else int(value)
        return NormStats(**kwargs)

    def save(self, path: Path) -> None:
        write_json_atomic(path, self.to_dict())

    @staticmethod
    def load(path: Path) -> NormStats:
        return NormStats.from_dict(read_json(path, "normalization statistics"))


# ------------------------------------------------------------------------------------------------
#                                      Streaming accumulation
# ------------------------------------------------------------------------------------------------

class MomentAccumulator:
    """Running count / mean / M2 of 3-vectors (Chan et al. pairwise update)."""

    def __init__(self) -> None:
        self.count = 0
        self.mean = np.zeros(3, dtype=np.float64)
        self.m2 = np.zeros(3, dtype=np.float64)

    def update(self, x: np.ndarray) -> None:
        """Fold in the 3-vectors x (M, 3). The batch's mean and M2 are row-order sums, x_0 + x_1 + ... (what
        np.sum over the rows of an (M, 3) array computes), taken per coordinate by np.add.accumulate along a
        contiguous row: the same additions in the same order, so the same bits, without numpy's per-row overhead
        of a 3-wide reduction. A coordinate-major x (the transpose of a (3, M) array, as `episode_terms` returns)
        becomes that row layout with one converting copy."""
        cols = np.array(np.asarray(x).reshape(-1, 3).T, dtype=np.float64, order="C")  # (3, M), private
        m = cols.shape[1]
        if m == 0:
            return
        batch_mean = np.add.accumulate(cols, axis=1)[:, -1] / m
        cols -= batch_mean[:, None]
        cols *= cols  # the same values as (x - batch_mean) ** 2
        self._combine(m, batch_mean, np.add.accumulate(cols, axis=1, out=cols)[:, -1].copy())

    def merge(self, other: MomentAccumulator) -> None:
        """Fold in another accumulator's moments, as if its values had come through `update` as one batch."""
        if other.count:
            self._combine(other.count, other.mean, other.m2)

    def _combine(self, m: int, batch_mean: np.ndarray, batch_m2: np.ndarray) -> None:
        total = self.count + m
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * (m / total)
        self.m2 = self.m2 + batch_m2 + delta**2 * (self.count * m / total)
        self.count = total

    def std(self) -> np.ndarray:
        if self.count == 0:
            return np.ones(3)
        return np.maximum(np.sqrt(self.m2 / self.count), STD_FLOOR)


def episode_terms(positions: np.ndarray, actions: np.ndarray, grasp_mask: np.ndarray) -> dict[str, np.ndarray]:
    """The four quantities of the module docstring for a batch of episodes, each as (M, 3): velocity in (episode,
    frame, vertex) order, the free-vertex terms in (episode, free vertex, frame) order. They are computed
    coordinate-major (a contiguous (3, M) array, returned transposed), so the differences run along contiguous rows
    and `MomentAccumulator.update` needs no transposing copy; the free vertices' paths are gathered once, before
    differencing (T frames instead of 2T - 3)."""
    by_coord = np.ascontiguousarray(positions.transpose(3, 0, 1, 2))            # (3, E, T, N) float32
    vel = by_coord[:, :, 1:] - by_coord[:, :, :-1]                              # (3, E, T-1, N)
    free = by_coord.transpose(0, 1, 3, 2)[:, ~grasp_mask]                       # (3, F, T) free vertices' paths
    return {
        "velocity": vel.reshape(3, -1).T,
        "accel": (free[:, :, 2:] - 2.0 * free[:, :, 1:-1] + free[:, :, :-2]).reshape(3, -1).T,
        "disp": (free[:, :, 1:] - free[:, :, :-1]).reshape(3, -1).T,
        "action": actions.reshape(-1, 3),
    }


class StatsAccumulator:
    """Feed episodes in any order and chunking; `result()` gives the NormStats of all of them."""

    def __init__(self) -> None:
        self.moments = {term: MomentAccumulator() for term in TERMS}
        self.num_episodes = 0

    def update(self, episodes: Episodes) -> None:
        for lo in range(0, len(episodes), _EPISODES_PER_UPDATE):
            rows = slice(lo, lo + _EPISODES_PER_UPDATE)
            terms = episode_terms(episodes.positions[rows], episodes.actions[rows], episodes.grasp_mask[rows])
            for term, values in terms.items():
                self.moments[term].update(values)
        self.num_episodes += len(episodes)

    def merge(self, other: StatsAccumulator) -> None:
        """Fold in the episodes another accumulator has seen (split feeds one per raw shard, merged in order)."""
        for term, acc in self.moments.items():
            acc.merge(other.moments[term])
        self.num_episodes += other.num_episodes

    def result(self) -> NormStats:
        kwargs = {"num_episodes": self.num_episodes}
        for term, acc in self.moments.items():
            if acc.count and not (np.all(np.isfinite(acc.mean)) and math.isfinite(acc.m2.sum())):
                raise ValueError(f"non-finite {term} statistics: the data holds NaN or inf")
            kwargs[f"{term}_mean"] = acc.mean.copy()
            kwargs[f"{term}_std"] = acc.std()
            kwargs[f"{term}_count"] = acc.count
        return NormStats(**kwargs)
