import numpy as np
import pytest
import torch

from clothsim.template import Template, edges_from_faces, grid_template
from models.graph import MeshGraph


def two_triangles() -> Template:
    # 0 --- 1
    # |  /  |      faces (0, 2, 1) and (1, 2, 3); edges (0,1) (0,2) (1,2) (1,3) (2,3)
    # 2 --- 3
    rest = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], np.float32)
    faces = np.array([[0, 2, 1], [1, 2, 3]])
    return Template(rest, rest[:, [0, 2]].copy(), faces, edges_from_faces(faces))


def test_directed_edges_both_ways_and_degrees():
    template = two_triangles()
    graph = MeshGraph.from_template(template)
    assert graph.num_vertices == 4 and graph.num_edges == 10
    assert graph.edge_index.shape == (2, 10)
    pairs = set(zip(graph.senders.tolist(), graph.receivers.tolist(), strict=True))
    undirected = {(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)}
    assert pairs == undirected | {(j, i) for i, j in undirected}
    assert graph.degree.tolist() == [2.0, 3.0, 3.0, 2.0]
    assert graph.template_hash == template.template_hash()
    np.testing.assert_allclose(graph.rest_lengths.numpy(), template.rest_lengths)
    np.testing.assert_allclose(graph.rest_lengths.numpy(), [1.0, 1.0, np.sqrt(2.0), 1.0, 1.0], rtol=1e-6)


def test_neighbor_mean_equals_dense_row_normalized_adjacency():
    graph = MeshGraph.from_template(grid_template(5, 4, spacing=0.1))
    w = graph.adjacency_dense()
    assert torch.equal(w, w.T) and w.diagonal().sum() == 0
    d_inv_w = w / w.sum(1, keepdim=True)
    x = torch.randn(2, 3, graph.num_vertices, 3, generator=torch.Generator().manual_seed(0))  # (B, H, N, C)
    torch.testing.assert_close(graph.neighbor_mean(x), torch.einsum("ij,bhjc->bhic", d_inv_w, x))
    torch.testing.assert_close(graph.neighbor_mean(x[0, 0]), d_inv_w @ x[0, 0])  # no leading dims


def test_neighbor_mean_rejects_wrong_vertex_count():
    graph = MeshGraph.from_template(two_triangles())
    with pytest.raises(ValueError, match="4, C"):
        graph.neighbor_mean(torch.zeros(2, 5, 3))


def test_bad_edges_raise_clear_errors():
    t = two_triangles()
    with pytest.raises(ValueError, match="i < j"):
        MeshGraph(t.rest_positions, t.uv, t.faces, t.edges[:, ::-1], "x")
    with pytest.raises(ValueError, match="isolated"):
        rest = np.concatenate([t.rest_positions, [[5.0, 0.0, 5.0]]]).astype(np.float32)
        MeshGraph(rest, rest[:, [0, 2]], t.faces, t.edges, "x")


def test_graph_buffers_follow_module_moves_but_stay_out_of_state_dict():
    graph = MeshGraph.from_template(two_triangles())
    holder = torch.nn.Module()
    holder.graph = graph
    assert holder.state_dict() == {}
    assert holder.to(torch.float64).graph.senders.dtype == torch.int64


def test_edge_gathers_and_incoming_sums_match_scatter_references_with_gradients():
    """The atomic-free message passing equals index_select / index_add_ in value and gradient (float64 gradcheck),
    on a mesh with unequal degrees (the 5 x 4 grid: corners, sides, interior)."""
    graph = MeshGraph.from_template(grid_template(5, 4, spacing=0.1))
    n, m = graph.num_vertices, graph.num_edges
    assert graph.in_edges.shape == graph.out_edges.shape == (n, int(graph.degree.max()))
    assert torch.equal(graph.in_mask.sum((1, 2)), graph.degree) and torch.equal(graph.out_mask.sum((1, 2)), graph.degree)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, n, 3, generator=gen, dtype=torch.float64, requires_grad=True)  # (B, N, C)
    e = torch.randn(2, m, 3, generator=gen, dtype=torch.float64, requires_grad=True)  # (B, 2E, C)
    reference = torch.zeros(2, n, 3, dtype=torch.float64).index_add(1, graph.receivers, e)
    torch.testing.assert_close(graph.sum_incoming(e), reference)
    torch.testing.assert_close(graph.gather_senders(x), x.index_select(1, graph.senders))
    torch.testing.assert_close(graph.gather_receivers(x), x.index_select(1, graph.receivers))
    for fn, ref, arg in [(graph.sum_incoming, lambda t: torch.zeros_like(x).index_add(1, graph.receivers, t), e),
                         (graph.gather_senders, lambda t: t.index_select(1, graph.senders), x),
                         (graph.gather_receivers, lambda t: t.index_select(1, graph.receivers), x)]:
        assert torch.autograd.gradcheck(fn, (arg,))
        upstream = torch.randn(ref(arg).shape, generator=gen, dtype=torch.float64)
        (ours,) = torch.autograd.grad(fn(arg), arg, upstream)
        (theirs,) = torch.autograd.grad(ref(arg), arg, upstream)
        torch.testing.assert_close(ours, theirs)
