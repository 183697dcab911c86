"""DiT-DDPM baseline: UniClothDiff's settings, input features, learning, sampling under the grasp constraint."""

import json
from dataclasses import asdict, replace

import pytest
import torch

from clothsim.template import grid_template
from models.ddpm import DDPM_SIZES, DDPMConfig, DiTDDPM, window_frames
from models.decoder import commanded_positions, future_displacements, integrate_displacements
from models.diffusion import NoiseScheduleConfig, predict_eps
from models.dit import DIT_SIZES
from models.graph import MeshGraph

NX = 8   # 8 x 8 grid, 64 vertices: small enough for 2 CPU cores


@pytest.fixture(scope="module")
def graph() -> MeshGraph:
    return MeshGraph.from_template(grid_template(NX, NX))


def make_windows(batch: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """Synthetic windows: the cloth drifts with a per-window velocity while a sag grows away from the grasped corner;
    grasped vertex 0 moves exactly by the actions, as in the simulator."""
    g = torch.Generator().manual_seed(seed)
    rest = torch.tensor(grid_template(NX, NX).rest_positions)                           # (N, 3)
    n = rest.shape[0]
    velocity = torch.randn(batch, 1, 1, 3, generator=g) * 0.01                         # (B, 1, 1, 3)
    frames = torch.arange(8.0).reshape(1, 8, 1, 1)
    sag = torch.zeros(1, 1, n, 3)
    sag[..., 1] = -0.3 * (rest[:, 0] - rest[0, 0]).abs()
    positions = rest + 0.05 + velocity * frames + sag * (frames / 8) ** 2               # (B, 8, N, 3)
    grasp_mask = torch.zeros(batch, n, dtype=torch.bool)
    grasp_mask[:, 0] = True
    hist, future = positions[:, :3], positions[:, 3:]
    actions = future_displacements(hist, future)[:, :, 0]                               # (B, H, 3)
    return {"hist": hist, "future": future, "actions": actions, "grasp_mask": grasp_mask}


# ------------------------------------------------------------------------------------------------
#                                            Config
# ------------------------------------------------------------------------------------------------

def test_default_config_is_uniclothdiff():
    cfg = DDPMConfig()
    assert cfg.schedule == NoiseScheduleConfig(num_train_steps=1000, schedule="scaled_linear",
                                               beta_start=0.00085, beta_end=0.012)
    assert (cfg.disp_scale, cfg.action_scale) == (0.05, 0.02)
    assert (cfg.sampler, cfg.eta, cfg.sample_steps) == ("ddim", 0.0, 100)     # NFE 100 = Heun-50
    assert cfg.backbone.patching == "fps" and cfg.backbone.num_patches == 100
    json.dumps(asdict(cfg))                                                      # JSON/TOML-friendly


def test_sizes_match_the_backbone_sizes():
    assert DDPM_SIZES.keys() == DIT_SIZES.keys()
    for name, cfg in DDPM_SIZES.items():
        dit = DIT_SIZES[name]
        assert (cfg.backbone.hidden_dim, cfg.backbone.depth, cfg.backbone.num_heads) == \
            (dit.hidden_dim, dit.depth, dit.num_heads)
        assert cfg.backbone.frames_per_token == 1 and cfg.backbone.patching == "fps"
    assert DDPM_SIZES["B"] == DDPMConfig()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(sample_steps=1001), r"sampling steps must be in \[1, 1000\]"),
        (dict(sample_steps=0), "sampling steps"),
        (dict(sampler="euler"), "unknown ddpm sampler"),
        (dict(spacing="uniform"), "unknown ddpm timestep spacing"),
        (dict(eta=-0.1), "eta"),
        (dict(disp_scale=0.0), "disp_scale"),
        (dict(action_scale=-0.02), "action_scale"),
    ],
)
def test_bad_configs_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DDPMConfig(**kwargs)


@pytest.mark.parametrize(
    "schedule, message",
    [(dict(beta_start=-0.001), "betas must lie in"), (dict(schedule="quadratic"), "unknown noise schedule"),
     (dict(num_train_steps=50), r"\[1, 50\]")],
)
def test_bad_schedules_raise(schedule, message):
    with pytest.raises(ValueError, match=message):
        DDPMConfig(schedule=NoiseScheduleConfig(**schedule))


# ------------------------------------------------------------------------------------------------
#                                      Targets and features
# ------------------------------------------------------------------------------------------------

def test_targets_rebuild_the_future_by_cumulative_sum():
    batch = make_windows()
    disp = future_displacements(batch["hist"], batch["future"])
    rebuilt = integrate_displacements(batch["hist"][:, -1], disp)
    torch.testing.assert_close(rebuilt, batch["future"], atol=1e-6, rtol=0)
    # grasped rows of the targets are the actions (the window's own commanded motion)
    torch.testing.assert_close(disp[:, :, 0], batch["actions"])


def test_normalized_targets_are_scaled_by_5cm_and_clipped(graph):
    model = DiTDDPM(DDPM_SIZES["XS"], graph)
    disp = torch.tensor([[0.0, 0.025, -0.05], [0.2, -0.3, 0.01]])                  # (..., 3) metres
    assert model.normalize_targets(disp).tolist() == [pytest.approx(v) for v in ([0.0, 0.5, -1.0], [1.0, -1.0, 0.2])]


def test_frames_are_horizontally_translation_invariant_and_carry_mask_and_noise():
    batch = make_windows()
    cfg = DDPM_SIZES["XS"]
    x_t = torch.randn(4, 5, NX * NX, 3)
    frames = window_frames(batch["hist"], x_t, batch["grasp_mask"], cfg)
    assert frames.shape == (4, 8, NX * NX, 7)
    shifted = window_frames(batch["hist"] + torch.tensor([0.7, 0.0, -1.3]), x_t, batch["grasp_mask"], cfg)
    torch.testing.assert_close(shifted, frames, atol=1e-4, rtol=0)
    lifted = window_frames(batch["hist"] + torch.tensor([0.0, 0.2, 0.0]), x_t, batch["grasp_mask"], cfg)
    assert not torch.allclose(lifted, frames, atol=1e-2)                          # height above the ground matters
    assert torch.equal(frames[..., 6], batch["grasp_mask"][:, None].float().expand(4, 8, -1))
    assert torch.equal(frames[:, 3:, :, 3:6], x_t) and torch.all(frames[:, 3:, :, :3] == 0)
    velocity = (batch["hist"][:, 2] - batch["hist"][:, 1]) / cfg.disp_scale
    torch.testing.assert_close(frames[:, 2, :, 3:6], velocity)
    assert torch.all(frames[:, 0, :, 3:6] == 0)


# ------------------------------------------------------------------------------------------------
#                                            Learning
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_the_loss_falls_on_a_handful_of_windows(graph, prediction):
    torch.manual_seed(0)
    model = DiTDDPM(replace(DDPM_SIZES["XS"], prediction=prediction), graph)
    batch = make_windows()
    x0 = model.normalize_targets(future_displacements(batch["hist"], batch["future"]))

    def fixed_loss() -> float:       # same t and noise draws every time
        torch.manual_seed(123)
        with torch.no_grad():
            return sum(model.loss(batch)[0].item() for _ in range(4)) / 4

    before = fixed_loss()
    if prediction == "epsilon":
        assert before == pytest.approx(1.0, abs=0.1)                      # zero-initialized output: E[eps^2] = 1
    else:
        assert before == pytest.approx(x0.square().mean().item(), rel=1e-5)   # x0_hat = 0: zero motion
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(120):
        loss, metrics = model.loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert set(metrics) == {"loss", "target_clip_frac"} and float(metrics["target_clip_frac"]) == 0.0
    assert fixed_loss() < 0.25 * before


# ------------------------------------------------------------------------------------------------
#                                            Sampling
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def perturbed_model(graph) -> DiTDDPM:
    """An untrained model with non-zero output layers, so samples depend on the network."""
    torch.manual_seed(1)
    model = DiTDDPM(DDPM_SIZES["XS"], graph).eval()
    with torch.no_grad():
        for p in model.parameters():
            if p.abs().sum() == 0:
                p.normal_(0.0, 0.05)
    return model


def test_samples_have_shape_obey_the_grasp_constraint_and_reproduce(perturbed_model):
    batch = make_windows(batch=3)
    disp = perturbed_model.sample(batch, steps=10, generator=torch.Generator().manual_seed(5))
    assert disp.shape == (3, 5, NX * NX, 3) and torch.isfinite(disp).all()
    grasped = batch["grasp_mask"]
    assert torch.equal(disp[:, :, 0], batch["actions"])                         # exactly the commanded actions
    assert disp[:, :, ~grasped[0]].abs().max() <= 0.05 + 1e-7                   # clipped x0 -> |dq| <= 5 cm
    q_t = batch["hist"][:, -1]
    positions = integrate_displacements(q_t, disp)
    commanded = commanded_positions(q_t, batch["actions"], grasped)
    assert torch.equal(positions[:, :, 0], commanded[:, :, 0])                  # bit-exact on the trajectory
    again = perturbed_model.sample(batch, steps=10, generator=torch.Generator().manual_seed(5))
    assert torch.equal(disp, again)
    other = perturbed_model.sample(batch, steps=10, generator=torch.Generator().manual_seed(6))
    assert not torch.allclose(disp[:, :, 1:], other[:, :, 1:])


@pytest.mark.parametrize("steps, expected_nfe", [(None, 100), (7, 7)])
def test_steps_set_the_number_of_network_evaluations(perturbed_model, steps, expected_nfe):
    calls = []
    handle = perturbed_model.net.register_forward_hook(lambda *_: calls.append(1))
    try:
        perturbed_model.sample(make_windows(batch=1), steps=steps)
    finally:
        handle.remove()
    assert len(calls) == expected_nfe


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_an_exact_denoiser_samples_the_true_displacements(graph, sampler):
    """With the network replaced by the exact epsilon of the window's own target, sampling must return that
    target in metres: checks scaling, conditioning plumbing and un-normalization end to end."""
    model = DiTDDPM(replace(DDPM_SIZES["XS"], sampler=sampler), graph).eval()
    batch = make_windows(batch=2)
    truth = future_displacements(batch["hist"], batch["future"])                # (B, H, N, 3) metres
    x0 = model.normalize_targets(truth)

    def exact_eps(x_t, t, hist, actions, grasp_mask):
        assert torch.equal(hist, batch["hist"]) and torch.equal(grasp_mask, batch["grasp_mask"])
        return predict_eps(model.schedule, x_t, t, x0)

    model.forward = exact_eps
    disp = model.sample(batch, steps=20)
    torch.testing.assert_close(disp, truth, atol=2e-6, rtol=0)


def test_stochastic_ddpm_sampler_also_obeys_the_constraint(graph):
    model = DiTDDPM(replace(DDPM_SIZES["XS"], sampler="ddpm"), graph).eval()
    batch = make_windows(batch=2)
    disp = model.sample(batch, steps=5)
    assert torch.equal(disp[:, :, 0], batch["actions"]) and torch.isfinite(disp).all()


def test_bad_batches_and_step_counts_raise(perturbed_model):
    batch = make_windows(batch=2)
    with pytest.raises(ValueError, match=r"sampling steps must be in \[1, 1000\]"):
        perturbed_model.sample(batch, steps=1001)
    with pytest.raises(ValueError, match="batch\\['grasp_mask'\\]"):
        perturbed_model.sample({k: v for k, v in batch.items() if k != "grasp_mask"})
    with pytest.raises(ValueError, match="batch\\['hist'\\] must be"):
        perturbed_model.sample({**batch, "hist": batch["hist"][:, :, :10]})
    with pytest.raises(ValueError, match="future"):
        perturbed_model.loss({k: v for k, v in batch.items() if k != "future"})


# ------------------------------------------------------------------------------------------------
#                                    The target scale
# ------------------------------------------------------------------------------------------------

def test_targets_are_displacements_over_the_fixed_5cm_scale_clipped_to_one(graph):
    """UniClothDiff's targets, bit for bit: dQ / 0.05 m clipped to [-1, 1]; the scale is a constant, not saved."""
    model = DiTDDPM(DDPM_SIZES["XS"], graph)
    disp = 0.04 * torch.randn(4, 5, NX * NX, 3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(model.normalize_targets(disp), (disp / torch.full((3,), 0.05)).clamp(-1.0, 1.0))
    big = torch.tensor([[0.2, -0.2, 0.04]])                                      # metres
    torch.testing.assert_close(model.normalize_targets(big) * 0.05, torch.tensor([[0.05, -0.05, 0.04]]))
    assert torch.equal(model.target_clip(), torch.ones(3))
    assert not any("target" in key for key in model.state_dict())               # the published weights' keys
    fresh = DiTDDPM(DDPM_SIZES["XS"], graph)
    fresh.load_state_dict(model.state_dict())                                    # strict
    batch = make_windows()
    torch.manual_seed(0)
    first = model.loss(batch)[0]
    torch.manual_seed(0)
    assert torch.equal(first, fresh.loss(batch)[0])
    with pytest.raises(TypeError):
        DDPMConfig(target_scale="fitted")                                        # no such option


# ------------------------------------------------------------------------------------------------
#                                    Clean-sample prediction
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_an_exact_sample_predictor_samples_the_true_displacements(graph, sampler):
    model = DiTDDPM(replace(DDPM_SIZES["XS"], prediction="sample", sampler=sampler), graph).eval()
    batch = make_windows(batch=2)
    truth = future_displacements(batch["hist"], batch["future"])
    x0 = model.normalize_targets(truth)
    model.forward = lambda x_t, t, *_: x0
    torch.testing.assert_close(model.sample(batch, steps=20), truth, atol=2e-6, rtol=0)
    with pytest.raises(ValueError, match="unknown ddpm prediction"):
        DDPMConfig(prediction="velocity")
