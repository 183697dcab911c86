"""Flow-matching pieces: linear path, masked loss, Heun solver (against torchdiffeq's heun2 and the exact solution)."""

import math

import pytest
import torch
from torchdiffeq import odeint

from models.flow import CUDAGraphVelocity, LinearPath, heun_integrate, masked_velocity_loss


def analytic_field(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Nonlinear, time-dependent field: dx/dtau = -x * tau + sin(3 tau) + 0.1 x^2."""
    t = tau.reshape(-1, *([1] * (x.ndim - 1)))
    return -x * t + torch.sin(3 * t) + 0.1 * x**2


def test_heun_matches_torchdiffeq_heun2():
    x0 = torch.randn(4, 5, 6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for steps in (1, 7, 50):
        ours = heun_integrate(analytic_field, x0, steps)
        grid = torch.linspace(0, 1, steps + 1, dtype=torch.float64)
        ref = odeint(lambda t, x: analytic_field(x, t.expand(x.shape[0])), x0, grid, method="heun2")[-1]
        assert torch.allclose(ours, ref, atol=1e-12, rtol=0), steps


def test_heun_is_second_order():
    x0 = torch.ones(1, 3, dtype=torch.float64)
    exact = x0 * math.exp(-1.0)                                                     # dx/dt = -x
    errors = [(heun_integrate(lambda x, t: -x, x0, n) - exact).abs().max().item() for n in (10, 20, 40)]
    assert 3.6 < errors[0] / errors[1] < 4.4 and 3.6 < errors[1] / errors[2] < 4.4


def test_heun_projection_keeps_masked_entries_exactly_zero():
    mask = torch.tensor([1.0, 0.0, 1.0, 0.0]).reshape(1, 4, 1)
    x0 = torch.randn(2, 4, 3)
    out = heun_integrate(lambda x, t: torch.ones_like(x) * 5 + x, x0, 5, project=lambda z: z * mask)
    assert torch.all(out[:, [1, 3]] == 0) and torch.all(out[:, [0, 2]] != 0)
    with pytest.raises(ValueError, match="steps"):
        heun_integrate(analytic_field, x0, 0)


def test_linear_path_endpoints_and_velocity():
    x1, eps = torch.randn(3, 5, 7, 3), torch.randn(3, 5, 7, 3)
    path = LinearPath()
    assert torch.equal(path.sample(x1, eps, torch.zeros(3)).x_tau, eps)
    assert torch.allclose(path.sample(x1, eps, torch.ones(3)).x_tau, x1)
    tau, h = torch.tensor([0.2, 0.5, 0.9]), 1e-3
    fd = (path.sample(x1, eps, tau + h).x_tau - path.sample(x1, eps, tau - h).x_tau) / (2 * h)
    assert torch.allclose(fd, path.sample(x1, eps, tau).dx_tau, atol=1e-3)
    with pytest.raises(ValueError, match="tau"):
        path.sample(x1, eps, torch.zeros(2))


def test_masked_velocity_loss_normalization_and_mask():
    g = torch.Generator().manual_seed(0)
    v, u = torch.randn(2, 5, 6, 3, generator=g), torch.randn(2, 5, 6, 3, generator=g)
    free = torch.tensor([[1, 1, 0, 1, 0, 1], [0, 1, 1, 1, 1, 1]], dtype=torch.bool)
    expected = torch.stack([((v[b] - u[b]) ** 2)[:, free[b]].sum() / (3 * 5 * free[b].sum()) for b in range(2)]).mean()
    loss = masked_velocity_loss(v, u, free)
    assert torch.allclose(loss, expected)
    v2 = v.clone()
    v2[0, :, 2] += 100.0                                                           # grasped vertex: ignored
    assert torch.allclose(masked_velocity_loss(v2, u, free), loss)
    with pytest.raises(ValueError, match="no free vertices"):
        masked_velocity_loss(v, u, torch.zeros(2, 6, dtype=torch.bool))


def test_cuda_graph_velocity_refuses_cpu_tensors():
    with pytest.raises(ValueError, match="CUDA"):
        CUDAGraphVelocity(analytic_field, torch.zeros(2, 3), torch.zeros(2))


def test_euler_is_first_order_and_projected():
    """Euler on dx/dt = -x: x1 = (1 - 1/n)^n x0 exactly, error ~1/n (Heun's ~1/n^2 on the same grid)."""
    from models.flow import euler_integrate, solver_steps

    x0 = torch.randn(4, 3, dtype=torch.float64)
    for n in (1, 4, 10):
        torch.testing.assert_close(euler_integrate(lambda x, t: -x, x0, n), (1 - 1 / n) ** n * x0)
    exact = x0 * math.exp(-1.0)
    euler = [(euler_integrate(lambda x, t: -x, x0, n) - exact).abs().max().item() for n in (10, 20, 40)]
    assert 1.8 < euler[0] / euler[1] < 2.2 and 1.8 < euler[1] / euler[2] < 2.2
    heun = (heun_integrate(lambda x, t: -x, x0, 10) - exact).abs().max().item()
    assert heun < euler[0] / 10
    mask = torch.tensor([1.0, 0.0, 1.0])
    assert (euler_integrate(lambda x, t: torch.ones_like(x) + x, x0, 5, project=lambda z: z * mask)[:, 1] == 0).all()
    assert solver_steps("heun", 100) == 50 and solver_steps("euler", 100) == 100
    with pytest.raises(ValueError, match="not a positive multiple"):
        solver_steps("heun", 3)
    with pytest.raises(ValueError, match="unknown ODE solver"):
        solver_steps("rk4", 4)
