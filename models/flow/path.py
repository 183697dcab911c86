"""Linear (conditional optimal-transport) probability path: noise at tau = 0, data at tau = 1."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class PathSample:
    """A point on the path: x_tau (B, ...), its target velocity dx_tau (B, ...), and tau (B,)."""

    x_tau: torch.Tensor
    dx_tau: torch.Tensor
    tau: torch.Tensor


class LinearPath:
    """X_tau = (1 - tau) eps + tau x1, target velocity x1 - eps (rectified flow / flow_matching's CondOT path)."""

    def sample(self, x1: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> PathSample:
        if x1.shape != eps.shape or tau.shape != x1.shape[:1]:
            raise ValueError(f"path expects x1 and eps of one shape and tau (B,), got {tuple(x1.shape)}, "
                             f"{tuple(eps.shape)}, {tuple(tau.shape)}")
        t = tau.reshape(-1, *([1] * (x1.ndim - 1))).to(x1.dtype)
        return PathSample(x_tau=(1 - t) * eps + t * x1, dx_tau=x1 - eps, tau=tau)
