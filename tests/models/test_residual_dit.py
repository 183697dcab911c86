"""Residual DiT: exact grasp constraints, the residual scale S, a falling loss, the right conditional mean."""

import pytest
import torch

from clothsim.template import grid_template
from models.decoder import future_displacements
from models.dit import DIT_SIZES
from models.flow import masked_velocity_loss
from models.graph import MeshGraph
from models.residual_dit import RESIDUAL_DIT_SIZES, ResidualDiT, ResidualDiTConfig

K, H = 3, 5


def tiny_model(seed: int = 0, prior_tokens: str = "joint", prediction: str = "velocity",
               flow_loss: str = "velocity") -> ResidualDiT:
    torch.manual_seed(seed)
    graph = MeshGraph.from_template(grid_template(4, 4, 0.05))
    return ResidualDiT(ResidualDiTConfig(backbone=DIT_SIZES["XS"], sample_steps=8, prior_tokens=prior_tokens,
                                         prediction=prediction, flow_loss=flow_loss), graph)


def windows(model: ResidualDiT, b: int, residual: torch.Tensor | None = None, seed: int = 0):
    """Windows over the rest grid with random translation/motion, one grasped corner; future = hist + prior + R."""
    g = torch.Generator().manual_seed(seed)
    n = model.num_vertices
    rest = torch.as_tensor(grid_template(4, 4, 0.05).rest_positions.copy())
    hist = rest + 0.01 * torch.randn(b, K, n, 3, generator=g) + torch.randn(b, 1, 1, 3, generator=g)
    actions = 0.01 * torch.randn(b, H, 3, generator=g)
    mask = torch.zeros(b, n, dtype=torch.bool)
    mask[:, 0] = True
    prior = 0.005 * torch.randn(b, H, n, 3, generator=g)
    prior[:, :, 0] = actions
    r = 0.003 * torch.randn(b, H, n, 3, generator=g) if residual is None else residual.clone()
    r[:, :, 0] = 0.0
    future = hist[:, -1:] + torch.cumsum(prior + r, dim=1)
    batch = {"hist": hist, "future": future, "actions": actions, "grasp_mask": mask}
    return batch, prior, r


def randomize(model: ResidualDiT) -> None:
    """Move off the zero init so the velocity is non-trivial."""
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))


def fitted_context(b: int):
    """A tiny randomized model with its residual scale fitted, b windows, and their sampling context."""
    model = tiny_model()
    batch, prior, r = windows(model, b)
    model.fit_scale(r, batch["grasp_mask"])
    randomize(model)
    return model, batch, prior, model.context(batch, prior)


def test_velocity_and_samples_exactly_zero_at_grasped_vertices():
    model, batch, prior, ctx = fitted_context(4)
    v = model.velocity(torch.randn(4, H, 16, 3), torch.rand(4), ctx)
    assert torch.all(v[:, :, 0] == 0) and torch.all(v[:, :, 1:] != 0)
    sample = model.sample(batch, prior, steps=3, generator=torch.Generator().manual_seed(1))
    assert sample.shape == (4, H, 16, 3)
    assert torch.all(sample[:, :, 0] == 0) and torch.all(sample[:, :, 1:] != 0)


def test_velocity_through_a_compiled_evaluation_equals_eager():
    # sample(acceleration="compile") passes the torch.compile'd frames_velocity; the "eager" backend runs dynamo
    # (the whole evaluation traced in one graph, no graph breaks) without inductor: quick on the CPU.
    model, _, _, ctx = fitted_context(2)
    x, tau = torch.randn(2, H, 16, 3), torch.rand(2)
    compiled = torch.compile(model.frames_velocity, backend="eager", fullgraph=True)
    torch.testing.assert_close(model.velocity(x, tau, ctx, compiled), model.velocity(x, tau, ctx))


def test_fit_scale_quantile_ignores_grasped_vertices_and_clips_rarely():
    model = tiny_model()
    batch, prior, r = windows(model, 64)
    r_big = r.clone()
    r_big[:, :, 0] = 1e3                                                           # grasped: must not matter
    scale = model.fit_scale(r_big, batch["grasp_mask"])
    free = r[:, :, 1:].abs().reshape(-1, 3)
    assert torch.allclose(scale, torch.quantile(free, 0.995, dim=0, interpolation="higher"))
    target = model.normalized_residual(batch, prior)
    assert target.abs().max() <= 1.0 and torch.all(target[:, :, 0] == 0)
    assert torch.allclose(future_displacements(batch["hist"], batch["future"]) - prior, r, atol=1e-6)
    _, metrics = model.loss(batch, prior)
    assert 0.0 < float(metrics["clip_fraction"]) < 0.02
    assert all(torch.is_tensor(v) and v.ndim == 0 and not v.requires_grad for v in metrics.values())  # no host sync
    with pytest.raises(ValueError, match="fit_scale expects"):
        model.fit_scale(r[0], batch["grasp_mask"])


def test_loss_needs_scale_and_checks_shapes():
    model = tiny_model()
    batch, prior, _ = windows(model, 2)
    with pytest.raises(ValueError, match="fit_scale"):
        model.loss(batch, prior)
    unfitted = {k: v.clone() for k, v in model.state_dict().items()}
    model.fit_scale(prior, batch["grasp_mask"])
    model.loss(batch, prior)  # fitted: the check passes (and is remembered on the host)
    model.load_state_dict(unfitted)  # an unfitted state loaded afterwards is caught again
    with pytest.raises(ValueError, match="fit_scale"):
        model.loss(batch, prior)
    model.fit_scale(prior, batch["grasp_mask"])
    with pytest.raises(ValueError, match="window shapes"):
        model.loss(batch, prior[:, :4])
    with pytest.raises(ValueError, match="sampler_acceleration"):
        ResidualDiTConfig(sampler_acceleration="tensorrt").validate()
    with pytest.raises(ValueError, match="compile_mode"):
        ResidualDiTConfig(compile_mode="fastest").validate()
    with pytest.raises(ValueError, match="prior_tokens"):
        ResidualDiTConfig(prior_tokens="interleaved").validate()
    assert {"XS", "S", "B"} <= set(RESIDUAL_DIT_SIZES)


def test_summed_prior_tokens_condition_without_extra_tokens():
    model = tiny_model(prior_tokens="summed")
    batch, prior, r = windows(model, 3)
    model.fit_scale(r, batch["grasp_mask"])
    randomize(model)
    ctx = model.context(batch, prior)
    assert ctx.cond_tokens.shape == (3, H, 32) and ctx.patch_cond.shape == (3, model.net.num_patches, 32)
    x, tau = torch.randn(3, H, 16, 3), torch.rand(3)
    v = model.velocity(x, tau, ctx)
    assert torch.all(v[:, :, 0] == 0) and torch.all(v[:, :, 1:] != 0)
    # The prior reaches the output through the patch tokens: another prior, another velocity.
    other = model.context(batch, prior + 0.01 * torch.randn_like(prior))
    assert (model.velocity(x, tau, other) - v).abs().max() > 1e-4


@pytest.mark.parametrize("prior_tokens", ["joint", "summed"])
def test_loss_falls_on_a_handful_of_windows(prior_tokens):
    model = tiny_model(prior_tokens=prior_tokens)
    batch, prior, r = windows(model, 6)
    model.fit_scale(r, batch["grasp_mask"])
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3)
    g = torch.Generator().manual_seed(0)
    history = []
    for _ in range(100):
        loss, metrics = model.loss(batch, prior, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(metrics["loss"]))
    first, last = sum(history[:15]) / 15, sum(history[-15:]) / 15
    assert last < 0.7 * first, (first, last)


@pytest.mark.parametrize("prediction, flow_loss", [("velocity", "velocity"), ("sample", "velocity"),
                                                   ("sample", "endpoint")])
def test_tiny_model_samples_the_conditional_mean(prediction, flow_loss):
    """Toy conditional law: R = s * mu + 0.15 |mu| z, with the sign s read from the first planned action."""
    model = tiny_model(seed=3, prediction=prediction, flow_loss=flow_loss)
    mu = torch.tensor([0.004, -0.002, 0.003])

    def toy(b: int, seed: int):
        g = torch.Generator().manual_seed(seed)
        s = torch.where(torch.rand(b, generator=g) < 0.5, -1.0, 1.0)
        r = s[:, None, None, None] * mu + 0.15 * mu.abs() * torch.randn(b, H, 16, 3, generator=g)
        batch, prior, r = windows(model, b, residual=r, seed=seed)
        batch["actions"][:, 0, 0] = 0.02 * s                                        # the condition
        return batch, prior, r, s

    batch, prior, r, _ = toy(512, 0)
    model.fit_scale(r, batch["grasp_mask"])
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for step in range(150):
        idx = torch.randint(0, 512, (64,), generator=torch.Generator().manual_seed(step))
        loss, _ = model.loss({k: v[idx] for k, v in batch.items()}, prior[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    batch, prior, _, s = toy(128, 1)
    sample = model.sample(batch, prior, steps=8, generator=torch.Generator().manual_seed(2))
    for sign in (-1.0, 1.0):
        mean = sample[s == sign][:, :, 1:].mean(dim=(0, 1, 2))                      # over windows, steps, free vertices
        assert torch.allclose(mean, sign * mu, atol=0.2 * mu.abs().max()), (sign, mean)


def test_endpoint_head_is_the_velocity_of_the_line_to_its_prediction():
    """Same weights, two heads: the endpoint head's velocity is (net output - X_tau) / max(1 - tau, floor), the
    velocity head's is the net output itself; both exactly zero at grasped vertices."""
    velocity_head, batch, prior, ctx = fitted_context(4)
    endpoint_head = tiny_model(prediction="sample")
    endpoint_head.load_state_dict(velocity_head.state_dict())
    x = torch.randn(4, H, 16, 3) * ctx.free[:, None, :, None]
    tau = torch.tensor([0.0, 0.3, 0.9, 0.99])
    out = velocity_head.velocity(x, tau, ctx)                                        # the raw head, masked
    remaining = torch.tensor([1.0, 0.7, 0.1, 0.05])                                 # 1 - tau, floored at 0.05
    expected = (out - x) / remaining[:, None, None, None]
    assert torch.allclose(endpoint_head.velocity(x, tau, ctx), expected, atol=1e-5)
    assert torch.all(endpoint_head.velocity(x, tau, ctx)[:, :, 0] == 0)
    # one Euler step from any X_0 at tau = 0 lands on the endpoint the head predicts there (window 0 has tau = 0)
    landed = endpoint_head.sample(batch, prior, steps=1, solver="euler", x0=x)
    assert torch.allclose(landed[0], out[0] * endpoint_head.residual_scale, atol=1e-6)


def test_sample_from_a_given_start_is_deterministic_and_checked():
    model, batch, prior, _ = fitted_context(3)
    zeros = torch.zeros_like(prior)
    first, second = (model.sample(batch, prior, steps=3, x0=zeros) for _ in range(2))
    assert torch.equal(first, second) and torch.all(first[:, :, 0] == 0)
    drawn = model.sample(batch, prior, steps=3, generator=torch.Generator().manual_seed(0))
    assert (drawn - first).abs().max() > 1e-6
    with pytest.raises(ValueError, match="x0"):
        model.sample(batch, prior, steps=3, x0=zeros[:, :2])


@pytest.mark.parametrize("fields, message", [({"prediction": "noise"}, "unknown prediction"),
                                             ({"sample_tau_floor": 0.0}, "sample_tau_floor"),
                                             ({"flow_loss": "x"}, "unknown flow_loss"),
                                             ({"prediction": "preconditioned"}, "unknown prediction"),
                                             ({"flow_loss": "balanced"}, "unknown flow_loss"),
                                             ({"tau_sampling": "beta"}, "unknown tau_sampling"),
                                             ({"tau_logit_std": 0.0}, "tau_logit_std")])
def test_config_rejects_an_unknown_head_loss_or_floor(fields, message):
    with pytest.raises(ValueError, match=message):
        ResidualDiTConfig(backbone=DIT_SIZES["XS"], **fields).validate()


@pytest.mark.parametrize("prediction, flow_loss", [("velocity", "velocity"), ("velocity", "endpoint"),
                                                   ("sample", "velocity"), ("sample", "endpoint")])
def test_the_loss_is_the_heads_flow_matching_loss_written_out(prediction, flow_loss):
    """Bit for bit, from one generator: eps then tau drawn, X_tau on the linear path, the head's velocity (the
    backbone's output, or the line to the endpoint it predicts), and the velocity loss or the endpoint's."""
    model = tiny_model(prediction=prediction, flow_loss=flow_loss)
    batch, prior, r = windows(model, 4)
    model.fit_scale(r, batch["grasp_mask"])
    randomize(model)
    loss, _ = model.loss(batch, prior, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    ctx = model.context(batch, prior)
    target = model.normalized_residual(batch, prior)
    free = ctx.free[:, None, :, None]
    eps = torch.randn(target.shape, generator=g) * free
    tau = torch.rand(4, generator=g)
    t = tau[:, None, None, None]
    x = (1 - t) * eps + t * target
    frames = torch.cat([ctx.history, torch.cat([x, torch.zeros_like(x), ctx.grasp], dim=-1)], dim=1)
    out = model.net(frames, ctx.cond_tokens, tau).float()
    velocity = (out if prediction == "velocity" else (out - x) / (1.0 - t).clamp_min(0.05)) * free
    pred, goal = (x + (1.0 - t) * velocity, target) if flow_loss == "endpoint" else (velocity, target - eps)
    assert torch.equal(loss, masked_velocity_loss(pred, goal, ctx.free))
    assert sorted(model.state_dict()) == sorted(tiny_model().state_dict())      # one set of keys for every head


def test_logit_normal_flow_times_follow_their_law_and_uniform_ones_stay_uniform():
    graph = MeshGraph.from_template(grid_template(4, 4, 0.05))
    early = ResidualDiT(ResidualDiTConfig(backbone=DIT_SIZES["XS"], tau_sampling="logit_normal", tau_logit_mean=-1.0,
                                          tau_logit_std=0.5), graph)
    tau = early.sample_tau(200_000, torch.device("cpu"), torch.Generator().manual_seed(0))
    logit = torch.log(tau / (1 - tau))
    assert abs(float(logit.mean()) + 1.0) < 0.01 and abs(float(logit.std()) - 0.5) < 0.01
    assert float((tau < 0.5).float().mean()) > 0.95                               # most of training near the noise
    uniform = tiny_model().sample_tau(200_000, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert 0 <= float(uniform.min()) and float(uniform.max()) < 1 and abs(float(uniform.mean()) - 0.5) < 0.01
