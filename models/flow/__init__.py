"""Flow matching pieces, kept apart: the probability path, the ODE solvers, the masked velocity loss."""

from models.flow.loss import masked_velocity_loss
from models.flow.path import LinearPath, PathSample
from models.flow.solver import (
    EVALS_PER_STEP,
    SOLVERS,
    CUDAGraphVelocity,
    euler_integrate,
    heun_integrate,
    solver_steps,
)

__all__ = ["CUDAGraphVelocity", "EVALS_PER_STEP", "LinearPath", "PathSample", "SOLVERS", "euler_integrate",
           "heun_integrate", "masked_velocity_loss", "solver_steps"]
