"""95 % bootstrap intervals over test episodes: of a mean error, and of a paired relative reduction or difference.

Percentile bootstrap, stratified by task: every resample draws, within each task, as many episodes as the task has
(with replacement), so the overall mean keeps the evaluation's task mix. One set of draws (`Resamples`) serves every
method, horizon and metric of an evaluation: intervals of a reduction or a difference are paired (both errors of a
resample are means over the same episodes), and a task's interval reads that task's columns of the same draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RESAMPLES = 2000
LEVEL = 0.95
METHOD = "percentile"


@dataclass(frozen=True)
class Resamples:
    """(R, E) episode rows of R task-stratified resamples; column j always holds an episode of row j's task."""

    rows: np.ndarray
    tasks: np.ndarray

    @classmethod
    def draw(cls, tasks: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> Resamples:
        tasks = np.asarray(tasks)
        rng = np.random.default_rng(seed)
        rows = np.empty((resamples, len(tasks)), dtype=np.int64)
        for task in np.unique(tasks):
            members = np.flatnonzero(tasks == task)
            rows[:, members] = members[rng.integers(0, len(members), size=(resamples, len(members)))]
        return cls(rows, tasks)

    def means(self, values: np.ndarray, task: int | None = None) -> np.ndarray:
        """(R,) mean of per-episode `values` (E,) in every resample, over all episodes or one task's."""
        rows = self.rows if task is None else self.rows[:, self.tasks == task]
        return np.asarray(values, dtype=np.float64)[rows].mean(axis=1)


def percentile_interval(stats: np.ndarray, level: float = LEVEL) -> list[float]:
    """[lo, hi]: the (1 - level) / 2 and (1 + level) / 2 quantiles of bootstrap statistics."""
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(np.asarray(stats, dtype=np.float64), [tail, 100.0 - tail])
    return [float(lo), float(hi)]


def mean_interval(values: np.ndarray, draws: Resamples, task: int | None = None) -> list[float]:
    """Interval of the mean of per-episode `values`."""
    return percentile_interval(draws.means(values, task))


def reduction_interval(ours: np.ndarray, baseline: np.ndarray, draws: Resamples, task: int | None = None) -> list[float]:
    """Interval of the percent reduction 100 (mean baseline - mean ours) / mean baseline, both means over the same
    resampled episodes (paired)."""
    a, b = draws.means(ours, task), draws.means(baseline, task)
    with np.errstate(divide="ignore", invalid="ignore"):
        return percentile_interval(100.0 * (b - a) / b)


def difference_interval(first: np.ndarray, second: np.ndarray, draws: Resamples,
                        task: int | None = None) -> list[float]:
    """Interval of mean first - mean second over the same resampled episodes (paired)."""
    return percentile_interval(draws.means(first, task) - draws.means(second, task))


def within_noise(interval: list[float]) -> bool:
    """Whether an interval of a difference (or a reduction) includes zero."""
    return bool(interval[0] <= 0.0 <= interval[1])
