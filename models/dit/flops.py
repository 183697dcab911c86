"""Model FLOP counting (for FLOP-utilisation numbers in the benchmarks)."""

from __future__ import annotations

from collections.abc import Callable

from torch.utils.flop_counter import FlopCounterMode


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs torch dispatches while running fn() (matmuls, attention, convolutions; a backward inside fn counts)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()
