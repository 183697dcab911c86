"""A tiny regression problem with the trainer's interfaces (get_batch, loss), shared by the trainer's tests."""

from __future__ import annotations

import torch
from torch import nn


class ToyWindows:
    """`num` samples of y = x A + b + small noise, served like the loader's in-memory WindowDataset."""

    def __init__(self, num: int = 64, dim: int = 6, seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        self.x = torch.randn(num, dim, generator=gen)
        a = torch.randn(dim, 3, generator=torch.Generator().manual_seed(123))
        self.y = self.x @ a + 0.5 + 0.01 * torch.randn(num, 3, generator=gen)

    def __len__(self) -> int:
        return len(self.x)

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"x": self.x[indices], "y": self.y[indices]}


class ToyModel(nn.Module):
    """An MLP whose loss injects input noise (uses the global RNG, as the prior's training noise does) and counts
    its training calls in an integer buffer (non-float state the EMA must copy, not average)."""

    def __init__(self, dim: int = 6, hidden: int = 32, noise: float = 0.01, blocks: int = 0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.LayerNorm(hidden), nn.SiLU(), nn.Linear(hidden, 3))
        # An optional repeated stack on the input (what cfg.compile_scope = "blocks" compiles), zero-initialised.
        self.blocks = nn.ModuleList(ToyBlock(dim) for _ in range(blocks))
        self.noise = noise
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64))

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        x = batch["x"]
        if self.training:
            x = x + self.noise * torch.randn_like(x)
            self.calls += 1
        for block in self.blocks:
            x = block(x)
        err = (self.net(x) - batch["y"]).square().mean()
        return err, {"rmse": err.detach().sqrt()}  # a 0-d tensor, as the models' losses return them


class ToyBlock(nn.Module):
    """x + W2 tanh(W1 x): a residual block that starts as the identity."""

    def __init__(self, dim: int):
        super().__init__()
        self.inner, self.outer = nn.Linear(dim, dim), nn.Linear(dim, dim)
        nn.init.zeros_(self.outer.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.outer(torch.tanh(self.inner(x)))
