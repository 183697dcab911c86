"""Predictors: one window batch -> future positions (B, H, N, 3), grasped vertices on the commanded trajectory.

`gnn` is the mesh prior alone (MeshPriorDiT at gamma = 0), `meshpriordit` composes prior and Residual DiT at any
(gamma, lambda) through models.decoder.compose, `ddpm` integrates the DiT-DDPM baseline's displacements, and `oracle`
returns ground truth (a check of the rollout and metrics: it must score exactly zero).

`hold` and `cv` are the floors a learned model must clear, with nothing learned: Hold-still keeps every free vertex
at its last observed position, Constant-velocity moves it on with its last observed velocity q_t - q_{t-1}; grasped
vertices follow the command in both, as in every predictor.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import nn

from dataset.windows import H_FUTURE, K_HIST
from models.decoder import commanded_positions, compose, integrate_displacements

MODEL_NAMES = ("gnn", "meshpriordit", "ddpm", "oracle", "hold", "cv")
BASELINE_MODELS = ("hold", "cv")  # need no checkpoint and no ground truth
# Checkpoint kinds (pipeline.training_stages) each predictor needs.
REQUIRED_CHECKPOINTS = {"gnn": ("prior",), "meshpriordit": ("prior", "residual"), "ddpm": ("ddpm",), "oracle": (),
                        "hold": (), "cv": ()}


# ------------------------------------------------------------------------------------------------
#                                      Predictors
# ------------------------------------------------------------------------------------------------

class OraclePredictor:
    """Looks the true future up in the episode tensors by (episode id, window start)."""

    def __init__(self, episodes: dict[str, torch.Tensor]):
        self.positions = episodes["positions"]                           # (E, T, N, 3)
        self.episode_ids = episodes["episode"]                           # (E,)

    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        match = batch["episode"][:, None] == self.episode_ids[None, :]  # (B, E)
        if not bool(match.any(dim=1).all()):
            raise ValueError("oracle was asked for an episode it does not hold")
        rows = match.float().argmax(dim=1)                               # (B,)
        frames = batch["start"][:, None] + K_HIST + torch.arange(H_FUTURE, device=rows.device)  # (B, H)
        return self.positions[rows[:, None], frames].float()             # (B, H, N, 3)


class KinematicPredictor:
    """Hold-still (`velocity_gain` 0) or Constant-velocity (1): q_{t+h} = q_t + gain * h * (q_t - q_{t-1}) at free
    vertices, the commanded trajectory at grasped ones."""

    def __init__(self, velocity_gain: float):
        self.velocity_gain = float(velocity_gain)

    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        hist, actions, grasp_mask = batch["hist"].float(), batch["actions"], batch["grasp_mask"]
        q_t = hist[:, -1]                                                # (B, N, 3)
        velocity = (q_t - hist[:, -2]) * self.velocity_gain             # (B, N, 3)
        steps = torch.arange(1, actions.shape[1] + 1, device=q_t.device, dtype=q_t.dtype)  # (H,)
        free_positions = q_t[:, None] + steps[None, :, None, None] * velocity[:, None]     # (B, H, N, 3)
        commanded = commanded_positions(q_t, actions.float(), grasp_mask)
        return torch.where(grasp_mask[:, None, :, None], commanded, free_positions)


class MeshPriorDiTPredictor:
    """Mesh-prior rollout -> Residual DiT sample -> topology-aware composition (gamma, lambda).

    With gamma = 0 the residual cannot change the prediction, so it is not sampled: that is GNN-Only.
    """

    def __init__(self, prior: nn.Module, residual_dit: nn.Module | None, graph, gamma: float, lam: float,
                 residual_steps: int = 50, solver: str = "heun", acceleration: str | None = None):
        if gamma != 0.0 and residual_dit is None:
            raise ValueError(f"meshpriordit at gamma={gamma} needs a trained Residual DiT")
        self.prior, self.residual_dit, self.graph = prior, residual_dit, graph
        self.gamma, self.lam, self.residual_steps = float(gamma), float(lam), int(residual_steps)
        self.solver, self.acceleration = solver, acceleration  # acceleration None: the DiT config's

    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        hist, actions, grasp_mask = batch["hist"], batch["actions"], batch["grasp_mask"]
        prior_disp = self.prior.rollout(hist, actions, grasp_mask)      # (B, H, N, 3)
        if self.gamma == 0.0:
            residual = torch.zeros_like(prior_disp)
        else:
            residual = self.residual_dit.sample(batch, prior_disp, steps=self.residual_steps, solver=self.solver,
                                                acceleration=self.acceleration)  # (B, H, N, 3)
        return compose(hist[:, -1], prior_disp, residual, actions, grasp_mask, self.gamma, self.lam, self.graph)


class DDPMPredictor:
    """DiT-DDPM baseline: sampled per-step displacements integrated from the last observed state."""

    def __init__(self, ddpm: nn.Module, steps: int = 100):
        self.ddpm, self.steps = ddpm, int(steps)

    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        q_t, actions, grasp_mask = batch["hist"][:, -1], batch["actions"], batch["grasp_mask"]
        disp = self.ddpm.sample(batch, steps=self.steps)                # (B, H, N, 3)
        positions = integrate_displacements(q_t, disp)                  # (B, H, N, 3)
        # The baseline already writes the commanded motion; pinning it here keeps the protocol exact.
        commanded = commanded_positions(q_t, actions, grasp_mask)
        return torch.where(grasp_mask[:, None, :, None], commanded, positions)


# ------------------------------------------------------------------------------------------------
#                                      Building by name
# ------------------------------------------------------------------------------------------------

class TrainedModels(Protocol):
    """Where the trained models come from (pipeline.context.ModelCache: a run directory's checkpoints)."""

    def get(self, kind: str) -> nn.Module: ...


def build_predictor(model: str, models: TrainedModels | None, graph, *, gamma: float | None = None,
                    lam: float | None = None, residual_steps: int = 50, ddpm_steps: int = 100,
                    episodes: dict[str, torch.Tensor] | None = None):
    """Predictor `model` (gnn | meshpriordit | ddpm | oracle | hold | cv); meshpriordit needs gamma and lam."""
    if model in BASELINE_MODELS:
        return KinematicPredictor(0.0 if model == "hold" else 1.0)
    if model == "oracle":
        if episodes is None:
            raise ValueError("the oracle needs the episode tensors")
        return OraclePredictor(episodes)
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODEL_NAMES)}")
    if models is None:
        raise ValueError(f"model {model!r} needs trained checkpoints")
    if model == "gnn":
        return MeshPriorDiTPredictor(models.get("prior"), None, graph, 0.0, 0.0)
    if model == "meshpriordit":
        if gamma is None or lam is None:
            raise ValueError("meshpriordit needs both gamma and lambda")
        # Loaded (and so checked) even at gamma = 0, where it is never sampled: a row labelled MeshPriorDiT must
        # stand for a real Residual DiT of this prior, not for whatever file sits at checkpoints/residual/.
        dit = models.get("residual")
        return MeshPriorDiTPredictor(models.get("prior"), dit, graph, gamma, lam, residual_steps)
    return DDPMPredictor(models.get("ddpm"), ddpm_steps)
