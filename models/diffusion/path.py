"""The forward (noising) process q(x_t | x_0) and its posterior q(x_s | x_t, x_0), s < t.

All functions broadcast per-sample coefficients over the trailing dimensions of x: `t` is a LongTensor (B,).
Strided posteriors (s < t - 1) use the respaced betas 1 - alpha-bar_t / alpha-bar_s (Nichol & Dhariwal 2021),
so one formula serves the full 1,000-step chain and any sub-sequence of it.
"""

from __future__ import annotations

import torch

from models.diffusion.schedule import NoiseSchedule


def _per_sample(coef: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) broadcastable against `like` (B, ...), in like's dtype."""
    return coef.to(like.dtype).reshape(coef.shape[0], *([1] * (like.dim() - 1)))


# ------------------------------------------------------------------------------------------------
#                                   Forward process q(x_t | x_0)
# ------------------------------------------------------------------------------------------------

def q_sample(schedule: NoiseSchedule, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps."""
    abar = _per_sample(schedule.alpha_bar(t), x0)
    return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise


def predict_x0(schedule: NoiseSchedule, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Invert q_sample for x0 given the noise: x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)."""
    abar = _per_sample(schedule.alpha_bar(t), x_t)
    return (x_t - (1.0 - abar).sqrt() * eps) / abar.sqrt()


def predict_eps(schedule: NoiseSchedule, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """Invert q_sample for the noise given x0: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
    abar = _per_sample(schedule.alpha_bar(t), x_t)
    return (x_t - abar.sqrt() * x0) / (1.0 - abar).sqrt()


# ------------------------------------------------------------------------------------------------
#                                  Posterior q(x_s | x_t, x_0)
# ------------------------------------------------------------------------------------------------

def posterior_mean_variance(
    schedule: NoiseSchedule, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, t_prev: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (like x_t) and variance (B, 1, ..., 1) of q(x_s | x_t, x0) with s = t_prev (default t - 1; -1 = data).

    With abar_s, abar_t and the respaced beta_ts = 1 - abar_t / abar_s:
      mean = sqrt(abar_s) beta_ts / (1 - abar_t) x0 + sqrt(1 - beta_ts) (1 - abar_s) / (1 - abar_t) x_t,
      var  = beta_ts (1 - abar_s) / (1 - abar_t)."""
    if t_prev is None:
        t_prev = t - 1
    abar_t = _per_sample(schedule.alpha_bar(t), x_t)
    abar_s = _per_sample(schedule.alpha_bar(t_prev), x_t)
    beta_ts = 1.0 - abar_t / abar_s
    coef_x0 = abar_s.sqrt() * beta_ts / (1.0 - abar_t)
    coef_xt = (1.0 - beta_ts).sqrt() * (1.0 - abar_s) / (1.0 - abar_t)
    variance = beta_ts * (1.0 - abar_s) / (1.0 - abar_t)
    return coef_x0 * x0 + coef_xt * x_t, variance
