"""Windows with a known, predictable prior residual, for the bench/ scripts' tests of residual learners."""

import torch

from bench.synthetic import synthetic_windows
from models.decoder import future_displacements


class OffsetPrior:
    """Windows whose prior lags the truth by a fixed 2 mm per step in x at the free vertices: a residual that is a
    constant, so a regressor must explain nearly all of it."""

    def __init__(self, template, count: int):
        self.batch = synthetic_windows(template, count, "cpu", 1)
        truth = future_displacements(self.batch["hist"], self.batch["future"])
        free = (~self.batch["grasp_mask"])[:, None, :, None].float()
        self.batch["prior_disp"] = truth - free * torch.tensor([2e-3, 0.0, 0.0])

    def __len__(self) -> int:
        return self.batch["hist"].shape[0]

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[indices] for k, v in self.batch.items()}
