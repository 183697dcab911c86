"""Embedders of the patch-token DiT: time, patches (in and out), fixed sin-cos positions."""

from __future__ import annotations

import math

import torch
from torch import nn

from models.dit.patching import PatchLayout
from models.graph import gather_rows, padded_incidence

# --------------------------------------------------------------------------------------------------------------------
#                                            Sinusoidal features
# --------------------------------------------------------------------------------------------------------------------

def sinusoidal_features(x: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """(...,) -> (..., dim) [cos(x f_k), sin(x f_k)] with f_k = max_period^(-k / (dim/2)), DiT's convention."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    args = x.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)
    return emb


def sincos_position_table(coords: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """(L, C) coordinates -> (L, dim) fixed embedding: dim / C sin-cos features per coordinate axis."""
    per_axis = dim // coords.shape[1]
    parts = [sinusoidal_features(coords[:, c], per_axis, max_period) for c in range(coords.shape[1])]
    table = torch.cat(parts, dim=-1)
    return nn.functional.pad(table, (0, dim - table.shape[1]))


# --------------------------------------------------------------------------------------------------------------------
#                                               Time embedder
# --------------------------------------------------------------------------------------------------------------------

class TimestepEmbedder(nn.Module):
    """Scalar time -> (B, D): 256-frequency sinusoid of time_scale * t, then Linear-SiLU-Linear.

    time_scale maps the caller's time onto DiT's step range: flow time tau in [0, 1] uses 1000, integer diffusion
    steps use 1.
    """

    def __init__(self, hidden_dim: int, time_scale: float = 1.0, frequency_dim: int = 256):
        super().__init__()
        self.time_scale = time_scale
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        freq = sinusoidal_features(t * self.time_scale, self.frequency_dim)          # (B, 256)
        return self.mlp(freq.to(self.mlp[0].weight.dtype))


# --------------------------------------------------------------------------------------------------------------------
#                                          Patch embedding / unembedding
# --------------------------------------------------------------------------------------------------------------------

class PatchEmbed(nn.Module):
    """Per-vertex frames (B, T, N, C) -> tokens (B, T / frames_per_token, P, D).

    A token is a linear map of one patch's vertex slots over frames_per_token consecutive frames (a space-time
    tubelet). The template is fixed, so a slot always holds the same vertex and a linear map over slots is a
    well-defined (and more expressive) PointNet-free patch embedding; padding slots are zeroed.
    """

    def __init__(self, layout: PatchLayout, in_channels: int, hidden_dim: int, frames_per_token: int):
        super().__init__()
        self.in_channels = in_channels
        self.frames_per_token = frames_per_token
        self.register_buffer("index", layout.index.clone(), persistent=False)
        self.register_buffer("valid", layout.valid.clone(), persistent=False)
        slots = layout.patch_capacity
        self.proj = nn.Linear(frames_per_token * slots * in_channels, hidden_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        b, t, _, c = frames.shape
        if c != self.in_channels or t % self.frames_per_token:
            raise ValueError(f"patch embed expects (B, T, N, {self.in_channels}) with T divisible by "
                             f"{self.frames_per_token}, got {tuple(frames.shape)}")
        p, s = self.index.shape
        x = frames[:, :, self.index]                                                # (B, T, P, S, C)
        x = x * self.valid.unsqueeze(-1).to(x.dtype)
        tt = t // self.frames_per_token
        x = x.reshape(b, tt, self.frames_per_token, p, s * c).transpose(2, 3)       # (B, Tt, P, f, S*C)
        return self.proj(x.reshape(b, tt, p, -1))                                   # (B, Tt, P, D)


def unpatchify(values: torch.Tensor, vertex_slot: torch.Tensor, frames_per_token: int, slots: int,
               slot_vertex: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Token outputs (B, Tt, P, f * S * C) -> per-vertex frames (B, Tt * f, N, C) through the slot table.

    slot_vertex = `slot_incidence(vertex_slot, P * S)`, when given, makes the backward a gather too (each slot
    holds at most one vertex): autograd's backward of the plain gather is a sorted scatter, 2 % of a DiT-B step."""
    b, tt, p, width = values.shape
    c = width // (frames_per_token * slots)
    x = values.reshape(b, tt, p, frames_per_token, slots, c).permute(0, 1, 3, 2, 4, 5)  # (B, Tt, f, P, S, C)
    x = x.reshape(b, tt * frames_per_token, p * slots, c)
    if slot_vertex is None:
        return x[:, :, vertex_slot]                                                 # (B, T, N, C)
    return gather_rows(x, vertex_slot, *slot_vertex)                               # (B, T, N, C)


def slot_incidence(vertex_slot: torch.Tensor, num_slots: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The (P * S, 1) vertex of each slot and its (P * S, 1, 1) mask (0 on padding slots), for `unpatchify`."""
    incidence, mask = padded_incidence(vertex_slot.cpu().numpy(), num_slots)
    return torch.from_numpy(incidence), torch.from_numpy(mask)
