"""The simple DDPM objective (Ho et al. 2020): E_{t, eps} || eps - eps_theta(sqrt(abar_t) x0 + sqrt(1-abar_t) eps, t) ||^2."""

from __future__ import annotations

import torch

from models.diffusion.path import q_sample
from models.diffusion.schedule import NoiseSchedule
from models.diffusion.solver import EpsilonModel


def epsilon_loss(
    eps_model: EpsilonModel, schedule: NoiseSchedule, x0: torch.Tensor, weight: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared epsilon error over x0 (B, ...) with t ~ U{0..T-1} per sample; `weight` (broadcastable to x0)
    turns it into a weighted mean. Returns (loss scalar, per-sample loss (B,) for per-step diagnostics)."""
    batch = x0.shape[0]
    t = torch.randint(0, schedule.num_train_steps, (batch,), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x_t = q_sample(schedule, x0, t, noise)
    squared_error = (eps_model(x_t, t).float() - noise.float()) ** 2                      # (B, ...)
    if weight is None:
        weight = torch.ones_like(squared_error)
    weight = weight.to(squared_error.dtype).expand_as(squared_error)
    dims = tuple(range(1, squared_error.dim()))
    per_sample = (weight * squared_error).sum(dims) / weight.sum(dims).clamp(min=1.0)
    loss = (weight * squared_error).sum() / weight.sum().clamp(min=1.0)
    return loss, per_sample
