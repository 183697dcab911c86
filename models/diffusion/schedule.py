"""Noise schedules: the betas of a discrete-time DDPM and the quantities derived from them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

SCHEDULES = ("scaled_linear", "linear", "cosine")


# ------------------------------------------------------------------------------------------------
#                                            Config
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class NoiseScheduleConfig:
    """DDPM training schedule. Defaults: UniClothDiff's 1,000 steps with scaled-linear betas
    (Stable Diffusion's beta_start / beta_end). `cosine` (Nichol & Dhariwal) ignores beta_start / beta_end."""

    num_train_steps: int = 1000
    schedule: str = "scaled_linear"
    beta_start: float = 0.00085
    beta_end: float = 0.012

    def validate(self) -> None:
        if self.num_train_steps < 1:
            raise ValueError(f"num_train_steps must be >= 1, got {self.num_train_steps}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown noise schedule {self.schedule!r}; choose one of {', '.join(SCHEDULES)}")
        if self.schedule != "cosine":
            if not (0.0 < self.beta_start < 1.0 and 0.0 < self.beta_end < 1.0):
                raise ValueError(f"betas must lie in (0, 1), got beta_start={self.beta_start}, beta_end={self.beta_end}")
            if self.beta_end < self.beta_start:
                raise ValueError(f"beta_end ({self.beta_end}) must be >= beta_start ({self.beta_start})")


# ------------------------------------------------------------------------------------------------
#                                            Betas
# ------------------------------------------------------------------------------------------------

def make_betas(config: NoiseScheduleConfig) -> torch.Tensor:
    """Betas (T,) in float64. scaled_linear: linspace(sqrt(b0), sqrt(b1), T)^2; linear: linspace(b0, b1, T);
    cosine: alpha-bar(s) = cos^2((s + 0.008) / 1.008 * pi / 2), betas clipped at 0.999."""
    config.validate()
    T = config.num_train_steps
    if config.schedule == "scaled_linear":
        return torch.linspace(math.sqrt(config.beta_start), math.sqrt(config.beta_end), T, dtype=torch.float64) ** 2
    if config.schedule == "linear":
        return torch.linspace(config.beta_start, config.beta_end, T, dtype=torch.float64)
    s = torch.arange(T + 1, dtype=torch.float64) / T
    alpha_bar = torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return (1.0 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=0.999)


# ------------------------------------------------------------------------------------------------
#                                          Schedule
# ------------------------------------------------------------------------------------------------

class NoiseSchedule(nn.Module):
    """Betas and cumulative alpha products as non-persistent float32 buffers (they follow `.to(device)`, and
    are rebuilt from the config rather than stored in checkpoints). Derived in float64, then cast."""

    def __init__(self, config: NoiseScheduleConfig = NoiseScheduleConfig()):
        super().__init__()
        self.config = config
        betas = make_betas(config)                                             # (T,) float64
        alpha_bar = torch.cumprod(1.0 - betas, dim=0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alphas_cumprod", alpha_bar.float(), persistent=False)

    @property
    def num_train_steps(self) -> int:
        return self.config.num_train_steps

    def alpha_bar(self, t: torch.Tensor) -> torch.Tensor:
        """alpha-bar at integer steps t (any shape, values in [-1, T-1]); t = -1 gives 1 (clean data).
        No range check here (it would sync the GPU every step): callers build t from `timestep_grid` or sample it."""
        t = torch.as_tensor(t, device=self.alphas_cumprod.device).long()
        padded = torch.cat([self.alphas_cumprod.new_ones(1), self.alphas_cumprod])  # index 0 <-> t = -1
        return padded[t + 1]
