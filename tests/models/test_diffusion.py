"""Discrete-time diffusion: schedules against their closed forms, forward/posterior consistency, samplers."""

import math

import pytest
import torch

from models.diffusion import (
    NoiseSchedule,
    NoiseScheduleConfig,
    ddim_step,
    ddpm_step,
    epsilon_loss,
    make_betas,
    posterior_mean_variance,
    predict_eps,
    predict_x0,
    q_sample,
    sample,
    timestep_grid,
)


@pytest.fixture(scope="module")
def schedule() -> NoiseSchedule:
    return NoiseSchedule(NoiseScheduleConfig())


# ------------------------------------------------------------------------------------------------
#                                          Schedules
# ------------------------------------------------------------------------------------------------

def test_scaled_linear_betas_match_closed_form(schedule):
    T, b0, b1 = 1000, 0.00085, 0.012
    expected = [(math.sqrt(b0) + i / (T - 1) * (math.sqrt(b1) - math.sqrt(b0))) ** 2 for i in range(T)]
    assert torch.allclose(make_betas(NoiseScheduleConfig()), torch.tensor(expected, dtype=torch.float64), atol=1e-15)
    alpha_bar, prod = [], 1.0
    for beta in expected:
        prod *= 1.0 - beta
        alpha_bar.append(prod)
    assert torch.allclose(schedule.alphas_cumprod.double(), torch.tensor(alpha_bar, dtype=torch.float64), rtol=1e-5)
    assert schedule.betas[0].item() == pytest.approx(b0, rel=1e-6)
    assert schedule.betas[-1].item() == pytest.approx(b1, rel=1e-6)
    assert schedule.alpha_bar(torch.tensor([-1])).item() == 1.0        # t = -1 is clean data


def test_linear_and_cosine_betas_match_closed_form():
    linear = make_betas(NoiseScheduleConfig(num_train_steps=10, schedule="linear", beta_start=1e-4, beta_end=0.02))
    assert torch.allclose(linear, torch.tensor([1e-4 + i / 9 * (0.02 - 1e-4) for i in range(10)], dtype=torch.float64))
    T = 50
    cosine = make_betas(NoiseScheduleConfig(num_train_steps=T, schedule="cosine"))
    f = [math.cos((s / T + 0.008) / 1.008 * math.pi / 2) ** 2 for s in range(T + 1)]
    alpha_bar = torch.cumprod(1.0 - cosine, 0)
    unclipped = cosine < 0.999
    expected = torch.tensor([f[s + 1] / f[0] for s in range(T)], dtype=torch.float64)
    assert torch.allclose(alpha_bar[unclipped], expected[unclipped], rtol=1e-10)


def test_schedule_buffers_follow_device_moves_but_stay_out_of_checkpoints(schedule):
    assert schedule.state_dict() == {}
    assert schedule.to("cpu").alphas_cumprod.device.type == "cpu"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(schedule="quadratic"), "unknown noise schedule"),
        (dict(beta_start=-0.001), "betas must lie in"),
        (dict(beta_end=1.5), "betas must lie in"),
        (dict(beta_start=0.02, beta_end=0.01), "beta_end"),
        (dict(num_train_steps=0), "num_train_steps"),
    ],
)
def test_bad_schedule_configs_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NoiseSchedule(NoiseScheduleConfig(**kwargs))


# ------------------------------------------------------------------------------------------------
#                                    Forward process and posterior
# ------------------------------------------------------------------------------------------------

def test_denoising_with_the_true_noise_recovers_x0_exactly(schedule):
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(6, 5, 7, 3, generator=g) * 2 - 1
    noise = torch.randn(x0.shape, generator=g)
    t = torch.tensor([0, 1, 250, 500, 998, 999])
    x_t = q_sample(schedule, x0, t, noise)
    assert not torch.allclose(x_t, x0, atol=1e-2)
    torch.testing.assert_close(predict_x0(schedule, x_t, t, noise), x0, atol=1e-4, rtol=0)
    torch.testing.assert_close(predict_eps(schedule, x_t, t, x0), noise, atol=1e-4, rtol=0)


def _gaussian_product_posterior(abar_t, abar_s, x0, x_t):
    """q(x_s | x_t, x0) by Bayes: prior N(sqrt(abar_s) x0, 1 - abar_s), likelihood N(x_t; sqrt(a) x_s, 1 - a)."""
    a = abar_t / abar_s
    precision = 1.0 / (1.0 - abar_s) + a / (1.0 - a)
    variance = 1.0 / precision
    mean = variance * (math.sqrt(abar_s) * x0 / (1.0 - abar_s) + math.sqrt(a) * x_t / (1.0 - a))
    return mean, variance


@pytest.mark.parametrize("t, s", [(1, 0), (500, 499), (999, 998), (999, 989), (400, 100)])
def test_posterior_matches_bayes_closed_form(schedule, t, s):
    g = torch.Generator().manual_seed(1)
    x0, x_t = torch.randn(2, 2, 4, 3, generator=g, dtype=torch.float64)
    tt, ss = torch.tensor([t, t]), torch.tensor([s, s])
    mean, variance = posterior_mean_variance(schedule, x0.float(), x_t.float(), tt, ss)
    abar = schedule.alphas_cumprod.double()
    exp_mean, exp_var = _gaussian_product_posterior(abar[t].item(), abar[s].item(), x0, x_t)
    torch.testing.assert_close(mean.double(), exp_mean, atol=1e-5, rtol=1e-4)
    assert variance.flatten().tolist() == pytest.approx([exp_var, exp_var], rel=1e-4)
    if s == t - 1:   # the one-step posterior variance is the textbook beta-tilde
        beta_tilde = (1 - abar[s]) / (1 - abar[t]) * schedule.betas[t].double()
        assert variance[0].item() == pytest.approx(beta_tilde.item(), rel=1e-4)


def test_last_posterior_step_lands_on_x0(schedule):
    x0, x_t = torch.randn(2, 2, 3, 4)
    mean, variance = posterior_mean_variance(schedule, x0, x_t, torch.zeros(2, dtype=torch.long))
    torch.testing.assert_close(mean, x0)
    assert torch.all(variance == 0)


def test_posterior_sampling_preserves_the_forward_marginal(schedule):
    """x_t ~ q(x_t|x0) then x_s ~ q(x_s|x_t,x0) must be distributed as q(x_s|x0) = N(sqrt(abar_s) x0, 1-abar_s)."""
    g = torch.Generator().manual_seed(2)
    n, t, s, x0_value = 200_000, 600, 590, 0.7
    x0 = torch.full((n, 1), x0_value)
    tt, ss = torch.full((n,), t), torch.full((n,), s)
    x_t = q_sample(schedule, x0, tt, torch.randn(n, 1, generator=g))
    mean, variance = posterior_mean_variance(schedule, x0, x_t, tt, ss)
    x_s = mean + variance.sqrt() * torch.randn(n, 1, generator=g)
    abar_s = schedule.alphas_cumprod[s].item()
    assert x_s.mean().item() == pytest.approx(math.sqrt(abar_s) * x0_value, abs=0.006)
    assert x_s.var().item() == pytest.approx(1 - abar_s, rel=0.01)


# ------------------------------------------------------------------------------------------------
#                                              Samplers
# ------------------------------------------------------------------------------------------------

def test_timestep_grid_shapes_and_errors():
    grid = timestep_grid(1000, 100)
    assert len(grid) == 101 and grid[0] == 999 and grid[1] == 989 and grid[-2] == 9 and grid[-1] == -1
    for spacing in ("trailing", "leading", "linspace"):
        for steps in (1, 7, 100, 1000):
            g = timestep_grid(1000, steps, spacing)
            assert len(g) == steps + 1 and g[-1] == -1
            assert all(a > b for a, b in zip(g[:-1], g[1:], strict=True)) and 0 <= g[0] <= 999
    assert timestep_grid(1000, 1000) == list(range(999, -2, -1))
    with pytest.raises(ValueError, match="sampling steps must be in"):
        timestep_grid(1000, 1001)
    with pytest.raises(ValueError, match="sampling steps must be in"):
        timestep_grid(1000, 0)
    with pytest.raises(ValueError, match="unknown timestep spacing"):
        timestep_grid(1000, 10, "uniform")


@pytest.mark.parametrize("t, s", [(999, 989), (50, 49), (9, -1)])
def test_ddim_with_eta_one_is_strided_ddpm(schedule, t, s):
    g = torch.Generator().manual_seed(3)
    x_t, eps, z = torch.randn(3, 2, 5, 3, generator=g)
    tt, ss = torch.tensor([t, t]), torch.tensor([s, s])
    ddpm = ddpm_step(schedule, x_t, tt, ss, eps, z, clip_x0=True)
    ddim = ddim_step(schedule, x_t, tt, ss, eps, eta=1.0, noise=z, clip_x0=True)
    torch.testing.assert_close(ddim, ddpm, atol=2e-5, rtol=1e-5)
    ddim0 = ddim_step(schedule, x_t, tt, ss, eps, eta=0.0, clip_x0=True)
    if s >= 0:
        assert not torch.allclose(ddim0, ddpm, atol=1e-3)          # the noise matters unless s is clean data


def _gaussian_oracle(schedule, mu, std):
    """The exact minimum-MSE epsilon for data x0 ~ N(mu, std^2): E[eps | x_t]."""
    def eps_model(x_t, t):
        abar = schedule.alpha_bar(t).reshape(-1, *([1] * (x_t.dim() - 1)))
        return (1 - abar).sqrt() * (x_t - abar.sqrt() * mu) / (abar * std**2 + 1 - abar)
    return eps_model


@pytest.mark.parametrize("sampler, steps, eta", [("ddim", 100, 0.0), ("ddim", 25, 0.0), ("ddim", 100, 1.0),
                                                  ("ddpm", 100, 0.0), ("ddpm", 1000, 0.0)])
def test_samplers_with_an_exact_denoiser_reproduce_the_data_distribution(schedule, sampler, steps, eta):
    """Data N(mu, std^2), started from the exact marginal q(x_T). The last step returns E[x0 | x_{t_min}], whose std
    is std * sqrt(a std^2 / (a std^2 + 1 - a)) with a = alpha-bar at the last grid step; the rest is discretization."""
    mu, std = 0.3, 0.5
    g = torch.Generator().manual_seed(4)
    abar_T = schedule.alphas_cumprod[-1].item()
    noise = math.sqrt(abar_T) * mu + math.sqrt(abar_T * std**2 + 1 - abar_T) * torch.randn(20_000, 1, generator=g)
    x0 = sample(_gaussian_oracle(schedule, mu, std), schedule, noise, steps=steps, sampler=sampler, eta=eta,
                clip_x0=False, generator=g)
    a = schedule.alphas_cumprod[timestep_grid(1000, steps)[-2]].item()
    assert x0.shape == noise.shape
    assert x0.mean().item() == pytest.approx(mu, abs=0.01)
    assert x0.std().item() == pytest.approx(std * math.sqrt(a * std**2 / (a * std**2 + 1 - a)), rel=0.06)


def test_deterministic_ddim_is_reproducible_and_clipped(schedule):
    noise = torch.randn(4, 3, 2)
    far = _gaussian_oracle(schedule, 3.0, 0.1)                      # data outside [-1, 1]: clipping must hold it
    a = sample(far, schedule, noise, steps=10)
    b = sample(far, schedule, noise, steps=10)
    assert torch.equal(a, b)
    assert a.abs().max().item() <= 1.0 + 1e-6


def test_bad_sampler_arguments_raise(schedule):
    model = _gaussian_oracle(schedule, 0.0, 1.0)
    x = torch.randn(2, 3)
    with pytest.raises(ValueError, match="unknown sampler"):
        sample(model, schedule, x, sampler="euler")
    with pytest.raises(ValueError, match="eta"):
        sample(model, schedule, x, eta=-0.5)
    with pytest.raises(ValueError, match=r"\[1, 1000\]"):
        sample(model, schedule, x, steps=2000)


# ------------------------------------------------------------------------------------------------
#                                               Loss
# ------------------------------------------------------------------------------------------------

def test_epsilon_loss_is_zero_for_the_exact_denoiser_and_respects_weights(schedule):
    """For point-mass data x0 = c the exact epsilon is computable, so the loss must vanish; a model that is wrong
    only where the weight is zero must also score zero, and wrong everywhere must not."""
    c = torch.full((8, 5, 6, 3), 0.4)

    def exact(x_t, t):
        return predict_eps(schedule, x_t, t, c)

    weight = torch.zeros(8, 5, 6, 1)
    weight[:, :, :3] = 1.0

    def wrong_on_masked(x_t, t):
        out = exact(x_t, t).clone()
        out[:, :, 3:] += 1.0
        return out

    loss, per_sample = epsilon_loss(exact, schedule, c)
    assert loss.item() < 1e-6 and per_sample.shape == (8,)
    assert epsilon_loss(wrong_on_masked, schedule, c, weight=weight)[0].item() < 1e-6
    assert epsilon_loss(wrong_on_masked, schedule, c)[0].item() == pytest.approx(0.5, abs=1e-3)


def test_sample_loss_is_the_epsilon_loss_of_the_implied_noise_over_snr():
    """||eps_hat - eps||^2 = SNR(t) ||x0_hat - x0||^2 for eps_hat implied by x0_hat: same draws, same t."""
    from models.diffusion import predict_eps, sample_loss

    schedule = NoiseSchedule(NoiseScheduleConfig(num_train_steps=50))
    x0 = torch.randn(6, 4, 3)
    x0_model = lambda x_t, t: 0.5 * x_t + 0.1                                           # noqa: E731
    loss, per_sample = sample_loss(x0_model, schedule, x0, generator=torch.Generator().manual_seed(3))
    t = torch.randint(0, 50, (6,), generator=torch.Generator().manual_seed(3))
    abar = schedule.alpha_bar(t).reshape(-1, 1, 1)
    snr = abar / (1 - abar)
    eps_model = lambda x_t, t: predict_eps(schedule, x_t, t, x0_model(x_t, t))           # noqa: E731
    eps_loss, eps_per_sample = epsilon_loss(eps_model, schedule, x0, weight=torch.ones_like(x0),
                                            generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(eps_per_sample, per_sample * snr.reshape(-1), rtol=1e-4, atol=1e-6)
    assert loss.item() == pytest.approx(per_sample.mean().item(), rel=1e-6)
