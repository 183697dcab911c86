"""Velocity-matching loss over free vertices, normalized per window by 3 H N_F (the paper's L_flow)."""

from __future__ import annotations

import torch


def masked_velocity_loss(velocity: torch.Tensor, target: torch.Tensor, free_mask: torch.Tensor) -> torch.Tensor:
    """velocity, target (B, H, N, 3), free_mask (B, N) -> scalar mean over windows of
    sum_{h, i free} ||v - u||^2 / (3 H N_F). Grasped vertices contribute nothing."""
    b, h, _, c = velocity.shape
    free = free_mask.to(velocity.dtype)                                            # (B, N)
    n_free = free.sum(dim=1)
    message = "a window has no free vertices; the flow loss is undefined"
    if n_free.is_cuda:
        # Checked on the device: reading the flag on the host would stall every training step until its forward
        # pass is done (the backward pass then starts from an idle GPU).
        torch._assert_async((n_free > 0).all(), message)
    elif bool((n_free == 0).any()):
        raise ValueError(message)
    sq = (velocity.float() - target.float()).pow(2).sum(dim=(1, 3))                # (B, N)
    per_window = (sq * free).sum(dim=1) / (c * h * n_free)                         # (B,)
    return per_window.mean()
