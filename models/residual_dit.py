"""Residual DiT: conditional flow matching of the residual between true future displacements and the mesh prior.

Paper, "Residual DiT" and "Conditional Residual Flow Matching":
    R* = dQ* - P^G,  R_bar = F_H * clip(R* / S, -1, 1),  eps = F_H * eps0,
    X_tau = (1 - tau) eps + tau R_bar,  u* = R_bar - eps,  v_hat = F_H * v_phi(X_tau, tau | Q^-, A, P^G, M),
    L = E ||v_hat - u*||^2 / (3 H N_F);  sampling: Heun from X_0 = eps to X_1, R_phy = S * X_1.

Inputs to the backbone (all normalized by fixed scales from the config, translation-invariant):
    history frames  (B, K, N, 7): [position - centroid(q_t)] / position_scale, [q_k - q_{k-1}] / displacement_scale
                                  (0 for the first frame), grasp mask;
    residual frames (B, H, N, 7): noisy residual X_tau, 3 zero channels (same width as history frames), grasp mask;
    action tokens   (B, H, D):    a_{t+h} / action_scale through a linear map + fixed sin-cos step embedding;
    prior tokens    (B, P, D):    per patch, over the H steps: prior increment and cumulative prior displacement
                                  (/ displacement_scale) and the grasp indicator, through a patch embedding.
Prior-token layout (config `prior_tokens`): "joint" (default, the paper's wording) attends the P prior tokens jointly
with the patch and action tokens; "summed" adds each patch's prior token to that patch's frame token(s) instead,
so the transformer runs on P + H tokens rather than 2P + H (about half the FLOPs per evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from models.decoder import future_displacements
from models.dit import DIT_SIZES, DiTConfig, PatchDiT, PatchEmbed, build_patch_layout, initialize_weights
from models.dit.embed import sinusoidal_features
from models.flow import SOLVERS, CUDAGraphVelocity, LinearPath, masked_velocity_loss
from models.graph import MeshGraph

SAMPLER_ACCELERATIONS = ("none", "cuda_graph", "compile")
PRIOR_TOKEN_LAYOUTS = ("joint", "summed")
PREDICTIONS = ("velocity", "sample")  # what the backbone's output is (see ResidualDiTConfig)
FLOW_LOSSES = ("velocity", "endpoint")  # what the training loss compares (see ResidualDiTConfig)
TAU_SAMPLINGS = ("uniform", "logit_normal")  # how training draws the flow time (see ResidualDiTConfig)
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")  # torch.compile's
FRAME_CHANNELS = 7       # 3 + 3 + grasp mask, for history and residual frames alike
PRIOR_CHANNELS = 7       # increment (3) + cumulative (3) + grasp indicator


# --------------------------------------------------------------------------------------------------------------------
#                                                     Config
# --------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ResidualDiTConfig:
    """Residual DiT hyper-parameters; sizes in RESIDUAL_DIT_SIZES.

    scale_quantile: S is, per coordinate, this quantile of |R*| over free vertices of the training residuals, so
    only a fraction 1 - scale_quantile of the targets is clipped by clip(R / S, -1, 1).
    sampler_acceleration: "cuda_graph" captures one velocity evaluation in a CUDA graph per sampling call,
    "compile" runs each evaluation (frames, backbone, mask) through torch.compile in `compile_mode` ("default", or e.g.
    "max-autotune-no-cudagraphs": fused matmul kernels searched at a longer compile); both only on CUDA.
    prediction: what the backbone outputs. "velocity" (the paper's) is v_phi itself; "sample" is a prediction
    R_hat of the endpoint X_1, and v_phi = (R_hat - X_tau) / max(1 - tau, sample_tau_floor), the velocity of the
    straight line from X_tau to R_hat (the linear path's, so the loss and the ODE are the paper's). Why: a velocity
    head must reproduce -eps (unit variance per coordinate) to within the residual's ~0.2 rms before its output says
    anything about the residual; an endpoint head at tau = 0 is a plain regressor of the conditional mean.
    flow_loss: "velocity" is the paper's L_flow, |v_hat - u*|^2; "endpoint" compares the endpoint the velocity
    points to, X_tau + (1 - tau) v_hat, with R_bar: the same loss weighted by (1 - tau)^2, so that the flow times
    near 1 (where the endpoint is X_tau itself, nothing to learn) do not outweigh those near 0 (where the endpoint
    is the conditional mean) up to 1 / floor^2-fold, as they do for an endpoint head under the velocity loss.
    (Heads and losses measured and not kept: docs/model-options.md.)
    tau_sampling: "uniform" (the paper's tau ~ U(0, 1)) or "logit_normal": tau = sigmoid(tau_logit_mean +
    tau_logit_std z) (SD3's), which with a negative mean spends more of training near the noise, where the flow's
    target is the residual's conditional mean.
    """

    backbone: DiTConfig = field(default_factory=lambda: DIT_SIZES["B"])
    history_frames: int = 3
    future_frames: int = 5
    time_scale: float = 1000.0
    position_scale: float = 0.1
    displacement_scale: float = 0.01
    action_scale: float = 0.02
    scale_quantile: float = 0.995
    sample_steps: int = 50
    sampler_acceleration: str = "cuda_graph"
    compile_mode: str = "default"
    prior_tokens: str = "joint"     # PRIOR_TOKEN_LAYOUTS: own tokens, or summed into the patch tokens
    prediction: str = "velocity"    # PREDICTIONS: the head is v_phi, or the endpoint R_hat
    sample_tau_floor: float = 0.05  # "sample": 1 - tau is floored here, so v_phi stays finite at tau -> 1
    flow_loss: str = "velocity"     # FLOW_LOSSES: the paper's velocity loss, or the endpoint's
    tau_sampling: str = "uniform"   # TAU_SAMPLINGS
    tau_logit_mean: float = 0.0     # "logit_normal": location and scale of logit(tau)
    tau_logit_std: float = 1.0

    def validate(self) -> None:
        self.backbone.validate()
        if self.history_frames < 2 or self.future_frames < 1:
            raise ValueError(f"need history_frames >= 2 and future_frames >= 1, got {self.history_frames}, "
                             f"{self.future_frames}")
        if min(self.time_scale, self.position_scale, self.displacement_scale, self.action_scale) <= 0:
            raise ValueError("time_scale, position_scale, displacement_scale and action_scale must be positive")
        if not 0.5 <= self.scale_quantile <= 1.0:
            raise ValueError(f"scale_quantile must be in [0.5, 1], got {self.scale_quantile}")
        if self.sample_steps < 1:
            raise ValueError(f"sample_steps must be >= 1, got {self.sample_steps}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"unknown compile_mode {self.compile_mode!r}; expected one of {COMPILE_MODES}")
        if self.prior_tokens not in PRIOR_TOKEN_LAYOUTS:
            raise ValueError(f"unknown prior_tokens {self.prior_tokens!r}; expected one of {PRIOR_TOKEN_LAYOUTS}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"unknown prediction {self.prediction!r}; expected one of {PREDICTIONS}")
        if self.flow_loss not in FLOW_LOSSES:
            raise ValueError(f"unknown flow_loss {self.flow_loss!r}; expected one of {FLOW_LOSSES}")
        if self.tau_sampling not in TAU_SAMPLINGS:
            raise ValueError(f"unknown tau_sampling {self.tau_sampling!r}; expected one of {TAU_SAMPLINGS}")
        if not (self.tau_logit_std > 0 and math.isfinite(self.tau_logit_mean)):
            raise ValueError(f"tau_logit_std must be positive and tau_logit_mean finite, got {self.tau_logit_std}, "
                             f"{self.tau_logit_mean}")
        if not 0.0 < self.sample_tau_floor <= 1.0:
            raise ValueError(f"sample_tau_floor must be in (0, 1], got {self.sample_tau_floor}")
        if self.sampler_acceleration not in SAMPLER_ACCELERATIONS:
            raise ValueError(f"unknown sampler_acceleration {self.sampler_acceleration!r}; "
                             f"expected one of {SAMPLER_ACCELERATIONS}")


RESIDUAL_DIT_SIZES: dict[str, ResidualDiTConfig] = {name: ResidualDiTConfig(backbone=cfg)
                                                     for name, cfg in DIT_SIZES.items()}


@dataclass(frozen=True)
class WindowContext:
    """What the velocity field is conditioned on, computed once per window batch (outside the ODE loop)."""

    history: torch.Tensor        # (B, K, N, 7)
    cond_tokens: torch.Tensor    # (B, H + P, D) joint prior tokens, (B, H, D) summed
    patch_cond: torch.Tensor | None  # (B, P, D) prior tokens summed into the patch tokens, or None (joint)
    grasp: torch.Tensor          # (B, H, N, 1) float, grasp mask broadcast over the residual frames
    free: torch.Tensor           # (B, N) float, F = 1 - M


# --------------------------------------------------------------------------------------------------------------------
#                                                  Residual DiT
# --------------------------------------------------------------------------------------------------------------------

class ResidualDiT(nn.Module):
    """Conditional flow-matching model of the normalized mesh-prior residual."""

    def __init__(self, config: ResidualDiTConfig, graph: MeshGraph):
        super().__init__()
        config.validate()
        self.config = config
        self.num_vertices = graph.num_vertices
        k, h, d = config.history_frames, config.future_frames, config.backbone.hidden_dim
        b = config.backbone
        layout = build_patch_layout(graph.uv.detach().cpu(), b.patching, b.patch_size, b.num_patches)
        self.net = PatchDiT(b, layout, FRAME_CHANNELS, 3, num_frames=k + h, out_frames=h,
                            time_scale=config.time_scale)
        self.prior_embed = PatchEmbed(layout, PRIOR_CHANNELS, d, frames_per_token=h)
        self.action_embed = nn.Linear(3, d)
        self.token_type = nn.Parameter(torch.zeros(2, d))                          # action, prior
        self.register_buffer("action_pos_embed", sinusoidal_features(torch.arange(h, dtype=torch.float32), d),
                             persistent=False)
        self.register_buffer("residual_scale", torch.ones(3))                      # S, set by fit_scale
        self.register_buffer("scale_fitted", torch.tensor(False))
        self._scale_known_fitted = False  # host-side memo of scale_fitted == True (a state-dict load clears it)
        self.register_load_state_dict_post_hook(lambda module, _keys: setattr(module, "_scale_known_fitted", False))
        self.path = LinearPath()
        self._compiled_velocity: dict[str, Callable[..., torch.Tensor]] = {}
        initialize_weights(self)
        nn.init.normal_(self.token_type, std=0.02)

    # ----------------------------------------------------------------------------------------------------------------
    #                                              Residual scale S
    # ----------------------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def fit_scale(self, residual: torch.Tensor, grasp_mask: torch.Tensor) -> torch.Tensor:
        """Set S (3,) from training residuals R* (M, H, N, 3) and grasp masks (M, N): per coordinate the
        scale_quantile of |R*| over free vertices (floored at 1e-8 m). Returns S."""
        if residual.ndim != 4 or residual.shape[-1] != 3 or grasp_mask.shape != (residual.shape[0], residual.shape[2]):
            raise ValueError(f"fit_scale expects residual (M, H, N, 3) and grasp_mask (M, N), got "
                             f"{tuple(residual.shape)} and {tuple(grasp_mask.shape)}")
        free = ~grasp_mask.bool()
        values = residual.detach().float().abs().permute(0, 2, 1, 3)[free]         # (M_free, H, 3)
        values = values.reshape(-1, 3)
        if values.shape[0] == 0:
            raise ValueError("fit_scale got no free vertices")
        if not torch.isfinite(values).all():
            raise ValueError("fit_scale got non-finite residuals")
        rank = math.ceil(self.config.scale_quantile * (values.shape[0] - 1)) + 1     # torch.quantile 'higher'
        scale = values.kthvalue(rank, dim=0).values.clamp_min(1e-8)                # (3,)
        self.residual_scale.copy_(scale.to(self.residual_scale))
        self.scale_fitted.fill_(True)
        return self.residual_scale.clone()

    def normalized_residual(self, batch: dict[str, torch.Tensor], prior_disp: torch.Tensor) -> torch.Tensor:
        """R_bar = F_H * clip((dQ* - P^G) / S, -1, 1): (B, H, N, 3)."""
        residual = future_displacements(batch["hist"], batch["future"]) - prior_disp   # (B, H, N, 3)
        free = (~batch["grasp_mask"].bool()).to(residual.dtype)[:, None, :, None]
        return free * torch.clamp(residual / self.residual_scale, -1.0, 1.0)

    # ----------------------------------------------------------------------------------------------------------------
    #                                       Conditioning and velocity field
    # ----------------------------------------------------------------------------------------------------------------

    def context(self, batch: dict[str, torch.Tensor], prior_disp: torch.Tensor) -> WindowContext:
        """Build every conditioning input in one place: history frames, action tokens, prior tokens, masks."""
        cfg = self.config
        hist, actions, mask = batch["hist"], batch["actions"], batch["grasp_mask"]
        b, k, n, _ = hist.shape
        h = cfg.future_frames
        if k != cfg.history_frames or n != self.num_vertices or prior_disp.shape != (b, h, n, 3) \
                or actions.shape != (b, h, 3) or mask.shape != (b, n):
            raise ValueError(f"window shapes do not match the model (K={cfg.history_frames}, H={h}, "
                             f"N={self.num_vertices}): hist {tuple(hist.shape)}, actions {tuple(actions.shape)}, "
                             f"grasp_mask {tuple(mask.shape)}, prior_disp {tuple(prior_disp.shape)}")
        grasp = mask.to(hist.dtype)                                                  # (B, N)
        centroid = hist[:, -1].mean(dim=1, keepdim=True)                             # (B, 1, 3)
        position = (hist - centroid[:, None]) / cfg.position_scale                   # (B, K, N, 3)
        velocity = torch.diff(hist, dim=1, prepend=hist[:, :1]) / cfg.displacement_scale
        grasp_k = grasp[:, None, :, None].expand(b, k, n, 1)
        history = torch.cat([position, velocity, grasp_k], dim=-1)                   # (B, K, N, 7)

        grasp_h = grasp[:, None, :, None].expand(b, h, n, 1)
        prior = torch.cat([prior_disp / cfg.displacement_scale,
                           torch.cumsum(prior_disp, dim=1) / cfg.displacement_scale, grasp_h], dim=-1)
        prior_tokens = self.prior_embed(prior)[:, 0] + self.token_type[1]            # (B, P, D)
        action_tokens = (self.action_embed(actions / cfg.action_scale) + self.action_pos_embed
                         + self.token_type[0])                                       # (B, H, D)
        if cfg.prior_tokens == "summed":   # added to the patch tokens, which carry the positions already
            cond, patch_cond = action_tokens, prior_tokens                           # (B, H, D), (B, P, D)
        else:
            cond = torch.cat([action_tokens, prior_tokens + self.net.spatial_pos_embed], dim=1)  # (B, H + P, D)
            patch_cond = None
        return WindowContext(history=history, cond_tokens=cond, patch_cond=patch_cond, grasp=grasp_h,
                             free=1.0 - grasp)

    def velocity(self, x: torch.Tensor, tau: torch.Tensor, ctx: WindowContext,
                 evaluate: Callable[..., torch.Tensor] | None = None) -> torch.Tensor:
        """Effective velocity F_H * v_phi(X_tau, tau | context): x (B, H, N, 3), tau (B,) -> (B, H, N, 3).
        `evaluate` replaces `frames_velocity` (e.g. its torch.compile'd version, `compiled_velocity`)."""
        evaluate = self.frames_velocity if evaluate is None else evaluate
        return evaluate(x, tau, ctx.history, ctx.cond_tokens, ctx.patch_cond, ctx.grasp, ctx.free)

    def frames_velocity(self, x: torch.Tensor, tau: torch.Tensor, history: torch.Tensor, cond_tokens: torch.Tensor,
                        patch_cond: torch.Tensor | None, grasp: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
        """`velocity` on the context's tensors: what `compiled_velocity` compiles, so the frame concatenation and
        the free-vertex mask are compiled with the backbone (eager, the concatenation was 5 % of an evaluation)."""
        residual_frames = torch.cat([x.to(history.dtype), torch.zeros_like(x, dtype=history.dtype), grasp],
                                    dim=-1)                                          # (B, H, N, 7)
        frames = torch.cat([history, residual_frames], dim=1)                        # (B, K + H, N, 7)
        out = self.net(frames, cond_tokens, tau, patch_cond=patch_cond).float()      # (B, H, N, 3)
        if self.config.prediction == "sample":                                       # out is R_hat
            t = tau.float()[:, None, None, None]
            out = (out - x.float()) / (1.0 - t).clamp_min(self.config.sample_tau_floor)
        return out * free[:, None, :, None]

    # ----------------------------------------------------------------------------------------------------------------
    #                                              Training loss
    # ----------------------------------------------------------------------------------------------------------------

    def loss(self, batch: dict[str, torch.Tensor], prior_disp: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Flow-matching loss on a window batch given the frozen prior's displacements (B, H, N, 3); metrics are
        detached 0-d tensors (no host sync inside a training step: the trainer reads them when it logs)."""
        if not self._scale_known_fitted:  # the buffer is read once (a host sync), not every step
            if not bool(self.scale_fitted):
                raise ValueError("ResidualDiT.fit_scale must be called before training (residual scale S is unset)")
            self._scale_known_fitted = True
        prior_disp = prior_disp.detach()
        ctx = self.context(batch, prior_disp)                                        # validates shapes
        target = self.normalized_residual(batch, prior_disp)                         # (B, H, N, 3)
        free4 = ctx.free[:, None, :, None]
        eps = torch.randn(target.shape, device=target.device, generator=generator) * free4
        tau = self.sample_tau(target.shape[0], target.device, generator)
        point = self.path.sample(target, eps, tau)
        velocity = self.velocity(point.x_tau, tau, ctx)                              # (B, H, N, 3)
        t = tau[:, None, None, None]
        if self.config.flow_loss == "endpoint":                                      # X_tau + (1 - tau) v vs R_bar
            loss = masked_velocity_loss(point.x_tau + (1.0 - t) * velocity, target, ctx.free)
        else:
            loss = masked_velocity_loss(velocity, point.dx_tau, ctx.free)
        clipped = ((target.abs() >= 1.0).float() * free4).sum() / (free4.sum() * target.shape[1] * 3)
        return loss, {"loss": loss.detach(), "clip_fraction": clipped.detach()}

    def sample_tau(self, count: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
        """Training flow times (count,): U(0, 1), or sigmoid of a normal draw ("logit_normal")."""
        cfg = self.config
        if cfg.tau_sampling == "logit_normal":
            z = torch.randn(count, device=device, generator=generator)
            return torch.sigmoid(cfg.tau_logit_mean + cfg.tau_logit_std * z)
        return torch.rand(count, device=device, generator=generator)

    # ----------------------------------------------------------------------------------------------------------------
    #                                                 Sampling
    # ----------------------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def sample(self, batch: dict[str, torch.Tensor], prior_disp: torch.Tensor, steps: int | None = None,
               generator: torch.Generator | None = None, acceleration: str | None = None,
               solver: str = "heun", x0: torch.Tensor | None = None) -> torch.Tensor:
        """Integrate from X_0 = F_H * eps0 to X_1; returns the physical residual S * X_1 (B, H, N, 3), exactly zero
        at grasped vertices. `steps` steps of `solver`: Heun (the paper's) spends 2 network evaluations per step
        (default 50 = NFE 100), Euler 1. `x0` (B, H, N, 3), normalized, replaces the drawn noise (e.g. zeros: the
        solve from the source's mean, a deterministic read of the velocity field)."""
        steps = self.config.sample_steps if steps is None else steps
        if solver not in SOLVERS:
            raise ValueError(f"unknown ODE solver {solver!r}; expected one of {', '.join(SOLVERS)}")
        acceleration = self.config.sampler_acceleration if acceleration is None else acceleration
        if acceleration not in SAMPLER_ACCELERATIONS:
            raise ValueError(f"unknown acceleration {acceleration!r}; expected one of {SAMPLER_ACCELERATIONS}")
        cuda = prior_disp.is_cuda
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
            ctx = self.context(batch, prior_disp.float())
        free4 = ctx.free[:, None, :, None].float()
        if x0 is None:
            x0 = torch.randn(prior_disp.shape, device=prior_disp.device, generator=generator)
        elif x0.shape != prior_disp.shape:
            raise ValueError(f"x0 {tuple(x0.shape)} does not match the residual's shape {tuple(prior_disp.shape)}")
        x0 = x0.to(prior_disp.device, torch.float32) * free4
        evaluate = self.compiled_velocity(self.config.compile_mode) if acceleration == "compile" and cuda else None

        def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            # No autocast weight cache: its casts must not outlive a CUDA-graph capture.
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda, cache_enabled=False):
                return self.velocity(x, tau, ctx, evaluate)

        if acceleration == "cuda_graph" and cuda:
            velocity = CUDAGraphVelocity(velocity, x0, torch.zeros(x0.shape[0], device=x0.device))
        x1 = SOLVERS[solver](velocity, x0, steps, project=lambda z: z * free4)
        return x1 * self.residual_scale.to(x1.dtype)

    def compiled_velocity(self, mode: str = "default") -> Callable[..., torch.Tensor]:
        """`frames_velocity` through torch.compile in `mode` (e.g. "max-autotune-no-cudagraphs", which searches
        fused matmul kernels at a longer compile); built once per mode, kept out of the state dict."""
        if mode not in self._compiled_velocity:
            self._compiled_velocity[mode] = torch.compile(self.frames_velocity, dynamic=False, mode=mode)
        return self._compiled_velocity[mode]
