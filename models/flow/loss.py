"""Velocity-matching loss over free vertices, normalized per window by 3 H N_F (the paper's L_flow)."""

from __future__ import annotations

import torch


def masked_velocity_loss(velocity: torch.Tensor, target: torch.Tensor, free_mask: torch.Tensor) -> torch.Tensor:
    """velocity, target (B, H, N, 3), free_mask (B, N) -> scalar mean over windows of
    sum_{h, i free} ||v - u||^2 / (3 H N_F). Grasped vertices contribute nothing."""
    b, h, _, c = velocity.shape
    free = free_mask.to(velocity.dtype)                                            # (B, N)
    n_free = free.sum(dim=1)
    if bool((n_free == 0).any()):
        raise ValueError("a window has no free vertices; the flow loss is undefined")
    sq = (velocity.float() - target.float()).pow(2).sum(dim=(1, 3))                # (B, N)
    per_window = (sq * free).sum(dim=1) / (c * h * n_free)                         # (B,)
    return per_window.mean()
