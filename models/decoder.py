"""Topology-aware residual decoding and hierarchical composition (paper, same-named section).

    dq_raw[h] = F * (p^G[h] + gamma r[h]) + M * a[h]          raw displacements
    q_raw[h]  = q_t + sum_{j <= h} dq_raw[j]                   raw positions
    e_raw[h]  = q_raw[h] - q^G[h]                              position residual w.r.t. the prior trajectory
    e_topo[h] = F * ((1 - lam) e_raw[h] + lam D^-1 W e_raw[h]) one row-normalized Jacobi update
    q[h]      = F * (q^G[h] + e_topo[h]) + M * (q_t + sum_{j <= h} a[j])

Trajectories are accumulated one step after another (q[h] = q[h-1] + dq[h]), the same float32 operations the
simulator uses for grasped vertices, so commanded positions match the data bit for bit. The prior trajectory q^G
holds grasped vertices on the command (as the prior's own rollout does), so e_raw is exactly zero there and
gamma = 0 reproduces the prior exactly.
"""

from __future__ import annotations

import math

import torch

from models.graph import MeshGraph

__all__ = ["commanded_positions", "compose", "future_displacements", "integrate_displacements", "prior_positions",
           "topology_smooth"]


# ------------------------------------------------------------------------------------------------
#                                      Trajectories from displacements
# ------------------------------------------------------------------------------------------------

def future_displacements(hist: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """A window's per-step displacements dQ*[h] = future[h] - future[h-1], future[-1] = hist[-1]: (B, H, N, 3) from
    hist (B, K, N, 3) and future (B, H, N, 3); the inverse of `integrate_displacements` from q_t = hist[:, -1]."""
    return torch.diff(future, dim=1, prepend=hist[:, -1:])


def integrate_displacements(q_t: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Positions (B, H, N, 3) with q[h] = q[h-1] + disp[h], q[-1] = q_t (B, N, 3); sequential, no parallel scan."""
    if disp.dim() != 4 or q_t.dim() != 3 or disp.shape[0] != q_t.shape[0] or disp.shape[2:] != q_t.shape[1:]:
        raise ValueError(f"integrate_displacements needs q_t (B, N, 3) and disp (B, H, N, 3), got "
                         f"{tuple(q_t.shape)} and {tuple(disp.shape)}")
    positions = []
    q = q_t
    for h in range(disp.shape[1]):
        q = q + disp[:, h]
        positions.append(q)
    return torch.stack(positions, dim=1)  # (B, H, N, 3)


def action_displacements(actions: torch.Tensor, grasp_mask: torch.Tensor, free_disp: torch.Tensor) -> torch.Tensor:
    """Per-step displacements (B, H, N, 3): the commanded action at grasped vertices, free_disp elsewhere."""
    grasped = grasp_mask[:, None, :, None]  # (B, 1, N, 1)
    return torch.where(grasped, actions[:, :, None, :].to(free_disp.dtype), free_disp)


def commanded_positions(q_t: torch.Tensor, actions: torch.Tensor, grasp_mask: torch.Tensor) -> torch.Tensor:
    """Q^cmd (B, H, N, 3): grasped vertices at q_t + sum_{j <= h} a[j], free vertices held at q_t."""
    _check_window(q_t, actions, grasp_mask)
    zeros = torch.zeros(q_t.shape[0], actions.shape[1], *q_t.shape[1:], dtype=q_t.dtype, device=q_t.device)
    return integrate_displacements(q_t, action_displacements(actions, grasp_mask, zeros))


def prior_positions(q_t: torch.Tensor, prior_disp: torch.Tensor, actions: torch.Tensor,
                    grasp_mask: torch.Tensor) -> torch.Tensor:
    """q^G (B, H, N, 3): the accumulated mesh-prior trajectory, grasped vertices on the commanded trajectory."""
    _check_window(q_t, actions, grasp_mask, prior_disp=prior_disp)
    return integrate_displacements(q_t, action_displacements(actions, grasp_mask, prior_disp.to(q_t.dtype)))


# ------------------------------------------------------------------------------------------------
#                                      Topology-aware decoding
# ------------------------------------------------------------------------------------------------

def topology_smooth(e_raw: torch.Tensor, grasp_mask: torch.Tensor, lam: float, graph: MeshGraph) -> torch.Tensor:
    """e_topo = F * ((1 - lam) e + lam D^-1 W e) for e (B, H, N, 3); one Jacobi update over the material mesh."""
    free = (~grasp_mask)[:, None, :, None]  # (B, 1, N, 1)
    smoothed = (1.0 - lam) * e_raw + lam * graph.neighbor_mean(e_raw)
    return torch.where(free, smoothed, torch.zeros_like(smoothed))


def position_residual(q_t: torch.Tensor, prior_disp: torch.Tensor, residual: torch.Tensor, actions: torch.Tensor,
                      grasp_mask: torch.Tensor, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(q_prior, e_raw), each (B, H, N, 3): the prior trajectory and the raw position residual relative to it after
    scaling the displacement residual by gamma and accumulating (zero at grasped vertices)."""
    q_prior = prior_positions(q_t, prior_disp, actions, grasp_mask)  # (B, H, N, 3)
    dq_raw = action_displacements(actions, grasp_mask, prior_disp + gamma * residual)  # (B, H, N, 3)
    return q_prior, integrate_displacements(q_t, dq_raw) - q_prior


def neighbor_variation(e: torch.Tensor, grasp_mask: torch.Tensor, graph: MeshGraph) -> torch.Tensor:
    """Mean over free vertices of |e_i - mean of e over i's material neighbours|: e (B, ..., N, 3) -> (B,)."""
    dev = (e - graph.neighbor_mean(e)).norm(dim=-1)  # (B, ..., N)
    free = (~grasp_mask).to(dev.dtype).view(grasp_mask.shape[0], *([1] * (dev.dim() - 2)), -1)
    return (dev * free).flatten(1).sum(1) / free.expand_as(dev).flatten(1).sum(1).clamp_min(1)


def compose(q_t: torch.Tensor, prior_disp: torch.Tensor, residual: torch.Tensor, actions: torch.Tensor,
            grasp_mask: torch.Tensor, gamma: float, lam: float, graph: MeshGraph) -> torch.Tensor:
    """Final positions (B, H, N, 3) from the prior displacements P^G and the physical residual R^phy."""
    _check_window(q_t, actions, grasp_mask, prior_disp=prior_disp, residual=residual)
    if not math.isfinite(gamma) or gamma < 0:
        raise ValueError(f"gamma must be a finite number >= 0, got {gamma}")
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lambda must be in [0, 1], got {lam}")
    if q_t.shape[1] != graph.num_vertices:
        raise ValueError(f"window has {q_t.shape[1]} vertices, the mesh graph {graph.num_vertices}")
    prior_disp, residual = prior_disp.to(q_t.dtype), residual.to(q_t.dtype)

    q_prior, e_raw = position_residual(q_t, prior_disp, residual, actions, grasp_mask, gamma)  # (B, H, N, 3) x 2
    e_topo = topology_smooth(e_raw, grasp_mask, lam, graph)  # (B, H, N, 3)
    q_cmd = commanded_positions(q_t, actions, grasp_mask)  # (B, H, N, 3)
    return torch.where(grasp_mask[:, None, :, None], q_cmd, q_prior + e_topo)


def _check_window(q_t: torch.Tensor, actions: torch.Tensor, grasp_mask: torch.Tensor,
                  **per_step: torch.Tensor) -> None:
    if q_t.dim() != 3 or q_t.shape[-1] != 3:
        raise ValueError(f"q_t must be (B, N, 3), got {tuple(q_t.shape)}")
    b, n, _ = q_t.shape
    if actions.dim() != 3 or actions.shape[0] != b or actions.shape[-1] != 3:
        raise ValueError(f"actions must be ({b}, H, 3), got {tuple(actions.shape)}")
    if grasp_mask.shape != (b, n) or grasp_mask.dtype != torch.bool:
        raise ValueError(f"grasp_mask must be bool ({b}, {n}), got {grasp_mask.dtype} {tuple(grasp_mask.shape)}")
    expected = (b, actions.shape[1], n, 3)
    for name, value in per_step.items():
        if tuple(value.shape) != expected:
            raise ValueError(f"{name} must be {expected}, got {tuple(value.shape)}")
