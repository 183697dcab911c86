"""Discrete-time Gaussian diffusion (DDPM / DDIM), generic over an epsilon-model callable.

Kept apart like flow_matching's path / solver / loss:

- `schedule.py`  the noise schedule: `NoiseScheduleConfig` (T, betas) and `NoiseSchedule` (betas, alpha-bars).
- `path.py`      the forward (noising) process and its posterior: `q_sample`, `predict_x0`, `predict_eps`,
                 `posterior_mean_variance` (also between strided timesteps).
- `solver.py`    samplers: `timestep_grid`, `ddpm_step`, `ddim_step`, `sample` (the loop).
- `loss.py`      `epsilon_loss`: the simple DDPM objective ||eps - eps_theta(x_t, t)||^2; `sample_loss`:
                 ||x0 - x0_theta(x_t, t)||^2 for an x0-predicting network.

An epsilon model is any callable `eps_model(x_t, t) -> eps` with `x_t` of shape (B, ...) and `t` a LongTensor (B,)
of training-step indices in [0, T-1]; conditioning is closed over by the caller (see `models/ddpm.py`).
Timestep convention: t = 0 is the least noisy training step; `t_prev = -1` denotes clean data (alpha-bar = 1).
"""

from models.diffusion.loss import epsilon_loss, sample_loss
from models.diffusion.path import posterior_mean_variance, predict_eps, predict_x0, q_sample
from models.diffusion.schedule import SCHEDULES, NoiseSchedule, NoiseScheduleConfig, make_betas
from models.diffusion.solver import (
    SAMPLERS,
    SPACINGS,
    EpsilonModel,
    ddim_step,
    ddpm_step,
    sample,
    timestep_grid,
)

__all__ = [
    "SAMPLERS",
    "SCHEDULES",
    "SPACINGS",
    "EpsilonModel",
    "NoiseSchedule",
    "NoiseScheduleConfig",
    "ddim_step",
    "ddpm_step",
    "epsilon_loss",
    "make_betas",
    "posterior_mean_variance",
    "predict_eps",
    "predict_x0",
    "q_sample",
    "sample",
    "sample_loss",
    "timestep_grid",
]
