"""PatchDiT: the patch-token transformer backbone shared by the Residual DiT and the DiT-DDPM baseline."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.dit.blocks import DiTBlock, FinalLayer
from models.dit.embed import (
    PatchEmbed,
    TimestepEmbedder,
    sincos_position_table,
    sinusoidal_features,
    slot_incidence,
    unpatchify,
)
from models.dit.patching import PATCHING_METHODS, PatchLayout, build_patch_layout

# --------------------------------------------------------------------------------------------------------------------
#                                                 Config and sizes
# --------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DiTConfig:
    """Backbone hyper-parameters.

    frames_per_token: frames folded into one token (a space-time tubelet); 0 = all frames of the window, i.e. one
    token per patch. Windows are only K + H = 8 frames, so folding time into the patch embedding keeps the token
    count at ~P and makes NFE-100 sampling of 1,024 windows affordable; 1 gives one token per patch per frame.
    Attention is joint over all tokens (conditioning tokens included): with at most a few hundred tokens full
    attention is cheap under SDPA and strictly more expressive than alternating spatial / temporal blocks.
    """

    hidden_dim: int = 384
    depth: int = 8
    num_heads: int = 6
    mlp_ratio: float = 4.0
    patching: str = "auto"          # "auto" | "grid" | "fps" (see models.dit.patching.build_patch_layout)
    patch_size: int = 5             # grid tiles are patch_size x patch_size vertices
    num_patches: int = 64           # farthest-point patches for non-grid meshes
    frames_per_token: int = 0

    def validate(self) -> None:
        if self.patching not in PATCHING_METHODS:
            raise ValueError(f"unknown patching {self.patching!r}; expected one of {PATCHING_METHODS}")
        if self.hidden_dim < 2 or self.depth < 1 or self.num_heads < 1 or self.hidden_dim % self.num_heads:
            raise ValueError(f"bad DiT size: hidden_dim={self.hidden_dim}, depth={self.depth}, "
                             f"num_heads={self.num_heads} (hidden_dim must be divisible by num_heads)")
        if self.mlp_ratio <= 0 or self.patch_size < 1 or self.num_patches < 1 or self.frames_per_token < 0:
            raise ValueError("mlp_ratio, patch_size and num_patches must be positive and frames_per_token >= 0")


# "B" is sized for the sampling target (1,024 windows x NFE 100 in about a second on an H100): 64 patch tokens +
# 64 prior tokens + 5 action tokens at width 384 and depth 8 is ~4 GFLOP per window per evaluation.
DIT_SIZES: dict[str, DiTConfig] = {
    "XS": DiTConfig(hidden_dim=32, depth=2, num_heads=2, patch_size=2, num_patches=8),
    "S": DiTConfig(hidden_dim=192, depth=6, num_heads=3),
    "B": DiTConfig(hidden_dim=384, depth=8, num_heads=6),
    "L": DiTConfig(hidden_dim=768, depth=12, num_heads=12),
}


# --------------------------------------------------------------------------------------------------------------------
#                                                   Backbone
# --------------------------------------------------------------------------------------------------------------------

def normalized_centres(centres: torch.Tensor) -> torch.Tensor:
    """Patch centres (P, 2) rescaled so neighbouring patches are ~1 apart (the unit DiT's 2-D sin-cos table uses)."""
    lo, hi = centres.min(0).values, centres.max(0).values
    extent = float((hi - lo).max().clamp_min(1e-12))
    return (centres - lo) / extent * (centres.shape[0] ** 0.5)


class PatchDiT(nn.Module):
    """Per-vertex frames + conditioning tokens + time -> per-vertex outputs of the last out_frames frames."""

    def __init__(self, config: DiTConfig, layout: PatchLayout, in_channels: int, out_channels: int,
                 num_frames: int, out_frames: int, time_scale: float = 1.0):
        super().__init__()
        config.validate()
        f = config.frames_per_token or num_frames
        if num_frames % f or not 1 <= out_frames <= num_frames:
            raise ValueError(f"num_frames={num_frames} must be divisible by frames_per_token={f} and "
                             f"1 <= out_frames={out_frames} <= num_frames")
        self.config = config
        self.num_frames, self.out_frames, self.out_channels = num_frames, out_frames, out_channels
        self.num_tubelets = num_frames // f
        # One token per patch: decode only the output frames; per-frame tokens: each decodes its own frames.
        self.out_frames_per_token = out_frames if self.num_tubelets == 1 else f
        d, slots = config.hidden_dim, layout.patch_capacity
        self.patch_embed = PatchEmbed(layout, in_channels, d, f)
        self.t_embedder = TimestepEmbedder(d, time_scale)
        self.blocks = nn.ModuleList(DiTBlock(d, config.num_heads, config.mlp_ratio) for _ in range(config.depth))
        self.final_layer = FinalLayer(d, self.out_frames_per_token * slots * out_channels)
        self.register_buffer("vertex_slot", layout.vertex_slot.clone(), persistent=False)
        slot_vertex, slot_mask = slot_incidence(layout.vertex_slot, layout.num_patches * slots)
        self.register_buffer("slot_vertex", slot_vertex, persistent=False)                      # (P*S, 1)
        self.register_buffer("slot_mask", slot_mask, persistent=False)                          # (P*S, 1, 1)
        spatial = sincos_position_table(normalized_centres(layout.centres), d)                  # (P, D)
        temporal = sinusoidal_features(torch.arange(self.num_tubelets, dtype=torch.float32), d)  # (Tt, D)
        self.register_buffer("spatial_pos_embed", spatial, persistent=False)
        self.register_buffer("pos_embed", temporal[:, None] + spatial[None], persistent=False)   # (Tt, P, D)
        initialize_weights(self)

    @property
    def num_patches(self) -> int:
        return self.spatial_pos_embed.shape[0]

    def forward(self, frames: torch.Tensor, cond_tokens: torch.Tensor | None, t: torch.Tensor,
                cond_vector: torch.Tensor | None = None, patch_cond: torch.Tensor | None = None) -> torch.Tensor:
        """frames (B, T, N, C_in), cond_tokens (B, M, D) or None, t (B,), cond_vector (B, D) or None,
        patch_cond (B, P, D) or None (added to every tubelet's token of its patch) -> (B, out_frames, N, C_out)."""
        b = frames.shape[0]
        x = self.patch_embed(frames) + self.pos_embed                               # (B, Tt, P, D)
        if patch_cond is not None:
            x = x + patch_cond[:, None].to(x.dtype)
        x = x.reshape(b, -1, x.shape[-1])                                           # (B, Tt*P, D)
        m = 0 if cond_tokens is None else cond_tokens.shape[1]
        if m:
            x = torch.cat([cond_tokens.to(x.dtype), x], dim=1)                      # (B, M + Tt*P, D)
        c = self.t_embedder(t)                                                      # (B, D)
        if cond_vector is not None:
            c = c + cond_vector
        for block in self.blocks:
            x = block(x, c)
        out = self.final_layer(x[:, m:], c)                                         # (B, Tt*P, f*S*C)
        out = out.reshape(b, self.num_tubelets, self.num_patches, -1)
        slots = self.patch_embed.index.shape[1]
        out = unpatchify(out, self.vertex_slot, self.out_frames_per_token, slots,
                         (self.slot_vertex, self.slot_mask))                   # (B, T', N, C)
        return out[:, -self.out_frames:]


def build_patch_dit(config: DiTConfig, uv: torch.Tensor, in_channels: int, out_channels: int, num_frames: int,
                    out_frames: int, time_scale: float = 1.0) -> PatchDiT:
    """Patch the template by its material coordinates uv (N, 2) and build the backbone."""
    layout = build_patch_layout(uv, config.patching, config.patch_size, config.num_patches)
    return PatchDiT(config, layout, in_channels, out_channels, num_frames, out_frames, time_scale)


# --------------------------------------------------------------------------------------------------------------------
#                                                 Initialization
# --------------------------------------------------------------------------------------------------------------------

def initialize_weights(module: nn.Module) -> None:
    """DiT init: xavier-uniform linears with zero bias, N(0, 0.02) time MLP, zero adaLN modulation and zero output
    layers, so every DiTBlock starts as the identity and the model output starts at exactly 0.

    Works on any module tree containing PatchDiT pieces (the Residual DiT's and DDPM's own embedders included).
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    for m in module.modules():
        if isinstance(m, TimestepEmbedder):
            nn.init.normal_(m.mlp[0].weight, std=0.02)
            nn.init.normal_(m.mlp[2].weight, std=0.02)
        if isinstance(m, DiTBlock | FinalLayer):
            nn.init.zeros_(m.adaLN_modulation[-1].weight)
            nn.init.zeros_(m.adaLN_modulation[-1].bias)
        if isinstance(m, FinalLayer):
            nn.init.zeros_(m.linear.weight)
            nn.init.zeros_(m.linear.bias)
