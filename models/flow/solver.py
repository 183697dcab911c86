"""Fixed-grid ODE solvers (Heun = explicit trapezoid, and Euler) with optional projection, and a CUDA-graph
velocity wrapper."""

from __future__ import annotations

from collections.abc import Callable

import torch

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]   # (x (B, ...), tau (B,)) -> velocity (B, ...)


Project = Callable[[torch.Tensor], torch.Tensor]


def _uniform_grid(x0: torch.Tensor, steps: int, t0: float, t1: float, project: Project | None):
    """What both solvers start from: the projection (identity if None), the times (steps + 1,) on x0's device, dt."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    proj = project if project is not None else (lambda z: z)
    grid = torch.linspace(t0, t1, steps + 1, device=x0.device, dtype=x0.dtype)
    return proj, grid, (t1 - t0) / steps


def heun_integrate(velocity: VelocityFn, x0: torch.Tensor, steps: int, t0: float = 0.0, t1: float = 1.0,
                   project: Project | None = None) -> torch.Tensor:
    """Integrate dx/dtau = velocity(x, tau) from t0 to t1 on a uniform grid of `steps` Heun steps (NFE 2 * steps).

    k1 = v(x_n, t_n), x~ = x_n + dt k1, k2 = v(x~, t_{n+1}), x_{n+1} = x_n + dt (k1 + k2) / 2. `project`, when given,
    is applied to the state and to each velocity (e.g. zeroing grasped vertices), so a projected start stays in
    the subspace exactly. The loop has no host synchronization: times live on the device.
    """
    proj, grid, dt = _uniform_grid(x0, steps, t0, t1, project)
    b = x0.shape[0]
    x = proj(x0)
    for n in range(steps):
        k1 = proj(velocity(x, grid[n].expand(b)))
        x_pred = proj(x + dt * k1)
        k2 = proj(velocity(x_pred, grid[n + 1].expand(b)))
        x = proj(x + (0.5 * dt) * (k1 + k2))
    return x


def euler_integrate(velocity: VelocityFn, x0: torch.Tensor, steps: int, t0: float = 0.0, t1: float = 1.0,
                    project: Project | None = None) -> torch.Tensor:
    """Forward Euler on the same uniform grid as `heun_integrate`: x_{n+1} = x_n + dt v(x_n, t_n) (NFE = steps)."""
    proj, grid, dt = _uniform_grid(x0, steps, t0, t1, project)
    b = x0.shape[0]
    x = proj(x0)
    for n in range(steps):
        x = proj(x + dt * proj(velocity(x, grid[n].expand(b))))
    return x


SOLVERS: dict[str, Callable[..., torch.Tensor]] = {"heun": heun_integrate, "euler": euler_integrate}
EVALS_PER_STEP = {"heun": 2, "euler": 1}  # network evaluations (NFE) per solver step


def solver_steps(solver: str, nfe: int) -> int:
    """Steps of `solver` that spend exactly `nfe` network evaluations (ValueError if none does)."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown ODE solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    per_step = EVALS_PER_STEP[solver]
    if nfe < per_step or nfe % per_step:
        raise ValueError(f"{solver} spends {per_step} evaluations per step: NFE {nfe} is not a positive multiple")
    return nfe // per_step


class CUDAGraphVelocity:
    """Capture velocity(x, tau) for fixed shapes once in a CUDA graph and replay it (removes launch overhead).

    Everything velocity closes over (conditioning tensors, weights) must stay alive and unchanged while the graph
    is used; build one wrapper per sampling call. Returns a fresh tensor per call (Heun keeps k1 while computing k2).
    """

    def __init__(self, velocity: VelocityFn, x_example: torch.Tensor, tau_example: torch.Tensor, warmup: int = 2):
        if not x_example.is_cuda:
            raise ValueError("CUDA-graph sampling needs CUDA tensors")
        self.x = x_example.clone()
        self.tau = tau_example.clone()
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(warmup):                                                 # allocator + autotune warm-up
                velocity(self.x, self.tau)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = velocity(self.x, self.tau)

    def __call__(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        self.x.copy_(x)
        self.tau.copy_(tau)
        self.graph.replay()
        return self.out.clone()
