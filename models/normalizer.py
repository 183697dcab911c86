"""Per-channel feature normalizer, MeshGraphNets style, living in the model's state dict.

Two ways to get statistics:
- online accumulation: running sum / sum of squares / count over the first `max_accumulations` calls, std clipped
  below at `std_epsilon` (MeshGraphNets' Normalizer);
- `set_stats(mean, std)`: take them from the training split's NormStats; this freezes the normalizer.

The update is branchless (a 0/1 gate instead of an `if` on a buffer), so accumulating never syncs a GPU stream and
stays friendly to CUDA graphs / torch.compile. Sums are float64 (also per batch) so neither a million batches nor
a large mean over a small std loses precision.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["Normalizer"]


class Normalizer(nn.Module):
    count: torch.Tensor  # () float64, samples accumulated
    num_accumulations: torch.Tensor  # () int64, accumulate calls so far
    sum: torch.Tensor  # (C,) float64
    sum_sq: torch.Tensor  # (C,) float64
    mean: torch.Tensor  # (C,) float32
    std: torch.Tensor  # (C,) float32

    def __init__(self, size: int, max_accumulations: int = 1_000_000, std_epsilon: float = 1e-8) -> None:
        super().__init__()
        if size <= 0 or max_accumulations < 0 or std_epsilon <= 0:
            raise ValueError(f"bad normalizer settings: size={size}, max_accumulations={max_accumulations}, "
                             f"std_epsilon={std_epsilon}")
        self.size = size
        self.max_accumulations = max_accumulations
        self.std_epsilon = std_epsilon
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("num_accumulations", torch.zeros((), dtype=torch.int64))
        self.register_buffer("sum", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("sum_sq", torch.zeros(size, dtype=torch.float64))
        # Before any data: identity (mean 0, std 1), not MeshGraphNets' std = epsilon, which would explode inputs.
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    # --------------------------------------------------------------------------------------------
    #                                  Statistics
    # --------------------------------------------------------------------------------------------

    @torch.no_grad()
    def accumulate(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """Add the rows of x (..., C) to the running moments; weight (...) in {0, 1} selects rows."""
        self._check(x)
        x = x.detach().double().reshape(-1, self.size)  # (M, C); float64 so sum_sq - mean^2 does not cancel
        if weight is None:
            batch_count = torch.full((), x.shape[0], dtype=torch.float64, device=x.device)
            batch_sum, batch_sum_sq = x.sum(0), (x * x).sum(0)
        else:
            w = weight.detach().reshape(-1, 1).to(x.dtype)  # (M, 1)
            if w.shape[0] != x.shape[0]:
                raise ValueError(f"normalizer weight has {w.shape[0]} rows for {x.shape[0]} feature rows")
            batch_count = w.sum()
            batch_sum, batch_sum_sq = (x * w).sum(0), (x * x * w).sum(0)
        gate = (self.num_accumulations < self.max_accumulations).double()  # 0 once full or frozen
        self.count.add_(gate * batch_count)
        self.sum.add_(gate * batch_sum)
        self.sum_sq.add_(gate * batch_sum_sq)
        self.num_accumulations.add_(gate.long())
        safe_count = self.count.clamp_min(1.0)
        mean = self.sum / safe_count
        std = (self.sum_sq / safe_count - mean * mean).clamp_min(0.0).sqrt().clamp_min(self.std_epsilon)
        has_data = self.count > 0
        self.mean.copy_(torch.where(has_data, mean, self.mean.double()).float())
        self.std.copy_(torch.where(has_data, std, self.std.double()).float())

    @torch.no_grad()
    def set_stats(self, mean: Sequence[float] | torch.Tensor, std: Sequence[float] | torch.Tensor,
                  count: float = 0.0) -> None:
        """Use fixed statistics (e.g. the training split's NormStats) and stop accumulating."""
        mean_t = torch.as_tensor(mean, dtype=torch.float64).reshape(-1)
        std_t = torch.as_tensor(std, dtype=torch.float64).reshape(-1)
        if mean_t.numel() != self.size or std_t.numel() != self.size:
            raise ValueError(f"normalizer expects {self.size} means and stds, got {mean_t.numel()} and {std_t.numel()}")
        if not (torch.isfinite(mean_t).all() and torch.isfinite(std_t).all()) or (std_t < 0).any():
            raise ValueError("normalizer statistics must be finite with std >= 0")
        std_t = std_t.clamp_min(self.std_epsilon)
        self.mean.copy_(mean_t.float())
        self.std.copy_(std_t.float())
        self.count.fill_(float(count))
        self.sum.copy_(mean_t * count)
        self.sum_sq.copy_((std_t * std_t + mean_t * mean_t) * count)
        self.num_accumulations.fill_(self.max_accumulations)

    def stats(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "count": float(self.count),
                "accumulations": int(self.num_accumulations), "frozen": bool(self.num_accumulations >= self.max_accumulations)}

    # --------------------------------------------------------------------------------------------
    #                                  Transform
    # --------------------------------------------------------------------------------------------

    def forward(self, x: torch.Tensor, accumulate: bool = False, weight: torch.Tensor | None = None) -> torch.Tensor:
        """Normalize x (..., C), first adding it to the statistics when `accumulate`."""
        if accumulate:
            self.accumulate(x, weight)
        return self.normalize(x)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return x * self.std + self.mean

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.size:
            raise ValueError(f"normalizer expects {self.size} channels, got shape {tuple(x.shape)}")

    def extra_repr(self) -> str:
        return f"size={self.size}, max_accumulations={self.max_accumulations}"
