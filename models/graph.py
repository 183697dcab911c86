"""The fixed material mesh as tensors: directed edges, material coordinates and the row-normalized adjacency.

Built once from a `clothsim.template.Template` and shared by every model and by the topology-aware decoder. The
template never changes, so batches are dense (B, ..., N, C) tensors over this one edge index (no per-sample graphs).

Both directions of message passing are gathers, never scatters: a vertex's sum over its incoming edges reads the
rows listed in its padded incidence row (N, K) (K = the largest degree), and the gradient of a gather along the
edges is the same kind of gather-sum over the outgoing edges. `index_add_` (and autograd's backward of
`index_select`) would scatter with atomics instead: on an H100 the bfloat16 ones took a quarter of a compiled prior
training step (results/profile-train.md), and atomics make the sums' order, hence the bits, vary from run to run.

`MeshGraph` is an `nn.Module` holding non-persistent buffers, so it follows its owner through `.to(device)` and
never enters a state dict (checkpoints record the template hash instead).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from torch import nn

__all__ = ["MeshGraph", "TemplateLike", "gather_rows", "incidence_sum"]


class TemplateLike(Protocol):
    """The fields of `clothsim.template.Template` the graph needs (structural, so models never import clothsim)."""

    rest_positions: np.ndarray  # (N, 3) float32
    uv: np.ndarray  # (N, 2) float32, metres
    faces: np.ndarray  # (F, 3) int
    edges: np.ndarray  # (E, 2) int, unique, i < j

    def template_hash(self) -> str: ...


# ------------------------------------------------------------------------------------------------
#                                      Gather and gather-sum along the edges
# ------------------------------------------------------------------------------------------------

def incidence_sum(rows: torch.Tensor, incidence: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """out[..., i, :] = sum_k mask[i, k] * rows[..., incidence[i, k], :]: rows (..., M, C) -> (..., N, C)."""
    n, k = incidence.shape
    picked = rows.index_select(rows.dim() - 2, incidence.reshape(-1)).unflatten(-2, (n, k))  # (..., N, K, C)
    return (picked * mask.to(rows.dtype)).sum(-2)


class _GatherRows(torch.autograd.Function):
    """x (..., N, C) -> x[..., index, :] (..., M, C); the gradient is a gather-sum over `incidence` (no atomics)."""

    @staticmethod
    def forward(ctx, x, index, incidence, mask):
        ctx.save_for_backward(incidence, mask)
        return x.index_select(x.dim() - 2, index)

    @staticmethod
    def backward(ctx, grad):
        incidence, mask = ctx.saved_tensors
        return incidence_sum(grad, incidence, mask), None, None, None


class _IncidenceSum(torch.autograd.Function):
    """rows (..., M, C) -> incidence_sum (..., N, C); the gradient is the gather rows[..., index, :] of the vertex
    gradient, where index[m] is the vertex whose incidence row lists m."""

    @staticmethod
    def forward(ctx, rows, index, incidence, mask):
        ctx.save_for_backward(index)
        return incidence_sum(rows, incidence, mask)

    @staticmethod
    def backward(ctx, grad):
        (index,) = ctx.saved_tensors
        return grad.index_select(grad.dim() - 2, index), None, None, None


def gather_rows(x: torch.Tensor, index: torch.Tensor, incidence: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x[..., index, :] whose backward sums over each vertex's rows in `incidence` (its positions in `index`)."""
    return _GatherRows.apply(x, index, incidence, mask)


def padded_incidence(vertex_of_row: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """For every vertex the rows m with vertex_of_row[m] == vertex, padded to the largest count:
    (N, K) int64 row indices (padding points at row 0) and the (N, K, 1) float32 mask of real entries."""
    order = np.argsort(vertex_of_row, kind="stable")
    counts = np.bincount(vertex_of_row, minlength=num_vertices)
    width = max(int(counts.max()), 1)
    owner = vertex_of_row[order]
    slot = np.arange(len(order)) - (np.cumsum(counts) - counts)[owner]
    incidence = np.zeros((num_vertices, width), dtype=np.int64)
    mask = np.zeros((num_vertices, width, 1), dtype=np.float32)
    incidence[owner, slot] = order
    mask[owner, slot] = 1.0
    return incidence, mask


# ------------------------------------------------------------------------------------------------
#                                      MeshGraph
# ------------------------------------------------------------------------------------------------

class MeshGraph(nn.Module):
    """Directed material graph of a template mesh.

    Directed edge k goes from `senders[k]` to `receivers[k]`; the first E entries are the template's edges (i -> j,
    i < j), the last E the same edges reversed, so `mesh_edges[k % E]` is the undirected edge of directed edge k.
    """

    senders: torch.Tensor  # (2E,) int64
    receivers: torch.Tensor  # (2E,) int64
    mesh_edges: torch.Tensor  # (E, 2) int64, i < j
    uv: torch.Tensor  # (N, 2) float32, material coordinates in metres
    rest_positions: torch.Tensor  # (N, 3) float32
    faces: torch.Tensor  # (F, 3) int64
    rest_lengths: torch.Tensor  # (E,) float32, rest-shape length per undirected edge
    degree: torch.Tensor  # (N,) float32, number of material neighbours
    inv_degree: torch.Tensor  # (N,) float32, the diagonal of D^-1
    in_edges: torch.Tensor  # (N, K) int64, the directed edges received by each vertex, padded (see in_mask)
    in_mask: torch.Tensor  # (N, K, 1) float32, 1 where in_edges is a real edge
    out_edges: torch.Tensor  # (N, K) int64, the directed edges sent by each vertex, padded
    out_mask: torch.Tensor  # (N, K, 1) float32

    def __init__(self, rest_positions: np.ndarray, uv: np.ndarray, faces: np.ndarray, edges: np.ndarray,
                 template_hash: str, device: str | torch.device = "cpu") -> None:
        super().__init__()
        rest_positions = np.asarray(rest_positions, dtype=np.float32)
        uv = np.asarray(uv, dtype=np.float32)
        edges = np.asarray(edges)
        faces = np.asarray(faces)
        faces = faces.reshape(0, 3) if faces.size == 0 else faces
        n = _validate(rest_positions, uv, faces, edges)

        edges = edges.astype(np.int64)
        senders = np.concatenate([edges[:, 0], edges[:, 1]])
        receivers = np.concatenate([edges[:, 1], edges[:, 0]])
        degree = np.bincount(receivers, minlength=n).astype(np.float32)
        if np.any(degree == 0):
            raise ValueError(f"template has {int(np.sum(degree == 0))} isolated vertices (no material edge)")
        # From the rest shape, as Template.rest_lengths and the simulator's springs (equal to |u_i - u_j| on a grid).
        rest_lengths = np.linalg.norm(rest_positions[edges[:, 1]] - rest_positions[edges[:, 0]], axis=1)

        in_edges, in_mask = padded_incidence(receivers, n)
        out_edges, out_mask = padded_incidence(senders, n)

        self.num_vertices = n
        self.num_mesh_edges = len(edges)
        self.template_hash = template_hash
        for name, value in [("senders", senders), ("receivers", receivers), ("mesh_edges", edges),
                            ("uv", uv), ("rest_positions", rest_positions), ("faces", faces.astype(np.int64)),
                            ("rest_lengths", rest_lengths.astype(np.float32)), ("degree", degree), ("inv_degree", 1.0 / degree),
                            ("in_edges", in_edges), ("in_mask", in_mask), ("out_edges", out_edges), ("out_mask", out_mask)]:
            self.register_buffer(name, torch.tensor(value, device=device), persistent=False)  # copies

    @classmethod
    def from_template(cls, template: TemplateLike, device: str | torch.device = "cpu") -> MeshGraph:
        return cls(template.rest_positions, template.uv, template.faces, template.edges,
                   template_hash=template.template_hash(), device=device)

    @property
    def edge_index(self) -> torch.Tensor:
        return torch.stack([self.senders, self.receivers])  # (2, 2E)

    @property
    def num_edges(self) -> int:
        """Directed edges (2E)."""
        return int(self.senders.numel())

    # --------------------------------------------------------------------------------------------
    #                                  Messages along the edges
    # --------------------------------------------------------------------------------------------

    def gather_senders(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., N, C) -> each directed edge's sender row (..., 2E, C)."""
        return gather_rows(x, self.senders, self.out_edges, self.out_mask)

    def gather_receivers(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., N, C) -> each directed edge's receiver row (..., 2E, C)."""
        return gather_rows(x, self.receivers, self.in_edges, self.in_mask)

    def sum_incoming(self, edge_values: torch.Tensor) -> torch.Tensor:
        """(..., 2E, C) per directed edge -> (..., N, C): for every vertex the sum over the edges it receives."""
        return _IncidenceSum.apply(edge_values, self.receivers, self.in_edges, self.in_mask)

    # --------------------------------------------------------------------------------------------
    #                                  Row-normalized adjacency
    # --------------------------------------------------------------------------------------------

    def neighbor_sum(self, x: torch.Tensor) -> torch.Tensor:
        """W x: for every vertex the sum of its material neighbours' rows; x is (..., N, C)."""
        self._check_vertex_dim(x)
        return self.sum_incoming(self.gather_senders(x))  # (..., N, C)

    def neighbor_mean(self, x: torch.Tensor) -> torch.Tensor:
        """D^-1 W x: the mean over material neighbours; x is (..., N, C)."""
        return self.neighbor_sum(x) * self.inv_degree.to(x.dtype).unsqueeze(-1)

    def adjacency_dense(self) -> torch.Tensor:
        """Dense (N, N) 0/1 adjacency W (for tests and small meshes only)."""
        w = torch.zeros(self.num_vertices, self.num_vertices, device=self.senders.device)
        w[self.receivers, self.senders] = 1.0
        return w

    def _check_vertex_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2 or x.shape[-2] != self.num_vertices:
            raise ValueError(f"expected a (..., {self.num_vertices}, C) tensor, got shape {tuple(x.shape)}")

    def extra_repr(self) -> str:
        return f"vertices={self.num_vertices}, edges={self.num_mesh_edges}, template={self.template_hash[:12]}"


def _validate(rest_positions: np.ndarray, uv: np.ndarray, faces: np.ndarray, edges: np.ndarray) -> int:
    if rest_positions.ndim != 2 or rest_positions.shape[1] != 3:
        raise ValueError(f"template rest_positions must be (N, 3), got {rest_positions.shape}")
    n = rest_positions.shape[0]
    if uv.shape != (n, 2):
        raise ValueError(f"template uv must be ({n}, 2), got {uv.shape}")
    if edges.ndim != 2 or edges.shape[1] != 2 or len(edges) == 0:
        raise ValueError(f"template edges must be a non-empty (E, 2) array, got {edges.shape}")
    if not np.issubdtype(edges.dtype, np.integer):
        raise ValueError(f"template edges must be integers, got {edges.dtype}")
    if edges.min() < 0 or edges.max() >= n:
        raise ValueError(f"template edges index vertices outside [0, {n})")
    if np.any(edges[:, 0] >= edges[:, 1]):
        raise ValueError("template edges must satisfy i < j (undirected, each listed once)")
    if len(np.unique(edges, axis=0)) != len(edges):
        raise ValueError("template edges contain duplicates")
    if faces.size and (faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"template faces must be (F, 3) indices in [0, {n}), got shape {faces.shape}")
    if not (np.all(np.isfinite(rest_positions)) and np.all(np.isfinite(uv))):
        raise ValueError("template rest_positions / uv hold NaN or inf")
    return n
