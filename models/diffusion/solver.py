"""Reverse-process samplers over a strided timestep grid: DDPM (ancestral, respaced) and DDIM (eta).

`sample` runs `steps` network evaluations (NFE = steps). DDIM with eta = 0 is the deterministic probability-flow
sampler of Song et al. (2021); eta = 1 is the same as strided DDPM (both give the posterior mean and variance of
q(x_s | x_t, x0_hat)), which the tests check.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from models.diffusion.path import posterior_mean_variance, predict_eps, predict_x0
from models.diffusion.schedule import NoiseSchedule

EpsilonModel = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]   # (x_t (B, ...), t (B,) long) -> eps (B, ...)
SAMPLERS = ("ddim", "ddpm")
SPACINGS = ("trailing", "leading", "linspace")


# ------------------------------------------------------------------------------------------------
#                                          Timestep grid
# ------------------------------------------------------------------------------------------------

def timestep_grid(num_train_steps: int, steps: int, spacing: str = "trailing") -> list[int]:
    """`steps + 1` strictly decreasing training-step indices, the last one -1 (clean data).

    trailing: T-1, T-1-T/steps, ... (starts at the noisiest step; Lin et al. 2024 show leading spacing, which starts
    at T - T/steps, leaves signal the model never saw at that noise level); leading: (steps-1)*T//steps, ..., 0;
    linspace: round(linspace(T-1, 0, steps))."""
    if not 1 <= steps <= num_train_steps:
        raise ValueError(f"sampling steps must be in [1, {num_train_steps}] (the training steps), got {steps}")
    if spacing == "trailing":
        grid = [round(num_train_steps - i * num_train_steps / steps) - 1 for i in range(steps)]
    elif spacing == "leading":
        grid = [(steps - 1 - i) * (num_train_steps // steps) for i in range(steps)]
    elif spacing == "linspace":
        grid = torch.linspace(num_train_steps - 1, 0, steps, dtype=torch.float64).round().long().tolist()
    else:
        raise ValueError(f"unknown timestep spacing {spacing!r}; choose one of {', '.join(SPACINGS)}")
    return grid + [-1]


# ------------------------------------------------------------------------------------------------
#                                          Single steps
# ------------------------------------------------------------------------------------------------

def _denoised(
    schedule: NoiseSchedule, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, clip_x0: bool,
    clip_range: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """x0_hat from the predicted noise, clipped to the data range [-clip_range, clip_range] if asked (a float, or a
    tensor broadcasting over the last dimension); eps made consistent with it."""
    x0 = predict_x0(schedule, x_t, t, eps)
    if clip_x0:
        bound = torch.as_tensor(clip_range, dtype=x0.dtype, device=x0.device)
        x0 = x0.clamp(-bound, bound)
        eps = predict_eps(schedule, x_t, t, x0)
    return x0, eps


def ddpm_step(
    schedule: NoiseSchedule, x_t: torch.Tensor, t: torch.Tensor, t_prev: torch.Tensor, eps: torch.Tensor,
    noise: torch.Tensor, clip_x0: bool = True, clip_range: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """x_s ~ q(x_s | x_t, x0_hat) (ancestral step; posterior variance, zero when s = -1)."""
    x0, _ = _denoised(schedule, x_t, t, eps, clip_x0, clip_range)
    mean, variance = posterior_mean_variance(schedule, x0, x_t, t, t_prev)
    return mean + variance.sqrt() * noise


def ddim_step(
    schedule: NoiseSchedule, x_t: torch.Tensor, t: torch.Tensor, t_prev: torch.Tensor, eps: torch.Tensor,
    eta: float = 0.0, noise: torch.Tensor | None = None, clip_x0: bool = True, clip_range: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """x_s = sqrt(abar_s) x0_hat + sqrt(1 - abar_s - sigma^2) eps_hat + sigma z, sigma = eta * posterior std."""
    if eta < 0.0:
        raise ValueError(f"DDIM eta must be >= 0, got {eta}")
    x0, eps = _denoised(schedule, x_t, t, eps, clip_x0, clip_range)
    _, variance = posterior_mean_variance(schedule, x0, x_t, t, t_prev)
    sigma2 = eta**2 * variance
    abar_s = schedule.alpha_bar(t_prev).to(x_t.dtype).reshape(variance.shape)
    x_prev = abar_s.sqrt() * x0 + (1.0 - abar_s - sigma2).clamp(min=0.0).sqrt() * eps
    if eta > 0.0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        x_prev = x_prev + sigma2.sqrt() * noise
    return x_prev


# ------------------------------------------------------------------------------------------------
#                                          Sampling loop
# ------------------------------------------------------------------------------------------------

@torch.no_grad()
def sample(
    eps_model: EpsilonModel, schedule: NoiseSchedule, noise: torch.Tensor, steps: int = 100, sampler: str = "ddim",
    eta: float = 0.0, spacing: str = "trailing", clip_x0: bool = True, generator: torch.Generator | None = None,
    clip_range: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Denoise x_T = `noise` (B, ...) to x_0 in `steps` model evaluations. Math in float32 whatever the model's
    autocast dtype. `generator` drives the per-step noise of stochastic samplers (ddpm, or ddim with eta > 0);
    clip_range: the data range x0_hat is clipped to when clip_x0 (a float or a tensor over the last dimension)."""
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {', '.join(SAMPLERS)}")
    if eta < 0.0:
        raise ValueError(f"DDIM eta must be >= 0, got {eta}")
    grid = timestep_grid(schedule.num_train_steps, steps, spacing)
    stochastic = sampler == "ddpm" or eta > 0.0
    x = noise.float()
    batch = x.shape[0]
    for t_cur, t_next in zip(grid[:-1], grid[1:], strict=True):
        t = torch.full((batch,), t_cur, dtype=torch.long, device=x.device)
        s = torch.full((batch,), t_next, dtype=torch.long, device=x.device)
        eps = eps_model(x, t).float()
        z = torch.randn(x.shape, generator=generator, device=x.device) if stochastic else None
        if sampler == "ddpm":
            x = ddpm_step(schedule, x, t, s, eps, z, clip_x0, clip_range)
        else:
            x = ddim_step(schedule, x, t, s, eps, eta, z, clip_x0, clip_range)
    return x
