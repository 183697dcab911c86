"""Configs of the dataset layer: how episodes are generated and how they are split (composed by pipeline)."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

NUM_TASKS = 3  # clothsim.tasks.TASK_NAMES: corner-to-side-fold, diagonal-fold, vertical-lift


@dataclass(frozen=True)
class GenerateConfig:
    episodes: int = 31034         # the paper's trajectory count
    seed: int = 0                 # episode i depends only on (seed, i)
    batch: int = 64               # episodes simulated together in one launch (does not change the data)
    shard_size: int = 256         # episode slots per zarr shard
    tasks: tuple[int, ...] = ()   # () = all three; slot i gets tasks[i % len(tasks)]
    device: str = "cpu"
    workers: int = 1              # CPU processes (spawn); does not change the data
    max_attempts: int = 3         # simulations tried per slot before the slot counts as a shortfall

    def validate(self) -> None:
        validate_generation(self.episodes, self.batch, self.shard_size, self.workers, self.max_attempts,
                            self.tasks or None)


@dataclass(frozen=True)
class SplitConfig:
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train, val, test (of the episodes of every task)
    stride: int = 2                                          # frames between window starts
    seed: int = 0

    def validate(self) -> None:
        validate_fractions(self.fractions)
        positive_int("stride", self.stride)


# ------------------------------------------------------------------------------------------------
#                                      Validation (one-line ValueErrors)
# ------------------------------------------------------------------------------------------------

def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def validate_tasks(tasks) -> tuple[int, ...]:
    """Task ids to cycle through by slot; None/() means all tasks."""
    if tasks is None or len(tasks) == 0:
        return tuple(range(NUM_TASKS))
    out = []
    for t in tasks:
        if isinstance(t, bool) or not isinstance(t, numbers.Integral) or not 0 <= int(t) < NUM_TASKS:
            raise ValueError(f"task ids must be in 0..{NUM_TASKS - 1}, got {t!r}")
        if int(t) in out:
            raise ValueError(f"task {int(t)} is listed twice in tasks {tuple(tasks)}")
        out.append(int(t))
    return tuple(out)


def validate_generation(episodes, batch, shard_size, workers, max_attempts, tasks) -> tuple[int, ...]:
    positive_int("episodes", episodes)
    positive_int("batch", batch)
    positive_int("shard_size", shard_size)
    positive_int("workers", workers)
    positive_int("max_attempts", max_attempts)
    return validate_tasks(tasks)


def validate_fractions(fractions) -> tuple[float, float, float]:
    try:
        values = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ValueError(f"fractions must be three numbers (train val test), got {fractions!r}") from None
    if len(values) != 3:
        raise ValueError(f"fractions must be three numbers (train val test), got {len(values)}")
    if not all(math.isfinite(f) for f in values) or any(f <= 0 for f in values):
        raise ValueError(f"fractions must all be positive (a zero fraction leaves a split empty), got {values}")
    if abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"fractions must sum to 1, got {values} (sum {sum(values):.6g})")
    return values
