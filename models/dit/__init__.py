"""Patch-token DiT backbone shared by the Residual DiT (flow matching) and the DiT-DDPM baseline.

Interface
---------
    from models.dit import DiTConfig, DIT_SIZES, PatchDiT, build_patch_dit, PatchEmbed, initialize_weights

    net = build_patch_dit(DIT_SIZES["B"], uv,            # uv (N, 2) material coordinates of the template
                          in_channels=C_in, out_channels=C_out,
                          num_frames=T, out_frames=H,    # e.g. T = K + H = 8 input frames, H = 5 output frames
                          time_scale=1000.0)             # 1000 for flow time tau in [0, 1], 1 for integer DDPM steps
    out = net(frames, cond_tokens, t, cond_vector=None, patch_cond=None)
        frames       (B, T, N, C_in)  per-frame per-vertex input channels (normalized, translation-invariant)
        cond_tokens  (B, M, D) or None  extra tokens (actions, mesh-prior tokens) attended jointly with patch tokens
        t            (B,)             time, through the 256-frequency sinusoidal embedder of time_scale * t
        cond_vector  (B, D) or None   added to the time embedding before adaLN (global conditioning)
        patch_cond   (B, P, D) or None  added to the tokens of each patch (per-patch conditioning, no extra tokens)
        out          (B, H, N, C_out) per-vertex outputs of the last H frames; exactly 0 at initialization

Helpers for building conditioning tokens in the callers' own modules:
    net.config.hidden_dim (D), net.num_patches (P), net.spatial_pos_embed (P, D) fixed sin-cos of patch centres,
    PatchEmbed(layout, C, D, frames_per_token) turns per-vertex frames into per-patch tokens (B, T/f, P, D)
    with the same patch layout (net.patch_embed.index / valid, or build_patch_layout(uv, ...)),
    initialize_weights(module) is the one DiT init (call it on a wrapper after adding its own linears).

Design: vertices are grouped into patches (grid tiles of patch_size^2 vertices for a regular-grid template,
farthest-point + nearest-centre patches for any mesh) stored as a padded (P, S) slot table, so patch embedding and
decoding are a gather + linear; by default all frames of a window fold into one token per patch (DiTConfig
frames_per_token); attention is joint over patch and conditioning tokens; blocks use adaLN-Zero on the time embedding.
"""

from models.dit.blocks import DiTBlock, FinalLayer, Mlp, SelfAttention, modulate
from models.dit.embed import (
    PatchEmbed,
    TimestepEmbedder,
    sincos_position_table,
    sinusoidal_features,
    slot_incidence,
    unpatchify,
)
from models.dit.model import DIT_SIZES, DiTConfig, PatchDiT, build_patch_dit, initialize_weights
from models.dit.patching import (
    PatchLayout,
    build_patch_layout,
    farthest_point_sampling,
    fps_patches,
    grid_patches,
)

__all__ = [
    "DIT_SIZES", "DiTBlock", "DiTConfig", "FinalLayer", "Mlp", "PatchDiT", "PatchEmbed", "PatchLayout",
    "SelfAttention", "TimestepEmbedder", "build_patch_dit", "build_patch_layout", "farthest_point_sampling",
    "fps_patches", "grid_patches", "initialize_weights", "modulate", "sincos_position_table", "sinusoidal_features",
    "slot_incidence", "unpatchify",
]
