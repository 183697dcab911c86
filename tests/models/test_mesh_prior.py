import dataclasses

import numpy as np
import pytest
import torch

from clothsim.template import Template, edges_from_faces, grid_template
from dataset.stats import NormStats
from models.graph import MeshGraph
from models.mesh_prior import (
    GRASP_CONTEXT_FEATURES,
    MESH_PRIOR_SIZES,
    NODE_FEATURES,
    GraphNetBlock,
    MeshPriorConfig,
    MeshPriorGNN,
    mesh_features,
)

TINY = MESH_PRIOR_SIZES["tiny"]


def two_triangle_graph() -> MeshGraph:
    rest = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], np.float32)
    uv = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0], [2.0, 1.0]], np.float32)  # uv != rest xz on purpose
    faces = np.array([[0, 2, 1], [1, 2, 3]])
    return MeshGraph.from_template(Template(rest, uv, faces, edges_from_faces(faces)))


def window_batch(graph: MeshGraph, batch: int, seed: int) -> dict[str, torch.Tensor]:
    """Smooth, vertex- and window-dependent motion on a small grid, with one grasped vertex per window."""
    g = torch.Generator().manual_seed(seed)
    n, t = graph.num_vertices, torch.arange(8, dtype=torch.float32)  # K + H frames
    rest = graph.rest_positions  # (N, 3)
    phase = torch.rand(batch, 1, n, 1, generator=g) * 6.0  # (B, 1, N, 1)
    amp = 0.002 * (1.0 + torch.rand(batch, 1, 1, 3, generator=g))
    wave = amp * torch.sin(0.7 * t[None, :, None, None] + phase + 40.0 * rest[None, None, :, :1])  # (B, T, N, 3)
    positions = rest + wave
    actions = (torch.rand(batch, 1, 3, generator=g) - 0.5) * 0.01  # (B, 1, 3), constant per window
    grasp_mask = torch.zeros(batch, n, dtype=torch.bool)
    grasp_mask[torch.arange(batch), torch.randint(0, n, (batch,), generator=g)] = True
    commanded = positions[:, :1] + torch.cumsum(actions.expand(-1, 8, -1), 1)[:, :, None] - actions[:, :, None]
    positions = torch.where(grasp_mask[:, None, :, None], commanded, positions)
    return {"hist": positions[:, :3], "future": positions[:, 3:], "actions": actions.expand(-1, 5, -1).contiguous(),
            "grasp_mask": grasp_mask}


# ------------------------------------------------------------------------------------------------
#                                      Features
# ------------------------------------------------------------------------------------------------

def test_features_equal_the_paper_formulas_on_two_triangles():
    graph = two_triangle_graph()
    q_prev = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]])
    q_cur = q_prev + torch.tensor([[[0.1, 0.2, 0.3], [0.0, 0.5, 0.0], [0.0, 0.0, 0.0], [-0.2, 0.0, 0.1]]])
    action = torch.tensor([[0.05, 0.06, 0.07]])
    grasp = torch.tensor([[False, True, False, False]])
    nodes, edges = mesh_features(graph, q_prev, q_cur, action, grasp)

    expected_nodes = torch.tensor([[[0.1, 0.2, 0.3, 1, 0], [0.05, 0.06, 0.07, 0, 1],
                                    [0.0, 0.0, 0.0, 1, 0], [-0.2, 0.0, 0.1, 1, 0]]])
    torch.testing.assert_close(nodes, expected_nodes)
    assert edges.shape == (1, 10, 7)
    for k, (i, j) in enumerate(zip(graph.senders.tolist(), graph.receivers.tolist(), strict=True)):
        dq = q_cur[0, i] - q_cur[0, j]
        du = graph.uv[i] - graph.uv[j]
        expected = torch.cat([dq, dq.norm().view(1), du, du.norm().view(1)])
        torch.testing.assert_close(edges[0, k], expected)
    # the 0 -> 1 edge by hand: q_0 - q_1 = (0.1 - 1, 0.2 - 0.5, 0.3), u_0 - u_1 = (-2, 0)
    k01 = [k for k, (i, j) in enumerate(graph.edge_index.T.tolist()) if (i, j) == (0, 1)][0]
    torch.testing.assert_close(edges[0, k01], torch.tensor([-0.9, -0.3, 0.3, 0.99**0.5, -2.0, 0.0, 2.0]))


def test_grasp_context_appends_the_gripper_to_every_node():
    graph = two_triangle_graph()
    g = torch.Generator().manual_seed(3)
    q_prev, q_cur = torch.rand(2, 4, 3, generator=g), torch.rand(2, 4, 3, generator=g)
    action = torch.tensor([[0.05, 0.06, 0.07], [-0.01, 0.02, 0.0]])
    grasp = torch.tensor([[False, True, False, True], [False, False, False, False]])
    paper_nodes, paper_edges = mesh_features(graph, q_prev, q_cur, action, grasp)
    nodes, edges = mesh_features(graph, q_prev, q_cur, action, grasp, grasp_context=True)

    assert nodes.shape == (2, 4, NODE_FEATURES + GRASP_CONTEXT_FEATURES)
    torch.testing.assert_close(nodes[..., :NODE_FEATURES], paper_nodes)  # the paper's features come first, unchanged
    torch.testing.assert_close(edges, paper_edges)
    centroid = (q_cur[0, 1] + q_cur[0, 3]) / 2  # the mean of the two grasped vertices
    for i in range(4):
        to_grasp = q_cur[0, i] - centroid
        torch.testing.assert_close(nodes[0, i, NODE_FEATURES:], torch.cat([to_grasp, to_grasp.norm().view(1), action[0]]))
    # nothing grasped: no gripper position to point at, the command is still seen everywhere
    context = nodes[1, :, NODE_FEATURES:]  # (N, 7): q_i - c (3), |q_i - c| (1), a_{k+1} (3)
    torch.testing.assert_close(context[:, :4], torch.zeros(4, 4))
    torch.testing.assert_close(context[:, 4:], action[1].expand(4, 3))


def test_grasp_context_is_its_own_normalizer_and_leaves_paper_models_as_they_were():
    graph = MeshGraph.from_template(grid_template(3, 3))
    paper = MeshPriorGNN(TINY, graph)
    context = MeshPriorGNN(dataclasses.replace(TINY, grasp_context=True), graph)
    assert not any("grasp_context" in k for k in paper.state_dict()) and "grasp_context" not in paper.normalizer_state()
    extra = set(context.state_dict()) - set(paper.state_dict())
    assert extra and all(k.startswith("grasp_context_normalizer.") for k in extra)
    assert context.node_encoder[0].in_features == NODE_FEATURES + GRASP_CONTEXT_FEATURES
    context.train().loss(window_batch(graph, 2, seed=5))  # statistics accumulate online in training, like the edges
    assert context.normalizer_state()["grasp_context"]["count"] > 0


def test_concat_trick_equals_the_naive_edge_mlp():
    graph = two_triangle_graph()
    block = GraphNetBlock(hidden=8, mlp_layers=2)
    nodes, edges = torch.randn(2, 4, 8), torch.randn(2, 10, 8)
    naive_in = torch.cat([edges, nodes[:, graph.senders], nodes[:, graph.receivers]], dim=-1)
    naive = block.edge_rest(block.edge_first(naive_in))
    torch.testing.assert_close(block.edge_update(nodes, edges, graph), naive)
    new_nodes, new_edges = block(nodes, edges, graph)
    incoming = torch.stack([naive[:, graph.receivers == i].sum(1) for i in range(4)], dim=1)  # sum over receivers
    torch.testing.assert_close(new_nodes, nodes + block.node_mlp(torch.cat([nodes, incoming], -1)))
    torch.testing.assert_close(new_edges, edges + naive)


# ------------------------------------------------------------------------------------------------
#                                      Constrained prediction
# ------------------------------------------------------------------------------------------------

def test_grasped_vertices_are_overwritten_exactly():
    graph = MeshGraph.from_template(grid_template(4, 4))
    model = MeshPriorGNN(TINY, graph)
    batch = window_batch(graph, 3, seed=1)
    q_prev, q_cur, action = batch["hist"][:, -2], batch["hist"][:, -1], batch["actions"][:, 0]
    q_next = model.step(q_prev, q_cur, action, batch["grasp_mask"])
    m = batch["grasp_mask"]
    assert torch.equal(q_next[m], (q_cur + action[:, None])[m])
    assert not torch.equal(q_next[~m], (2 * q_cur - q_prev)[~m])  # the network does move free vertices


def test_zero_acceleration_model_rolls_out_constant_velocity():
    graph = MeshGraph.from_template(grid_template(4, 3))
    model = MeshPriorGNN(TINY, graph)
    last = model.decoder[-1]
    torch.nn.init.zeros_(last.weight), torch.nn.init.zeros_(last.bias)
    model.target_normalizer.set_stats([0.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    batch = window_batch(graph, 2, seed=2)
    hist, actions, m = batch["hist"], batch["actions"], batch["grasp_mask"]
    with torch.no_grad():
        disp = model.rollout(hist, actions, m)
    assert disp.shape == (2, 5, graph.num_vertices, 3)
    velocity = hist[:, -1] - hist[:, -2]  # (B, N, 3)
    free = ~m
    for h in range(5):
        torch.testing.assert_close(disp[:, h][free], velocity[free], rtol=0, atol=1e-7)
        torch.testing.assert_close(disp[:, h][m], actions[:, h], rtol=0, atol=1e-7)


def test_rollout_under_bf16_autocast_keeps_float32_and_exact_grasp():
    graph = MeshGraph.from_template(grid_template(3, 3))
    model = MeshPriorGNN(TINY, graph).eval()
    batch = window_batch(graph, 2, seed=3)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        disp = model.rollout(batch["hist"], batch["actions"], batch["grasp_mask"])
    assert disp.dtype == torch.float32 and torch.isfinite(disp).all()
    q, m = batch["hist"][:, -1], batch["grasp_mask"]
    for h in range(5):  # positions rebuilt step by step hit the command exactly
        q_next = q + disp[:, h]
        assert torch.allclose(q_next[m], (q + batch["actions"][:, h, None])[m], atol=1e-9)
        q = q_next


def test_bad_inputs_raise_value_errors():
    graph = MeshGraph.from_template(grid_template(3, 3))
    model = MeshPriorGNN(TINY, graph)
    batch = window_batch(graph, 2, seed=4)
    with pytest.raises(ValueError, match="bool grasp_mask"):
        model.step(batch["hist"][:, 0], batch["hist"][:, 1], batch["actions"][:, 0], batch["grasp_mask"].float())
    with pytest.raises(ValueError, match=r"\(B, 9, 3\)"):
        model.step(batch["hist"][:, 0, :4], batch["hist"][:, 1, :4], batch["actions"][:, 0], batch["grasp_mask"])
    with pytest.raises(ValueError, match="noise_gamma"):
        MeshPriorConfig(noise_gamma=2.0)


# ------------------------------------------------------------------------------------------------
#                                      Training
# ------------------------------------------------------------------------------------------------

def test_loss_applies_mgn_noise_to_free_vertices_with_corrected_target():
    graph = MeshGraph.from_template(grid_template(3, 3))
    config = dataclasses.replace(TINY, noise_std=1e-3, noise_gamma=0.1)
    model = MeshPriorGNN(config, graph)
    for norm in (model.velocity_normalizer, model.action_normalizer, model.target_normalizer):
        norm.set_stats([0.0, 0.0, 0.0], [1e-3, 1e-3, 1e-3])
    model.edge_normalizer.set_stats([0.0] * 7, [0.01] * 7)
    batch = window_batch(graph, 2, seed=5)
    torch.manual_seed(7)
    loss, metrics = model.loss(batch)

    torch.manual_seed(7)
    q_prev, q_cur, q_next = batch["hist"][:, -2], batch["hist"][:, -1], batch["future"][:, 0]
    free = (~batch["grasp_mask"]).float()[..., None]
    noise = torch.randn_like(q_cur) * 1e-3 * free
    target = (q_next + 0.9 * noise) - 2 * (q_cur + noise) + q_prev
    with torch.no_grad():
        pred = model(q_prev, q_cur + noise, batch["actions"][:, 0], batch["grasp_mask"])
    per_window = (((pred - target / 1e-3) ** 2).sum(-1) * free[..., 0]).sum(-1) / free[..., 0].sum(-1)
    torch.testing.assert_close(loss.detach(), per_window.mean())
    assert float(metrics["loss"]) == pytest.approx(loss.item()) and float(metrics["step_rmse_m"]) > 0
    assert all(torch.is_tensor(v) and v.ndim == 0 and not v.requires_grad for v in metrics.values())  # no host sync


def test_fit_normalizers_from_dataset_stats():
    graph = MeshGraph.from_template(grid_template(3, 3))
    model = MeshPriorGNN(TINY, graph)
    v = np.array([0.001, 0.002, 0.003])
    stats = NormStats(velocity_mean=-v, velocity_std=v, accel_mean=-v / 10, accel_std=v / 10, disp_mean=v,
                      disp_std=v, action_mean=v * 2, action_std=v * 3, velocity_count=5, accel_count=6,
                      disp_count=7, action_count=8)
    model.fit_normalizers(stats)
    state = model.normalizer_state()
    np.testing.assert_allclose(state["velocity"]["std"], v, rtol=1e-6)
    np.testing.assert_allclose(state["action"]["mean"], 2 * v, rtol=1e-6)
    np.testing.assert_allclose(state["target"]["std"], v / 10, rtol=1e-6)
    assert state["target"]["frozen"] and not state["edge"]["frozen"]
    model.train().loss(window_batch(graph, 2, seed=6))  # edges still accumulate online, node stats stay put
    assert model.normalizer_state()["edge"]["count"] > 0
    np.testing.assert_allclose(model.normalizer_state()["velocity"]["mean"], -v, rtol=1e-6)


@pytest.mark.parametrize("grasp_context", [False, True])
def test_small_model_overfits_a_handful_of_windows(grasp_context):
    torch.manual_seed(0)
    graph = MeshGraph.from_template(grid_template(4, 4))
    model = MeshPriorGNN(dataclasses.replace(TINY, noise_std=0.0, grasp_context=grasp_context), graph).train()
    batch = window_batch(graph, 6, seed=8)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss, _ = model.loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.1 * np.mean(losses[:3]), (losses[:3], losses[-10:])


def test_eval_loss_is_noise_free_and_leaves_statistics_alone():
    graph = MeshGraph.from_template(grid_template(3, 3))
    model = MeshPriorGNN(dataclasses.replace(TINY, noise_std=1e-3), graph)
    batch = window_batch(graph, 2, seed=9)
    model.train().loss(batch)  # accumulates once
    before = model.normalizer_state()
    model.eval()
    with torch.no_grad():
        first, second = model.loss(batch)[0], model.loss(batch)[0]
    assert torch.equal(first, second) and model.normalizer_state() == before
