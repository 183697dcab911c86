"""bench/sample.py's model set-up: its accuracy column compares samples, so the benchmarked network must not be the
zero-output DiT of a fresh initialization."""

import torch

from bench import sample as bench_sample
from clothsim.template import grid_template
from models.graph import MeshGraph
from models.residual_dit import RESIDUAL_DIT_SIZES, ResidualDiT


def test_woken_model_moves_samples_away_from_their_noise():
    from bench.synthetic import synthetic_windows

    template = grid_template(10, 10)
    model = ResidualDiT(RESIDUAL_DIT_SIZES["S"], MeshGraph.from_template(template)).eval()
    batch = synthetic_windows(template, 2, torch.device("cpu"), 0)
    prior = torch.zeros(2, 5, template.num_vertices, 3)

    def sample():
        return model.sample(batch, prior, steps=2, generator=torch.Generator().manual_seed(7))

    fresh = sample()  # adaLN-Zero: the velocity is exactly 0, so the sample is its starting noise
    noise = fresh.clone()
    assert torch.equal(sample(), noise)
    bench_sample.wake_zero_init(model, seed=1)
    assert not any(bool((p == 0).all()) for p in model.parameters() if p.dim() > 1)
    woken = sample()
    grasped = batch["grasp_mask"][:, None, :, None].expand_as(woken)  # (B, H, N, 3)
    assert (woken - noise)[~grasped].abs().max() > 1e-3
    assert not woken[grasped].any()  # grasped vertices stay exactly 0
