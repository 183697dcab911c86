"""Bootstrap intervals over episodes: they cover the estimate, narrow with more episodes, and pair two methods."""

import numpy as np
import pytest

from pipeline.bootstrap import (
    Resamples,
    difference_interval,
    mean_interval,
    percentile_interval,
    reduction_interval,
    within_noise,
)


def errors(n, seed=0):
    """Per-episode errors of three tasks, skewed like squared rollout errors."""
    rng = np.random.default_rng(seed)
    return rng.gamma(2.0, 1e-5, size=n), np.arange(n) % 3


def test_an_interval_contains_the_mean_and_narrows_with_more_episodes():
    widths = []
    for n in (30, 300, 3000):
        values, tasks = errors(n)
        lo, hi = mean_interval(values, Resamples.draw(tasks, seed=0))
        assert lo < values.mean() < hi
        widths.append(hi - lo)
    assert widths[0] > 2 * widths[1] > 4 * widths[2]  # ~ 1 / sqrt(n): 10x the episodes, ~3x narrower


def test_resamples_keep_the_task_mix_and_per_task_intervals_read_that_task():
    values, tasks = errors(60)
    draws = Resamples.draw(tasks, resamples=500, seed=3)
    assert draws.rows.shape == (500, 60)
    assert (tasks[draws.rows] == tasks[None, :]).all()  # column j always draws an episode of row j's task
    for task in range(3):
        lo, hi = mean_interval(values, draws, task)
        assert lo < values[tasks == task].mean() < hi
    again = Resamples.draw(tasks, resamples=500, seed=3)
    assert (again.rows == draws.rows).all()  # seeded


def test_a_paired_reduction_interval_has_the_known_sign():
    baseline, tasks = errors(200, seed=1)
    rng = np.random.default_rng(2)
    ours = 0.8 * baseline * rng.uniform(0.9, 1.1, size=200)  # 20 % lower on every episode
    draws = Resamples.draw(tasks, seed=0)
    lo, hi = reduction_interval(ours, baseline, draws)
    point = 100 * (baseline.mean() - ours.mean()) / baseline.mean()
    assert 0 < lo < point < hi < 40 and not within_noise([lo, hi])
    lo, hi = reduction_interval(baseline, ours, draws)  # the other way round: an increase
    assert lo < hi < 0
    # Paired: the episodes' spread (much larger than the 20 %) cancels; two unrelated samples would not tell.
    assert hi - lo < 0.3 * abs(point)


def test_a_difference_of_two_equal_methods_is_within_noise():
    first, tasks = errors(200, seed=4)
    second = first * np.random.default_rng(5).uniform(0.95, 1.05, size=200)
    interval = difference_interval(first, second, Resamples.draw(tasks, seed=0))
    assert within_noise(interval)


def test_percentile_interval_reads_the_tails():
    assert percentile_interval(np.arange(1001.0)) == pytest.approx([25.0, 975.0])
