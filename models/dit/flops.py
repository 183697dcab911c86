"""Model FLOP counting (for FLOP-utilisation numbers in the benchmarks)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode


def count_flops(fn: Callable[[], object], backward: bool = False) -> int:
    """FLOPs torch dispatches while running fn() (matmuls, attention, convolutions), plus the backward of its
    result (a loss, or the first element of a (loss, metrics) tuple) when backward is True."""
    with FlopCounterMode(display=False) as counter:
        out = fn()
        if backward:
            loss = out[0] if isinstance(out, tuple) else out
            if not isinstance(loss, torch.Tensor) or loss.ndim:
                raise ValueError("count_flops(backward=True) needs fn to return a scalar loss tensor")
            loss.backward()
    return counter.get_total_flops()


def loss_flops_per_sample(model: torch.nn.Module, batch: dict[str, torch.Tensor], *args: object) -> float:
    """Training FLOPs (forward + backward of model.loss(batch, *args)) per window of the batch."""
    size = next(iter(batch.values())).shape[0]
    return count_flops(lambda: model.loss(batch, *args), backward=True) / size
