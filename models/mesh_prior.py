"""The action-conditioned mesh dynamics prior: a MeshGraphNets encode-process-decode GNN over the material mesh.

Paper, "Action-Conditioned Mesh Dynamics Prior". From (q_{k-1}, q_k) and the next action a_{k+1}:
    node  x_i  = [v_act_i, onehot(free, grasped)],  v_act_i = (1 - M_i)(q_k,i - q_{k-1},i) + M_i a_{k+1}
    edge  e_ij = [q_i - q_j, |q_i - q_j|, u_i - u_j, |u_i - u_j|]   for both directions of every material edge
    alpha = N_alpha^-1(Dec(h^L)),  q~_{k+1} = 2 q_k - q_{k-1} + alpha,
    q_{k+1} = F * q~_{k+1} + M * (q_k + a_{k+1})                     (grasped vertices exactly on the command)
Trained on the normalized single-step acceleration over free vertices with MeshGraphNets training noise; rolled out
for H steps to give the prior displacements P^G that the Residual DiT corrects.

Departure, off by default (`MeshPriorConfig.grasp_context`): every node also sees the gripper,
    g_i = [q_k,i - c_k, |q_k,i - c_k|, a_{k+1}],  c_k = mean of q_k over grasped vertices (g_i = 0 with none),
because in one 0.08 s frame a pull reaches the whole cloth while L message-passing blocks reach L edges from it.

All windows share one template, so tensors are dense (B, N, ...) / (B, 2E, ...) over one edge index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.graph import MeshGraph
from models.normalizer import Normalizer

__all__ = ["MESH_PRIOR_SIZES", "MeshPriorConfig", "MeshPriorGNN", "mesh_features", "NODE_FEATURES", "EDGE_FEATURES",
           "GRASP_CONTEXT_FEATURES"]

NODE_FEATURES = 5  # v_act (3), onehot(free, grasped) (2)
GRASP_CONTEXT_FEATURES = 7  # q_i - c (3), |q_i - c| (1), a_{k+1} (3): with MeshPriorConfig.grasp_context
EDGE_FEATURES = 7  # q_i - q_j (3), |q_i - q_j| (1), u_i - u_j (2), |u_i - u_j| (1)


# ------------------------------------------------------------------------------------------------
#                                      Config
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MeshPriorConfig:
    hidden: int = 128  # latent width of nodes and edges (paper / MeshGraphNets)
    blocks: int = 15  # message-passing blocks, separate weights (paper / MeshGraphNets)
    mlp_layers: int = 2  # hidden layers per MLP, MeshGraphNets' convention: widths [hidden] * mlp_layers + [out]
    # Training noise on the current positions of free vertices, in metres. It must be of the order of the model's
    # own one-step error (millimetres at 0.08 s frames: results/cpu), or a rollout meets inputs as wrong as its own
    # predictions that training never showed it and runs away: at 2e-4 (this default before) the prior's 35-step
    # rollouts on the 10 x 10 cloth flew off (per-step MSE 2.0e-1 m^2 at step 35), at 2e-3 they stayed near the
    # data (1.2e-2). On the 40 x 40 mesh 1e-3 is ~16 % of the 6.25 mm spacing (edge vectors stay readable);
    # configs/cpu.toml uses 2e-3 on its 27.8 mm spacing.
    noise_std: float = 1e-3
    noise_gamma: float = 0.1  # target keeps (1 - gamma) of the noise (MeshGraphNets)
    max_accumulations: int = 1_000_000  # online normalizer stops after this many batches (MeshGraphNets)
    # Not the paper's: every node also sees where the gripper is and where it goes (module docstring). On the 10 x 10
    # cloth (6 x 64 prior, 10 training minutes) it cut the 15-step validation rollout error from 0.56 x Hold-still to
    # 0.23 x (docs/prior-features.md); off, the features are exactly the paper's.
    grasp_context: bool = False

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.blocks < 0 or self.mlp_layers < 1:
            raise ValueError(f"mesh prior needs hidden > 0, blocks >= 0, mlp_layers >= 1; got {self}")
        if self.noise_std < 0 or not 0.0 <= self.noise_gamma <= 1.0:
            raise ValueError(f"mesh prior needs noise_std >= 0 and noise_gamma in [0, 1]; got {self}")
        if self.max_accumulations < 0:
            raise ValueError(f"mesh prior max_accumulations must be >= 0, got {self.max_accumulations}")


MESH_PRIOR_SIZES: dict[str, MeshPriorConfig] = {
    "tiny": MeshPriorConfig(hidden=32, blocks=2, mlp_layers=1),  # tests and smoke runs
    "small": MeshPriorConfig(hidden=64, blocks=8),
    "paper": MeshPriorConfig(),  # 15 x 128
}


# ------------------------------------------------------------------------------------------------
#                                      Features (the one place they are built)
# ------------------------------------------------------------------------------------------------

def mesh_features(graph: MeshGraph, q_prev: torch.Tensor, q_cur: torch.Tensor, action_next: torch.Tensor,
                  grasp_mask: torch.Tensor, grasp_context: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw (unnormalized) node (B, N, 5) and edge (B, 2E, 7) features of the paper's equations; with
    `grasp_context` the nodes are (B, N, 5 + 7), the gripper context g_i appended."""
    grasped = grasp_mask.unsqueeze(-1)  # (B, N, 1) bool
    velocity = q_cur - q_prev  # (B, N, 3)
    action = action_next.unsqueeze(1).to(velocity.dtype)  # (B, 1, 3)
    v_act = torch.where(grasped, action, velocity)  # (B, N, 3)
    node_type = torch.cat([~grasped, grasped], dim=-1).to(velocity.dtype)  # (B, N, 2) onehot(free, grasped)
    node_parts = [v_act, node_type]
    if grasp_context:
        weight = grasped.to(q_cur.dtype)  # (B, N, 1)
        count = weight.sum(1, keepdim=True)  # (B, 1, 1)
        centroid = (q_cur * weight).sum(1, keepdim=True) / count.clamp_min(1.0)  # (B, 1, 3)
        to_grasp = (q_cur - centroid) * (count > 0).to(q_cur.dtype)  # (B, N, 3); zero with nothing grasped
        node_parts += [to_grasp, to_grasp.norm(dim=-1, keepdim=True), action.expand_as(to_grasp)]
    nodes = torch.cat(node_parts, dim=-1)  # (B, N, 5) or (B, N, 12)

    rel_q = q_cur.index_select(1, graph.senders) - q_cur.index_select(1, graph.receivers)  # (B, 2E, 3)
    rel_u = graph.uv.index_select(0, graph.senders) - graph.uv.index_select(0, graph.receivers)  # (2E, 2)
    rel_u = rel_u.to(rel_q.dtype).expand(rel_q.shape[0], -1, -1)  # (B, 2E, 2)
    edges = torch.cat([rel_q, rel_q.norm(dim=-1, keepdim=True), rel_u, rel_u.norm(dim=-1, keepdim=True)], dim=-1)
    return nodes, edges  # (B, 2E, 7)


# ------------------------------------------------------------------------------------------------
#                                      Building blocks
# ------------------------------------------------------------------------------------------------

class MLP(nn.Sequential):
    """MeshGraphNets MLP: Linear-ReLU x hidden_layers, a last Linear, optionally LayerNorm."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, hidden_layers: int, layer_norm: bool) -> None:
        widths = [in_dim] + [hidden] * hidden_layers + [out_dim]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU())
        if layer_norm:
            layers.append(nn.LayerNorm(out_dim))
        super().__init__(*layers)


class GraphNetBlock(nn.Module):
    """One residual MeshGraphNets block: edges see (edge, sender, receiver), nodes see (node, sum of incoming edges).

    The edge MLP's first Linear acts on concat(e, h_s, h_r); we split its weight so the sender and receiver
    projections run on N node rows and are then gathered, instead of running on 2 x 2E gathered rows.
    """

    def __init__(self, hidden: int, mlp_layers: int) -> None:
        super().__init__()
        self.hidden = hidden
        # edge MLP = edge_first (on concat(e, h_s, h_r)) -> ReLU -> the remaining layers + LayerNorm
        self.edge_first = nn.Linear(3 * hidden, hidden)
        self.edge_rest = nn.Sequential(nn.ReLU(), MLP(hidden, hidden, hidden, mlp_layers - 1, layer_norm=True))
        self.node_mlp = MLP(2 * hidden, hidden, hidden, mlp_layers, layer_norm=True)

    def edge_update(self, nodes: torch.Tensor, edges: torch.Tensor, graph: MeshGraph) -> torch.Tensor:
        w_edge, w_send, w_recv = self.edge_first.weight.split(self.hidden, dim=1)
        x = (F.linear(edges, w_edge, self.edge_first.bias)  # (B, 2E, D)
             + graph.gather_senders(F.linear(nodes, w_send))  # N-row projection, then gather
             + graph.gather_receivers(F.linear(nodes, w_recv)))
        return self.edge_rest(x)  # (B, 2E, D)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, graph: MeshGraph) -> tuple[torch.Tensor, torch.Tensor]:
        new_edges = self.edge_update(nodes, edges, graph)  # (B, 2E, D)
        incoming = graph.sum_incoming(new_edges)  # (B, N, D) sum over each vertex's incoming edges
        new_nodes = self.node_mlp(torch.cat([nodes.to(incoming.dtype), incoming], dim=-1))  # (B, N, D)
        return nodes + new_nodes, edges + new_edges


# ------------------------------------------------------------------------------------------------
#                                      Mesh prior
# ------------------------------------------------------------------------------------------------

class MeshPriorGNN(nn.Module):
    def __init__(self, config: MeshPriorConfig, graph: MeshGraph) -> None:
        super().__init__()
        self.config = config
        self.graph = graph
        d, layers = config.hidden, config.mlp_layers
        acc = config.max_accumulations
        # v_act mixes two quantities (free-vertex velocity, commanded action); each gets its own statistics.
        self.velocity_normalizer = Normalizer(3, acc)
        self.action_normalizer = Normalizer(3, acc)
        self.edge_normalizer = Normalizer(EDGE_FEATURES, acc)
        self.target_normalizer = Normalizer(3, acc)
        if config.grasp_context:  # only then: a paper-feature checkpoint's state dict stays as it was
            self.grasp_context_normalizer = Normalizer(GRASP_CONTEXT_FEATURES, acc)  # online, like the edges

        node_features = NODE_FEATURES + (GRASP_CONTEXT_FEATURES if config.grasp_context else 0)
        self.node_encoder = MLP(node_features, d, d, layers, layer_norm=True)
        self.edge_encoder = MLP(EDGE_FEATURES, d, d, layers, layer_norm=True)
        self.processor = nn.ModuleList([GraphNetBlock(d, layers) for _ in range(config.blocks)])
        self.decoder = MLP(d, d, 3, layers, layer_norm=False)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """Sonnet's default, which MeshGraphNets trains with: truncated normal std 1/sqrt(fan_in), zero bias."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                std = 1.0 / math.sqrt(module.in_features)
                nn.init.trunc_normal_(module.weight, std=std, a=-2 * std, b=2 * std)
                nn.init.zeros_(module.bias)

    @property
    def template_hash(self) -> str:
        return self.graph.template_hash

    # --------------------------------------------------------------------------------------------
    #                                  Normalizers
    # --------------------------------------------------------------------------------------------

    def fit_normalizers(self, stats) -> None:
        """Node and target statistics from the training split's NormStats (dataset/stats.py); freezes them.

        Edge features are not in NormStats; the edge normalizer keeps accumulating online during training
        (each batch already holds B x 2E edges, so it is exact after the first few steps).
        """
        self.velocity_normalizer.set_stats(stats.velocity_mean, stats.velocity_std, stats.velocity_count)
        self.action_normalizer.set_stats(stats.action_mean, stats.action_std, stats.action_count)
        self.target_normalizer.set_stats(stats.accel_mean, stats.accel_std, stats.accel_count)

    def normalizer_state(self) -> dict:
        state = {"velocity": self.velocity_normalizer.stats(), "action": self.action_normalizer.stats(),
                 "edge": self.edge_normalizer.stats(), "target": self.target_normalizer.stats()}
        if self.config.grasp_context:
            state["grasp_context"] = self.grasp_context_normalizer.stats()
        return state

    # --------------------------------------------------------------------------------------------
    #                                  Network
    # --------------------------------------------------------------------------------------------

    def forward(self, q_prev: torch.Tensor, q_cur: torch.Tensor, action_next: torch.Tensor,
                grasp_mask: torch.Tensor, accumulate: bool = False) -> torch.Tensor:
        """Normalized accelerations (B, N, 3) from q_{k-1}, q_k (B, N, 3), a_{k+1} (B, 3), M (B, N) bool."""
        self._check_state(q_prev, q_cur, action_next, grasp_mask)
        nodes, edges = mesh_features(self.graph, q_prev.float(), q_cur.float(), action_next.float(), grasp_mask,
                                     self.config.grasp_context)
        grasped = grasp_mask.unsqueeze(-1)  # (B, N, 1)
        v_act = nodes[..., :3]  # (B, N, 3)
        if accumulate:
            self.velocity_normalizer.accumulate(v_act, weight=~grasp_mask)
            self.action_normalizer.accumulate(action_next)
        v_act = torch.where(grasped, self.action_normalizer(v_act), self.velocity_normalizer(v_act))
        parts = [v_act, nodes[..., 3:NODE_FEATURES]]
        if self.config.grasp_context:
            parts.append(self.grasp_context_normalizer(nodes[..., NODE_FEATURES:], accumulate=accumulate))
        nodes = torch.cat(parts, dim=-1)  # (B, N, 5) or (B, N, 12)
        edges = self.edge_normalizer(edges, accumulate=accumulate)  # (B, 2E, 7)

        h_nodes = self.node_encoder(nodes)  # (B, N, D)
        h_edges = self.edge_encoder(edges)  # (B, 2E, D)
        for block in self.processor:
            h_nodes, h_edges = block(h_nodes, h_edges, self.graph)
        return self.decoder(h_nodes)  # (B, N, 3)

    # --------------------------------------------------------------------------------------------
    #                                  Constrained prediction
    # --------------------------------------------------------------------------------------------

    def step(self, q_prev: torch.Tensor, q_cur: torch.Tensor, action_next: torch.Tensor,
             grasp_mask: torch.Tensor) -> torch.Tensor:
        """q_{k+1} (B, N, 3): integrated free vertices, grasped vertices exactly q_k + a_{k+1}."""
        accel_normalized = self(q_prev, q_cur, action_next, grasp_mask)  # (B, N, 3)
        with torch.autocast(q_cur.device.type, enabled=False):  # integrate in float32, never bf16
            q_prev, q_cur = q_prev.float(), q_cur.float()
            accel = self.target_normalizer.inverse(accel_normalized.float())  # (B, N, 3)
            q_tilde = 2.0 * q_cur - q_prev + accel
            commanded = q_cur + action_next.float().unsqueeze(1)  # (B, N, 3)
            return torch.where(grasp_mask.unsqueeze(-1), commanded, q_tilde)

    def rollout(self, hist: torch.Tensor, actions: torch.Tensor, grasp_mask: torch.Tensor) -> torch.Tensor:
        """Prior displacements P^G (B, H, N, 3) of the H-step constrained rollout from (hist[:, -2], hist[:, -1])."""
        if hist.dim() != 4 or hist.shape[1] < 2:
            raise ValueError(f"rollout needs hist (B, K >= 2, N, 3), got shape {tuple(hist.shape)}")
        if actions.dim() != 3 or actions.shape[0] != hist.shape[0] or actions.shape[-1] != 3:
            raise ValueError(f"rollout needs actions (B, H, 3) with B = {hist.shape[0]}, got {tuple(actions.shape)}")
        q_prev, q_cur = hist[:, -2].float(), hist[:, -1].float()  # (B, N, 3)
        disps = []
        for h in range(actions.shape[1]):
            q_next = self.step(q_prev, q_cur, actions[:, h], grasp_mask)
            disps.append(q_next - q_cur)
            q_prev, q_cur = q_cur, q_next
        return torch.stack(disps, dim=1)  # (B, H, N, 3)

    # --------------------------------------------------------------------------------------------
    #                                  Training loss
    # --------------------------------------------------------------------------------------------

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Single-step normalized acceleration MSE over free vertices (paper's L_prior), with MGN training noise;
        metrics are detached 0-d tensors (no host sync inside a training step)."""
        for key in ("hist", "future", "actions", "grasp_mask"):
            if key not in batch:
                raise ValueError(f"mesh prior loss needs batch[{key!r}]")
        hist, grasp_mask = batch["hist"], batch["grasp_mask"]
        if hist.dim() != 4 or hist.shape[1] < 2:
            raise ValueError(f"mesh prior loss needs hist (B, K >= 2, N, 3), got shape {tuple(hist.shape)}")
        q_prev, q_cur = hist[:, -2].float(), hist[:, -1].float()  # (B, N, 3)
        q_next = batch["future"][:, 0].float()  # (B, N, 3)
        action_next = batch["actions"][:, 0].float()  # (B, 3)
        free = (~grasp_mask).unsqueeze(-1).float()  # (B, N, 1)

        if self.training and self.config.noise_std > 0:
            noise = torch.randn_like(q_cur) * (self.config.noise_std * free)  # free vertices only
            q_cur = q_cur + noise
            q_next = q_next + (1.0 - self.config.noise_gamma) * noise
        target = q_next - 2.0 * q_cur + q_prev  # (B, N, 3) physical acceleration (per frame^2)
        target_normalized = self.target_normalizer(target, accumulate=self.training, weight=free.squeeze(-1))

        pred = self(q_prev, q_cur, action_next, grasp_mask, accumulate=self.training).float()  # (B, N, 3)
        sq_err = ((pred - target_normalized) ** 2).sum(-1)  # (B, N)
        free_count = free.squeeze(-1).sum(-1).clamp_min(1.0)  # (B,)
        loss = ((sq_err * free.squeeze(-1)).sum(-1) / free_count).mean()

        with torch.no_grad():  # one-step position RMSE of free vertices (metres): the model beside two floors
            def rmse(err: torch.Tensor) -> torch.Tensor:  # (B, N, 3) -> ()
                return (((err**2).sum(-1) * free.squeeze(-1)).sum() / (3.0 * free_count.sum())).sqrt()

            clean_next = batch["future"][:, 0].float()
            clean_cur = hist[:, -1].float()
            metrics = {
                "loss": loss.detach(),
                "step_rmse_m": rmse((pred - target_normalized) * self.target_normalizer.std),
                "hold_step_rmse_m": rmse(clean_next - clean_cur),                   # free vertices stay put
                "cv_step_rmse_m": rmse(clean_next - 2.0 * clean_cur + q_prev),     # constant velocity
            }
        return loss, metrics

    def _check_state(self, q_prev: torch.Tensor, q_cur: torch.Tensor, action_next: torch.Tensor,
                     grasp_mask: torch.Tensor) -> None:
        n = self.graph.num_vertices
        if q_cur.dim() != 3 or q_cur.shape[1:] != (n, 3) or q_prev.shape != q_cur.shape:
            raise ValueError(f"mesh prior expects q_prev, q_cur (B, {n}, 3), got {tuple(q_prev.shape)} "
                             f"and {tuple(q_cur.shape)}")
        b = q_cur.shape[0]
        if action_next.shape != (b, 3):
            raise ValueError(f"mesh prior expects action_next ({b}, 3), got {tuple(action_next.shape)}")
        if grasp_mask.shape != (b, n) or grasp_mask.dtype != torch.bool:
            raise ValueError(f"mesh prior expects a bool grasp_mask ({b}, {n}), got {grasp_mask.dtype} "
                             f"{tuple(grasp_mask.shape)}")
