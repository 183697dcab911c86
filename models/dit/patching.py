"""Vertex patches for a fixed template mesh: grid tiles or farthest-point / nearest-centre patches.

A patch layout is a padded index table, so one gather turns per-vertex features into per-patch features and one
gather (through `vertex_slot`) turns per-patch outputs back into per-vertex outputs. Every vertex lies in exactly
one patch, so the round trip is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

PATCHING_METHODS = ("auto", "grid", "fps")


# --------------------------------------------------------------------------------------------------------------------
#                                                  Patch layout
# --------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PatchLayout:
    """Padded patch table of a mesh.

    index:       (P, S) long, vertex id of slot s of patch p (padding slots repeat a valid vertex of the patch).
    valid:       (P, S) bool, False on padding slots.
    vertex_slot: (N,) long, flat slot p * S + s that holds vertex i (each vertex has exactly one slot).
    centres:     (P, 2) float, mean material coordinate of each patch (for the positional embedding).
    """

    index: torch.Tensor
    valid: torch.Tensor
    vertex_slot: torch.Tensor
    centres: torch.Tensor

    @property
    def num_patches(self) -> int:
        return self.index.shape[0]

    @property
    def patch_capacity(self) -> int:
        return self.index.shape[1]

    @property
    def num_vertices(self) -> int:
        return self.vertex_slot.shape[0]


def layout_from_assignment(assignment: torch.Tensor, points: torch.Tensor, num_patches: int) -> PatchLayout:
    """Build the padded table from a per-vertex patch id (N,) in [0, P); vertices keep ascending order in a patch."""
    n = assignment.shape[0]
    counts = torch.bincount(assignment, minlength=num_patches)
    if (counts == 0).any():
        raise ValueError(f"patch assignment leaves {(counts == 0).sum().item()} of {num_patches} patches empty")
    capacity = int(counts.max())
    order = torch.argsort(assignment * n + torch.arange(n), stable=True)           # vertices grouped by patch
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(n) - starts[assignment[order]]                              # slot of each sorted vertex
    index = torch.empty(num_patches, capacity, dtype=torch.long)
    index[:] = order[starts].unsqueeze(1)                                           # pad with the patch's first vertex
    index[assignment[order], rank] = order
    valid = torch.arange(capacity).unsqueeze(0) < counts.unsqueeze(1)               # (P, S)
    vertex_slot = torch.empty(n, dtype=torch.long)
    vertex_slot[order] = assignment[order] * capacity + rank
    centres = torch.zeros(num_patches, points.shape[1], dtype=torch.float32)
    centres.index_add_(0, assignment, points.float())
    centres = centres / counts.unsqueeze(1).float()
    return PatchLayout(index=index, valid=valid, vertex_slot=vertex_slot, centres=centres[:, :2])


# --------------------------------------------------------------------------------------------------------------------
#                                               Grid and FPS patches
# --------------------------------------------------------------------------------------------------------------------

def grid_shape(uv: torch.Tensor, tol: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor, int, int] | None:
    """(column id, row id, nu, nv) if the material coordinates form a complete regular nu x nv grid, else None."""
    u, v = uv[:, 0].double(), uv[:, 1].double()
    us, col = torch.unique(torch.round(u / tol).long(), return_inverse=True)
    vs, row = torch.unique(torch.round(v / tol).long(), return_inverse=True)
    nu, nv = us.numel(), vs.numel()
    if nu * nv != uv.shape[0] or torch.unique(row * nu + col).numel() != uv.shape[0]:
        return None
    return col, row, nu, nv


def grid_patches(uv: torch.Tensor, patch_size: int) -> PatchLayout:
    """Square tiles of patch_size x patch_size grid vertices (edge tiles smaller when the grid does not divide)."""
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    shape = grid_shape(uv)
    if shape is None:
        raise ValueError("grid patching needs a template whose uv form a complete regular grid; use patching='fps'")
    col, row, nu, _ = shape
    tiles_u = -(-nu // patch_size)
    assignment = (row // patch_size) * tiles_u + col // patch_size
    num = int(assignment.max()) + 1
    return layout_from_assignment(assignment, uv, num)


def farthest_point_sampling(points: torch.Tensor, num_samples: int) -> torch.Tensor:
    """Indices (num_samples,) of greedy farthest points, starting from vertex 0 (deterministic)."""
    n = points.shape[0]
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_patches must be in [1, {n}] for a mesh with {n} vertices, got {num_samples}")
    points = points.double()
    chosen = torch.zeros(num_samples, dtype=torch.long)
    dist = torch.full((n,), float("inf"), dtype=torch.float64)
    for k in range(1, num_samples):
        dist = torch.minimum(dist, ((points - points[chosen[k - 1]]) ** 2).sum(-1))
        chosen[k] = torch.argmax(dist)
    return chosen


def fps_patches(points: torch.Tensor, num_patches: int) -> PatchLayout:
    """Farthest-point centres, each vertex assigned to its nearest centre (a Voronoi partition of the mesh)."""
    centres = farthest_point_sampling(points, num_patches)
    d2 = torch.cdist(points.double(), points[centres].double())                     # (N, P)
    assignment = torch.argmin(d2, dim=1)
    assignment[centres] = torch.arange(num_patches)                                 # a centre owns itself (ties)
    return layout_from_assignment(assignment, points, num_patches)


def build_patch_layout(uv: torch.Tensor, method: str = "auto", patch_size: int = 5,
                       num_patches: int = 64) -> PatchLayout:
    """Patch a template by its material coordinates uv (N, 2).

    method "grid" tiles a regular grid in patch_size x patch_size blocks, "fps" uses num_patches farthest-point
    patches (any mesh), "auto" picks grid when uv form a regular grid and fps otherwise.
    """
    if method not in PATCHING_METHODS:
        raise ValueError(f"unknown patching method {method!r}; expected one of {PATCHING_METHODS}")
    uv = torch.as_tensor(uv, dtype=torch.float32).cpu()
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must have shape (N, 2), got {tuple(uv.shape)}")
    if method == "grid" or (method == "auto" and grid_shape(uv) is not None):
        return grid_patches(uv, patch_size)
    return fps_patches(uv, num_patches)
