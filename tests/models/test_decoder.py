import pytest
import torch

from clothsim.template import grid_template
from models.decoder import (
    commanded_positions,
    compose,
    integrate_displacements,
    prior_positions,
    topology_smooth,
)
from models.graph import MeshGraph

B, H = 2, 5


@pytest.fixture(scope="module")
def graph() -> MeshGraph:
    return MeshGraph.from_template(grid_template(4, 3, spacing=0.00625))


def window(graph: MeshGraph, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = graph.num_vertices
    q_t = graph.rest_positions + 0.01 * torch.randn(B, n, 3, generator=g)  # (B, N, 3)
    prior_disp = 0.003 * torch.randn(B, H, n, 3, generator=g)
    residual = 0.001 * torch.randn(B, H, n, 3, generator=g)
    actions = 0.01 * torch.randn(B, H, 3, generator=g)
    grasp_mask = torch.zeros(B, n, dtype=torch.bool)
    grasp_mask[0, [0, 5]] = True
    grasp_mask[1, 7] = True
    return q_t, prior_disp, residual, actions, grasp_mask


def reference_compose(q_t, prior_disp, residual, actions, grasp_mask, gamma, lam, graph):
    """The paper's equations written densely with float masks and an (N, N) matrix D^-1 W."""
    m = grasp_mask.float()[:, None, :, None]  # (B, 1, N, 1)
    f = 1.0 - m
    a = actions[:, :, None, :]  # (B, H, 1, 3)
    dq_raw = f * (prior_disp + gamma * residual) + m * a
    q_raw = q_t[:, None] + torch.cumsum(dq_raw, dim=1)
    q_prior = q_t[:, None] + torch.cumsum(f * prior_disp + m * a, dim=1)
    e_raw = q_raw - q_prior
    w = graph.adjacency_dense()
    d_inv_w = w / w.sum(1, keepdim=True)
    e_topo = f * ((1 - lam) * e_raw + lam * torch.einsum("ij,bhjc->bhic", d_inv_w, e_raw))
    q_cmd = q_t[:, None] + torch.cumsum(a.expand_as(dq_raw), dim=1)
    return f * (q_prior + e_topo) + m * q_cmd


def test_compose_matches_dense_reference(graph):
    args = window(graph)
    for gamma, lam in [(1.0, 0.0), (0.5, 0.8), (1.0, 0.8), (2.0, 1.0)]:
        out = compose(*args, gamma=gamma, lam=lam, graph=graph)
        assert out.shape == (B, H, graph.num_vertices, 3)
        torch.testing.assert_close(out, reference_compose(*args, gamma, lam, graph), rtol=1e-5, atol=1e-7)


def test_gamma_zero_reproduces_the_prior_exactly(graph):
    q_t, prior_disp, residual, actions, grasp_mask = window(graph, seed=1)
    expected = prior_positions(q_t, prior_disp, actions, grasp_mask)
    for lam in (0.0, 0.5, 1.0):
        out = compose(q_t, prior_disp, residual, actions, grasp_mask, gamma=0.0, lam=lam, graph=graph)
        assert torch.equal(out, expected)
    free = (~grasp_mask)[:, None].expand(-1, H, -1)  # (B, H, N): the prior's own trajectory q_t + sum p^G
    torch.testing.assert_close(expected[free], (q_t[:, None] + prior_disp.cumsum(1))[free], rtol=0, atol=1e-7)


def test_gamma_one_lambda_zero_is_the_unsmoothed_composition(graph):
    q_t, prior_disp, residual, actions, grasp_mask = window(graph, seed=2)
    out = compose(q_t, prior_disp, residual, actions, grasp_mask, gamma=1.0, lam=0.0, graph=graph)
    free = (~grasp_mask)[:, None].expand(-1, H, -1)  # (B, H, N)
    unsmoothed = q_t[:, None] + (prior_disp + residual).cumsum(1)
    torch.testing.assert_close(out[free], unsmoothed[free], rtol=0, atol=1e-7)


def test_grasped_vertices_follow_the_commanded_trajectory_for_any_gamma_lambda(graph):
    q_t, prior_disp, residual, actions, grasp_mask = window(graph, seed=3)
    cmd = commanded_positions(q_t, actions, grasp_mask)
    grasped = grasp_mask[:, None].expand(-1, H, -1)
    q = q_t
    for h in range(H):  # the simulator's rule, one float32 add per frame
        q = torch.where(grasp_mask[..., None], q + actions[:, h, None], q)
        assert torch.equal(cmd[:, h], q)
    for gamma in (0.0, 0.3, 1.0, 3.0):
        for lam in (0.0, 0.7, 1.0):
            out = compose(q_t, prior_disp, 100.0 * residual, actions, grasp_mask, gamma=gamma, lam=lam, graph=graph)
            assert torch.equal(out[grasped], cmd[grasped])


def test_jacobi_step_equals_dense_matrix_computation(graph):
    g = torch.Generator().manual_seed(4)
    e = torch.randn(B, H, graph.num_vertices, 3, generator=g)
    grasp_mask = torch.zeros(B, graph.num_vertices, dtype=torch.bool)
    grasp_mask[:, 3] = True
    w = graph.adjacency_dense()
    jacobi = 0.4 * torch.eye(graph.num_vertices) + 0.6 * w / w.sum(1, keepdim=True)  # (1 - lam) I + lam D^-1 W
    expected = torch.einsum("ij,bhjc->bhic", jacobi, e) * (~grasp_mask).float()[:, None, :, None]
    torch.testing.assert_close(topology_smooth(e, grasp_mask, 0.6, graph), expected)


def test_integrate_displacements_is_sequential(graph):
    q_t = torch.randn(1, graph.num_vertices, 3)
    disp = torch.randn(1, H, graph.num_vertices, 3)
    out = integrate_displacements(q_t, disp)
    assert torch.equal(out[:, 2], (q_t + disp[:, 0]) + disp[:, 1] + disp[:, 2])


def test_bad_arguments_raise(graph):
    q_t, prior_disp, residual, actions, grasp_mask = window(graph)
    with pytest.raises(ValueError, match="lambda"):
        compose(q_t, prior_disp, residual, actions, grasp_mask, gamma=1.0, lam=1.5, graph=graph)
    with pytest.raises(ValueError, match="gamma"):
        compose(q_t, prior_disp, residual, actions, grasp_mask, gamma=-1.0, lam=0.5, graph=graph)
    with pytest.raises(ValueError, match="residual"):
        compose(q_t, prior_disp, residual[:, :3], actions, grasp_mask, gamma=1.0, lam=0.5, graph=graph)


def test_neighbor_variation_matches_hand_computation_and_smoothing_lowers_it():
    from models.decoder import neighbor_variation

    graph = MeshGraph.from_template(grid_template(4, 4, 0.1))
    torch.manual_seed(0)
    e = torch.randn(2, 16, 3)
    mask = torch.zeros(2, 16, dtype=torch.bool)
    mask[:, 0] = True
    adj = graph.adjacency_dense().double()
    mean = (adj / adj.sum(1, keepdim=True)) @ e.double()  # (2, 16, 3)
    dev = (e.double() - mean).norm(dim=-1)[:, 1:]  # free vertices only
    torch.testing.assert_close(neighbor_variation(e, mask, graph).double(), dev.mean(1), rtol=1e-5, atol=1e-6)
    smoothed = topology_smooth(e[:, None], mask, 0.8, graph)[:, 0]
    assert (neighbor_variation(smoothed, mask, graph) < neighbor_variation(e, mask, graph)).all()
