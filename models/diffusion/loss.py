"""DDPM objectives on x_t = sqrt(abar_t) x0 + sqrt(1-abar_t) eps, t ~ U{0..T-1}: the simple epsilon loss (Ho et al.
2020), E || eps - eps_theta(x_t, t) ||^2, and the clean-sample loss of an x0-predicting network, E || x0 -
x0_theta(x_t, t) ||^2 (the epsilon loss weighted by 1 / SNR(t): every noise level teaches the conditional mean)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from models.diffusion.path import q_sample
from models.diffusion.schedule import NoiseSchedule
from models.diffusion.solver import EpsilonModel

SampleModel = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]   # (x_t (B, ...), t (B,) long) -> x0 (B, ...)


def epsilon_loss(
    eps_model: EpsilonModel, schedule: NoiseSchedule, x0: torch.Tensor, weight: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared epsilon error over x0 (B, ...) with t ~ U{0..T-1} per sample; `weight` (broadcastable to x0)
    turns it into a weighted mean. Returns (loss scalar, per-sample loss (B,) for per-step diagnostics)."""
    t, noise, x_t = _noised(schedule, x0, generator)
    return _weighted_mean((eps_model(x_t, t).float() - noise.float()) ** 2, weight)


def sample_loss(
    x0_model: SampleModel, schedule: NoiseSchedule, x0: torch.Tensor, weight: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared error of the predicted clean sample, like `epsilon_loss` otherwise."""
    t, _, x_t = _noised(schedule, x0, generator)
    return _weighted_mean((x0_model(x_t, t).float() - x0.float()) ** 2, weight)


def _noised(schedule: NoiseSchedule, x0: torch.Tensor,
            generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    t = torch.randint(0, schedule.num_train_steps, (x0.shape[0],), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    return t, noise, q_sample(schedule, x0, t, noise)


def _weighted_mean(squared_error: torch.Tensor, weight: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    if weight is None:
        weight = torch.ones_like(squared_error)
    weight = weight.to(squared_error.dtype).expand_as(squared_error)
    dims = tuple(range(1, squared_error.dim()))
    per_sample = (weight * squared_error).sum(dims) / weight.sum(dims).clamp(min=1.0)
    loss = (weight * squared_error).sum() / weight.sum().clamp(min=1.0)
    return loss, per_sample
