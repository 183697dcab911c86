"""DiT-DDPM: the paper's generative baseline, a reproduction of UniClothDiff's action-conditioned dynamics model.

It generates the H future per-frame displacements dQ (B, H, N, 3) of a window directly, with no mesh prior, on the
same patch-token backbone as the Residual DiT (`models/dit`). Choices, each after UniClothDiff unless stated:

- Target: dQ[h] = future[h] - future[h-1] (future[-1] = hist[-1]) divided by disp_scale = 0.05 m and clipped to
  [-1, 1]; positions are rebuilt by a cumulative sum from the last history frame (the predictor does it). Our
  cloth moves a centimetre or so per frame, so these targets have an rms of ~0.2, not the unit variance a 1,000-step
  schedule is made for; targets scaled to unit variance gave no clear gain (results/cpu/RUN.md,
  docs/model-options.md).
- DDPM, 1,000 training steps, scaled-linear betas, epsilon prediction, loss over every vertex. `prediction =
  "sample"` (not UniClothDiff's) makes the network predict the clean targets x0 under their own MSE instead: the
  epsilon loss weights an x0 error at step t by SNR(t) (~0.005 at the noisiest step), so an epsilon model learns
  to denoise what x_t already shows and hardly learns the conditional mean that sampling starts from (measured
  here: from pure noise its x0 is worse than zero motion, from t = 500 it is 3x better). UniClothDiff feeds
  the grasp mask as an input channel (our reference facts mention no masking of noise or loss), so we leave both
  unmasked and enforce the grasp constraint afterwards: `sample` writes the commanded actions into the grasped rows, so the final composition puts
  grasped vertices exactly on the commanded trajectory like every other model.
- Inputs per frame and vertex (7 channels, built in `window_frames`): history frames carry their position relative
  to the horizontal centroid of q_t (height kept absolute: the ground y = 0 breaks vertical translation invariance)
  divided by position_scale, and their displacement from the previous frame divided by disp_scale (the target's
  units); future frames carry the noisy normalized displacement x_t in that same displacement channel; every frame
  carries the grasp mask. So K + H = 8 frames enter the backbone.
- Actions a_{t+1..t+H} / action_scale (0.02 m) become H action tokens attended jointly with the patch tokens (the
  backbone's conditioning-token path; UniClothDiff uses cross-attention to them, joint attention subsumes it).
- Diffusion step: the backbone's adaLN-Zero time embedding of the integer step t (time_scale 1, as in DiT).
- Tokens: UniClothDiff's ~100 farthest-point patches, one token per patch and frame (`patching="fps",
  num_patches=100, frames_per_token=1` in the sizes below): 8 x 100 space-time tokens + 5 action tokens under joint
  attention, which covers UniClothDiff's alternating spatial / temporal attention.
- Sampling: 100-step DDIM with eta = 0 on a trailing timestep grid by default, i.e. NFE 100 = the cost of
  MeshPriorDiT's Heun-50. DDIM rather than strided DDPM because at 100 of 1,000 steps the deterministic sampler is
  the standard accurate choice (Song et al. 2021; ancestral sampling needs many more steps to match it), and it
  makes a rollout reproducible from its starting noise. `sampler="ddpm"` (strided ancestral) and eta > 0 remain
  available for comparison; `steps` is an argument of `sample`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from dataset.windows import H_FUTURE, K_HIST
from models.decoder import action_displacements, future_displacements
from models.diffusion import (
    SAMPLERS,
    SPACINGS,
    NoiseSchedule,
    NoiseScheduleConfig,
    epsilon_loss,
    predict_eps,
    sample,
    sample_loss,
)
from models.dit import DIT_SIZES, DiTConfig, build_patch_dit, initialize_weights, sinusoidal_features
from models.graph import MeshGraph

FRAME_CHANNELS = 7          # position (3), per-frame displacement (3), grasp mask (1)
BATCH_KEYS = ("hist", "actions", "grasp_mask")
PREDICTIONS = ("epsilon", "sample")


# ------------------------------------------------------------------------------------------------
#                                            Config
# ------------------------------------------------------------------------------------------------

def _uniclothdiff_backbone(size: str) -> DiTConfig:
    """The dit engineer's size with UniClothDiff's tokens: ~100 farthest-point patches, one token per patch and frame.

    Per-frame tokens matter for a noise-predicting network: every token must pass its patch's full-dimensional noise
    through the model width. A token folding all H frames of a 25-vertex patch carries 375 noise values, more than
    DiT-S's 192 and about B's 384; one frame per token carries 75. Measured on the test windows (8 x 8 grid, 4-vertex
    patches, 400 AdamW steps): width 32 -> eps loss 0.50 with all-frame tokens (60 values) vs 0.016 per frame (12);
    width 64 -> 0.030 vs 0.013. XS (tests) uses 16 patches of its 8 x 8 grid for the same reason.
    """
    base = DIT_SIZES[size]
    return replace(base, patching="fps", num_patches=16 if size == "XS" else 100, frames_per_token=1)


@dataclass(frozen=True)
class DDPMConfig:
    """DiT-DDPM hyper-parameters; defaults are the paper-like "B" size and UniClothDiff's diffusion settings."""

    backbone: DiTConfig = field(default_factory=lambda: _uniclothdiff_backbone("B"))
    schedule: NoiseScheduleConfig = field(default_factory=NoiseScheduleConfig)
    disp_scale: float = 0.05        # metres per frame -> [-1, 1] (targets are clipped)
    action_scale: float = 0.02      # metres per frame, actions are divided by it (not clipped)
    position_scale: float = 0.1     # metres, history positions relative to q_t's horizontal centroid
    sampler: str = "ddim"           # "ddim" | "ddpm" (strided ancestral)
    eta: float = 0.0                # DDIM stochasticity (0 = deterministic)
    spacing: str = "trailing"       # timestep grid, see models.diffusion.timestep_grid
    sample_steps: int = 100         # default NFE of `sample`
    clip_x0: bool = True            # clip predicted clean targets to the data range (+-disp_scale in metres)
    prediction: str = "epsilon"     # what the network outputs: the noise (UniClothDiff) or the clean targets x0
    bf16_sampling: bool = True      # bf16 autocast of the network while sampling (CUDA only)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.backbone.validate()
        self.schedule.validate()
        for name in ("disp_scale", "action_scale", "position_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ddpm {name} must be > 0, got {getattr(self, name)}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown ddpm sampler {self.sampler!r}; choose one of {', '.join(SAMPLERS)}")
        if self.spacing not in SPACINGS:
            raise ValueError(f"unknown ddpm timestep spacing {self.spacing!r}; choose one of {', '.join(SPACINGS)}")
        if self.eta < 0:
            raise ValueError(f"ddpm eta must be >= 0, got {self.eta}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"unknown ddpm prediction {self.prediction!r}; choose one of {', '.join(PREDICTIONS)}")
        check_sample_steps(self.sample_steps, self.schedule.num_train_steps)


def check_sample_steps(steps: int, num_train_steps: int) -> None:
    if not 1 <= steps <= num_train_steps:
        raise ValueError(f"ddpm sampling steps must be in [1, {num_train_steps}] (the training steps), got {steps}")


# Sizes match models.dit.DIT_SIZES: XS for smoke runs and tests, B paper-like (the Residual DiT's default size).
DDPM_SIZES: dict[str, DDPMConfig] = {name: DDPMConfig(backbone=_uniclothdiff_backbone(name)) for name in DIT_SIZES}


# ------------------------------------------------------------------------------------------------
#                                    Targets and input features
# ------------------------------------------------------------------------------------------------

def window_frames(hist: torch.Tensor, x_t: torch.Tensor, grasp_mask: torch.Tensor,
                  config: DDPMConfig) -> torch.Tensor:
    """Backbone input (B, K + H, N, 7) from history (B, K, N, 3), noisy targets (B, H, N, 3), mask (B, N)."""
    b, k, n, _ = hist.shape
    h = x_t.shape[1]
    q_t = hist[:, -1]                                                               # (B, N, 3)
    centroid = q_t.mean(dim=1, keepdim=True)                                        # (B, 1, 3)
    origin = torch.cat([centroid[..., :1], torch.zeros_like(centroid[..., 1:2]), centroid[..., 2:]], dim=-1)
    position = (hist - origin[:, None]) / config.position_scale                     # (B, K, N, 3)
    velocity = torch.diff(hist, dim=1, prepend=hist[:, :1]) / config.disp_scale     # (B, K, N, 3), frame 0 zero
    history = torch.cat([position, velocity], dim=-1)                               # (B, K, N, 6)
    future = torch.cat([torch.zeros_like(x_t), x_t.to(hist.dtype)], dim=-1)         # (B, H, N, 6)
    mask = grasp_mask[:, None, :, None].to(hist.dtype).expand(b, k + h, n, 1)       # (B, K+H, N, 1)
    return torch.cat([torch.cat([history, future], dim=1), mask], dim=-1)           # (B, K+H, N, 7)


# ------------------------------------------------------------------------------------------------
#                                          Action tokens
# ------------------------------------------------------------------------------------------------

class ActionTokens(nn.Module):
    """Planned actions (B, H, 3) -> H tokens (B, H, D): an MLP of the scaled action plus a fixed step embedding."""

    def __init__(self, hidden_dim: int, horizon: int, action_scale: float):
        super().__init__()
        self.action_scale = action_scale
        self.mlp = nn.Sequential(nn.Linear(3, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
        steps = sinusoidal_features(torch.arange(horizon, dtype=torch.float32), hidden_dim)   # (H, D)
        self.register_buffer("step_embed", steps, persistent=False)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        if actions.shape[1] != self.step_embed.shape[0]:
            raise ValueError(f"expected {self.step_embed.shape[0]} planned actions, got {actions.shape[1]}")
        return self.mlp(actions / self.action_scale) + self.step_embed               # (B, H, D)


# ------------------------------------------------------------------------------------------------
#                                            Model
# ------------------------------------------------------------------------------------------------

class DiTDDPM(nn.Module):
    """Epsilon-prediction DDPM over normalized future displacements, on the shared patch-token DiT."""

    def __init__(self, config: DDPMConfig, graph: MeshGraph, history: int = K_HIST, horizon: int = H_FUTURE):
        super().__init__()
        config.validate()
        if history < 2 or horizon < 1:
            raise ValueError(f"DiT-DDPM needs history >= 2 and horizon >= 1, got {history} and {horizon}")
        self.config = config
        self.history, self.horizon = history, horizon
        self.num_vertices = graph.num_vertices
        self._template_hash = graph.template_hash
        self.schedule = NoiseSchedule(config.schedule)
        self.net = build_patch_dit(config.backbone, graph.uv.cpu(), in_channels=FRAME_CHANNELS, out_channels=3,
                                   num_frames=history + horizon, out_frames=horizon, time_scale=1.0)
        self.action_tokens = ActionTokens(config.backbone.hidden_dim, horizon, config.action_scale)
        # metres per unit of the normalized target, per coordinate: disp_scale (a constant, not saved)
        self.register_buffer("target_std", torch.full((3,), config.disp_scale), persistent=False)
        initialize_weights(self)          # the one DiT init, over the backbone and our action embedder

    @property
    def template_hash(self) -> str:
        return self._template_hash

    def normalizer_state(self) -> dict:
        """The input and target scales, for the checkpoint's record."""
        return {"disp_scale": self.config.disp_scale, "action_scale": self.config.action_scale,
                "position_scale": self.config.position_scale, "target_std": [float(v) for v in self.target_std]}

    def target_clip(self) -> torch.Tensor:
        """The clip of normalized targets (3,): disp_scale in metres, i.e. 1."""
        return self.config.disp_scale / self.target_std.float()

    # --------------------------------------------------------------------------------------------
    #                                  Network
    # --------------------------------------------------------------------------------------------

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, hist: torch.Tensor, actions: torch.Tensor,
                grasp_mask: torch.Tensor) -> torch.Tensor:
        """The network's output (B, H, N, 3) for noisy normalized displacements x_t (B, H, N, 3) at steps t (B,):
        the predicted noise, or with prediction "sample" the predicted clean targets."""
        frames = window_frames(hist.float(), x_t, grasp_mask, self.config)         # (B, K+H, N, 7)
        return self.net(frames, self.action_tokens(actions.float()), t)             # (B, H, N, 3)

    def predicted_noise(self, x_t: torch.Tensor, t: torch.Tensor, hist: torch.Tensor, actions: torch.Tensor,
                        grasp_mask: torch.Tensor) -> torch.Tensor:
        """The noise (B, H, N, 3) the samplers step with, whatever the network predicts."""
        out = self(x_t, t, hist, actions, grasp_mask)
        if self.config.prediction == "sample":
            return predict_eps(self.schedule, x_t.float(), t, out.float())
        return out

    def normalize_targets(self, disp: torch.Tensor) -> torch.Tensor:
        clip = self.target_clip()
        return (disp / self.target_std.float()).clamp(-clip, clip)

    # --------------------------------------------------------------------------------------------
    #                                  Training
    # --------------------------------------------------------------------------------------------

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Epsilon MSE (prediction "sample": clean-target MSE) over all vertices, frames and coordinates, t ~
        U{0..999} per window; metrics are detached 0-d tensors (no host sync inside a training step)."""
        hist, actions, grasp_mask = self._unpack(batch)
        if "future" not in batch:
            raise ValueError("DiT-DDPM loss needs batch['future']")
        disp = future_displacements(hist.float(), batch["future"].float())         # (B, H, N, 3)
        x0 = self.normalize_targets(disp)

        def net_model(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self(x_t, t, hist, actions, grasp_mask)

        objective = sample_loss if self.config.prediction == "sample" else epsilon_loss
        loss, _ = objective(net_model, self.schedule, x0)
        with torch.no_grad():
            clipped = (disp.abs() > self.config.disp_scale).float().mean()          # how often the 0.05 m clip bites
        return loss, {"loss": loss.detach(), "target_clip_frac": clipped}

    # --------------------------------------------------------------------------------------------
    #                                  Sampling
    # --------------------------------------------------------------------------------------------

    @torch.no_grad()
    def sample(self, batch: dict[str, torch.Tensor], steps: int | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Physical per-frame displacements (B, H, N, 3) in `steps` network evaluations (default sample_steps);
        grasped rows hold the commanded actions exactly."""
        hist, actions, grasp_mask = self._unpack(batch)
        steps = self.config.sample_steps if steps is None else int(steps)
        check_sample_steps(steps, self.schedule.num_train_steps)
        b = hist.shape[0]
        shape = (b, self.horizon, self.num_vertices, 3)
        noise = torch.randn(shape, generator=generator, device=hist.device)
        use_bf16 = self.config.bf16_sampling and hist.device.type == "cuda"
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if use_bf16 else contextlib.nullcontext()

        def eps_model(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            with autocast:
                return self.predicted_noise(x_t, t, hist, actions, grasp_mask)

        x0 = sample(eps_model, self.schedule, noise, steps=steps, sampler=self.config.sampler, eta=self.config.eta,
                    spacing=self.config.spacing, clip_x0=self.config.clip_x0, generator=generator,
                    clip_range=self.target_clip())
        disp = x0 * self.target_std.float()                                          # (B, H, N, 3) metres
        return action_displacements(actions, grasp_mask, disp)                      # grasped rows = commanded

    def _unpack(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        for key in BATCH_KEYS:
            if key not in batch:
                raise ValueError(f"DiT-DDPM needs batch[{key!r}]")
        hist, actions, grasp_mask = batch["hist"], batch["actions"], batch["grasp_mask"]
        b = hist.shape[0]
        expected = {"hist": (b, self.history, self.num_vertices, 3), "actions": (b, self.horizon, 3),
                    "grasp_mask": (b, self.num_vertices)}
        for key, value in (("hist", hist), ("actions", actions), ("grasp_mask", grasp_mask)):
            if tuple(value.shape) != expected[key]:
                raise ValueError(f"DiT-DDPM batch[{key!r}] must be {expected[key]}, got {tuple(value.shape)}")
        if grasp_mask.dtype != torch.bool:
            raise ValueError(f"DiT-DDPM grasp_mask must be bool, got {grasp_mask.dtype}")
        return hist, actions, grasp_mask
