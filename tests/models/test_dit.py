"""PatchDiT backbone: patching covers every vertex once, exact gather round trips, adaLN-Zero starts at zero."""

import pytest
import torch

from models.dit import (
    DIT_SIZES,
    DiTBlock,
    DiTConfig,
    PatchEmbed,
    build_patch_dit,
    build_patch_layout,
    farthest_point_sampling,
    slot_incidence,
    unpatchify,
)
from models.dit.patching import grid_patches


def grid_uv(nx: int, ny: int, spacing: float = 0.00625) -> torch.Tensor:
    u, v = torch.meshgrid(torch.arange(nx) * spacing, torch.arange(ny) * spacing, indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], dim=1).float()


def irregular_uv(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 2, generator=g) * 0.3


def assert_partition(layout, n: int) -> None:
    covered = layout.index[layout.valid]
    assert torch.equal(torch.sort(covered).values, torch.arange(n))            # every vertex exactly once
    flat = layout.index.flatten()
    assert torch.equal(flat[layout.vertex_slot], torch.arange(n))              # slot table inverts the index table
    assert layout.valid.flatten()[layout.vertex_slot].all()


@pytest.mark.parametrize("nx,ny,size", [(40, 40, 5), (7, 5, 3), (4, 4, 2)])
def test_grid_patches_partition_vertices(nx, ny, size):
    uv = grid_uv(nx, ny)[torch.randperm(nx * ny, generator=torch.Generator().manual_seed(1))]  # any vertex order
    layout = build_patch_layout(uv, "auto", patch_size=size)
    assert layout.num_patches == -(-nx // size) * -(-ny // size)
    assert_partition(layout, nx * ny)
    # a full tile holds a size x size block of neighbouring grid vertices
    span = (uv[layout.index[0]].max(0).values - uv[layout.index[0]].min(0).values) / 0.00625
    assert torch.all(span.round() <= size - 1)


def test_fps_patches_partition_irregular_mesh():
    uv = irregular_uv(300)
    layout = build_patch_layout(uv, "auto", num_patches=20)                    # not a grid -> fps
    assert layout.num_patches == 20
    assert_partition(layout, 300)
    # nearest-centre assignment: every vertex is at least as close to its own patch centre as to any other centre
    centres = uv[farthest_point_sampling(uv, 20)]
    d = torch.cdist(uv, centres)
    owner = torch.empty(300, dtype=torch.long)
    owner[layout.index[layout.valid]] = torch.arange(20).unsqueeze(1).expand_as(layout.index)[layout.valid]
    assert torch.allclose(d[torch.arange(300), owner], d.min(1).values)


def test_fps_on_grid_and_bad_requests():
    assert_partition(build_patch_layout(grid_uv(10, 10), "fps", num_patches=9), 100)
    with pytest.raises(ValueError, match="regular grid"):
        grid_patches(irregular_uv(50), 3)
    with pytest.raises(ValueError, match="unknown patching"):
        build_patch_layout(grid_uv(4, 4), "voronoi")
    with pytest.raises(ValueError, match="num_patches"):
        build_patch_layout(irregular_uv(10), "fps", num_patches=11)


def test_patch_embed_unpatchify_round_trip():
    layout = build_patch_layout(irregular_uv(57), "fps", num_patches=6)
    s = layout.patch_capacity
    embed = PatchEmbed(layout, in_channels=3, hidden_dim=4, frames_per_token=2)
    frames = torch.randn(2, 4, 57, 3)
    gathered = frames[:, :, embed.index] * embed.valid.unsqueeze(-1)           # what the embedding sees
    tokens = gathered.reshape(2, 2, 2, 6, s * 3).transpose(2, 3).reshape(2, 2, 6, -1)
    assert torch.equal(unpatchify(tokens, layout.vertex_slot, 2, s), frames)  # gather then scatter is the identity
    assert embed(frames).shape == (2, 2, 6, 4)


def test_unpatchify_gather_backward_equals_autograd_index():
    # The slot-incidence path (a gather in both directions) against autograd's own backward of the index, in
    # float64 and with padding slots (57 vertices in 6 fps patches), which must get exactly zero gradient.
    layout = build_patch_layout(irregular_uv(57), "fps", num_patches=6)
    s = layout.patch_capacity
    assert s * 6 > 57
    values = torch.randn(2, 1, 6, 3 * s * 2, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(2, 3, 57, 2, dtype=torch.float64)
    incidence = slot_incidence(layout.vertex_slot, 6 * s)
    plain = unpatchify(values, layout.vertex_slot, 3, s)
    gathered = unpatchify(values, layout.vertex_slot, 3, s, incidence)
    assert torch.equal(plain, gathered)
    (grad_plain,) = torch.autograd.grad((plain * weights).sum(), values)
    (grad_gather,) = torch.autograd.grad((gathered * weights).sum(), values)
    assert torch.equal(grad_plain, grad_gather)
    padding = ~layout.valid.reshape(-1)
    per_slot = grad_gather.reshape(2, 1, 6, 3, s, 2).permute(0, 1, 3, 2, 4, 5).reshape(2, 3, 6 * s, 2)
    assert per_slot[:, :, padding].abs().max() == 0
    assert torch.autograd.gradcheck(lambda v: unpatchify(v, layout.vertex_slot, 3, s, incidence), (values,))


@pytest.mark.parametrize("frames_per_token", [0, 1])
def test_adaln_zero_output_starts_at_zero_and_learns(frames_per_token):
    cfg = DiTConfig(hidden_dim=32, depth=2, num_heads=4, patch_size=2, frames_per_token=frames_per_token)
    net = build_patch_dit(cfg, grid_uv(4, 6), in_channels=4, out_channels=3, num_frames=8, out_frames=5,
                          time_scale=1000.0)
    frames, cond, t = torch.randn(3, 8, 24, 4), torch.randn(3, 5, 32), torch.rand(3)
    out = net(frames, cond, t)
    assert out.shape == (3, 5, 24, 3)
    assert torch.equal(out, torch.zeros_like(out))
    # each block is the identity at init (gates are zero)
    x = torch.randn(3, 7, 32)
    for block in net.blocks:
        assert isinstance(block, DiTBlock) and torch.equal(block(x, torch.randn(3, 32)), x)
    # ... but not a dead network: a few optimizer steps fit a target that depends on the inputs
    target = frames[:, -5:, :, :3].clone()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(25):
        loss = (net(frames, cond, t) - target).pow(2).mean()
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.7 * first


def test_size_registry_and_validation():
    assert set(DIT_SIZES) >= {"XS", "S", "B"}
    for cfg in DIT_SIZES.values():
        cfg.validate()
    with pytest.raises(ValueError, match="divisible"):
        DiTConfig(hidden_dim=30, num_heads=4).validate()
    with pytest.raises(ValueError, match="frames_per_token"):
        build_patch_dit(DiTConfig(hidden_dim=8, depth=1, num_heads=2, frames_per_token=3), grid_uv(4, 4), 4, 3, 8, 5)
