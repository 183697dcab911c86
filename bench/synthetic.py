"""Synthetic windows for the model benchmarks: timing needs plausible values of the right shapes, not a dataset."""

from __future__ import annotations

import torch

from dataset.windows import H_FUTURE, K_HIST


def synthetic_windows(template, batch: int, device: str | torch.device = "cpu",
                      seed: int = 0) -> dict[str, torch.Tensor]:
    """`batch` windows of the template drifting at a random velocity, its first vertex grasped, in the loader's
    layout (hist (B, K, N, 3), future (B, H, N, 3), actions (B, H, 3), grasp_mask, task, episode, start)."""
    gen = torch.Generator().manual_seed(seed)
    n = template.num_vertices
    rest = torch.as_tensor(template.rest_positions.copy())
    frames_count = K_HIST + H_FUTURE
    velocity = 0.004 * torch.randn(batch, 1, n, 3, generator=gen)
    frames = (rest + velocity * torch.arange(frames_count).view(1, -1, 1, 1)
              + 1e-4 * torch.randn(batch, frames_count, n, 3, generator=gen))          # (B, K+H, N, 3)
    grasp = torch.zeros(batch, n, dtype=torch.bool)
    grasp[:, 0] = True
    out = {"hist": frames[:, :K_HIST], "future": frames[:, K_HIST:],
           "actions": torch.diff(frames[:, K_HIST - 1:, 0], dim=1),                    # (B, H, 3)
           "grasp_mask": grasp, "task": torch.zeros(batch, dtype=torch.int64), "episode": torch.arange(batch),
           "start": torch.zeros(batch, dtype=torch.int64)}
    return {k: v.to(device) for k, v in out.items()}
