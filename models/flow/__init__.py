"""Flow matching pieces, kept apart: the probability path, the ODE solver, the masked velocity loss."""

from models.flow.loss import masked_velocity_loss
from models.flow.path import LinearPath, PathSample
from models.flow.solver import CUDAGraphVelocity, heun_integrate

__all__ = ["CUDAGraphVelocity", "LinearPath", "PathSample", "heun_integrate", "masked_velocity_loss"]
