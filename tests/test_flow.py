"""Numeric tests of the flow maths (Eqs. A1-A3, App. B.3, Eq. 2) against independent computations."""

import math

import pytest
import torch

from mosar.flow import (
    distillation_loss,
    euler_sample,
    gaussian_logprob,
    hybrid_sample,
    interpolate,
    sample_distill_time,
    sde_mean_std,
    sde_sigma,
    step_times,
    transition_logprob,
    velocity_distillation_loss,
    weighted_distillation_objective,
)


def gaussian_field(m: float, s: float):
    """Exact velocity E[eps - a | x_t = x] for data a ~ N(m, s^2) per coordinate (closed form)."""

    def v(x, t):
        tt = t.reshape(-1, *([1] * (x.dim() - 1))).to(x.dtype)
        mu = (1 - tt) * m
        var = tt**2 + (1 - tt) ** 2 * s**2
        cov = tt - (1 - tt) * s**2
        return -m + cov / var * (x - mu)

    return v


def test_interpolation_endpoints():
    a, e = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    assert torch.allclose(interpolate(a, e, torch.ones(4)), e)
    assert torch.allclose(interpolate(a, e, torch.zeros(4)), a)


def test_step_times():
    assert step_times(4) == [1.0, 0.75, 0.5, 0.25]
    with pytest.raises(ValueError):
        step_times(0)


def test_euler_exact_on_straight_flow():
    # Point-mass data a = m: v(x, t) = (x - m) / t is constant along each straight path, so Euler
    # with any N lands exactly on m (and on the path t*eps + (1-t)*m at every grid time).
    m = torch.tensor([[0.3, -1.2], [2.0, 0.5]])
    field = lambda x, t: (x - m) / t.reshape(-1, 1, 1)
    x1 = torch.randn(64, 2, 2, dtype=torch.float64)
    for n in (1, 3, 10):
        out = euler_sample(lambda x, t: field(x, t).to(x.dtype), x1, n)
        assert torch.allclose(out, m.to(out.dtype).expand_as(out), atol=1e-12)


def test_euler_constant_field():
    c = torch.randn(1, 5, 3)
    x1 = torch.randn(7, 5, 3)
    out = euler_sample(lambda x, t: c.expand_as(x), x1, 10)
    assert torch.allclose(out, x1 - c, atol=1e-6)


def test_sigma_at_one_uses_next_grid_time():
    n, nu = 10, 0.5
    delta = 1 / n
    sig = sde_sigma(torch.tensor([1.0, 0.9, 0.5]), nu, delta)
    assert sig[0].item() == pytest.approx(nu * math.sqrt(n))
    assert sig[1].item() == pytest.approx(nu * math.sqrt(0.9 / 0.1))
    assert sig[2].item() == pytest.approx(nu)


def test_sde_mean_std_formula():
    x, v = torch.randn(3, 2, 2), torch.randn(3, 2, 2)
    t = torch.tensor([0.7, 0.4, 1.0])
    delta, nu = 0.1, 0.5
    mean, std = sde_mean_std(x, v, t, delta, nu)
    for i in range(3):
        ti = t[i].item()
        sig = nu * math.sqrt(ti / (1 - ti)) if ti < 1 else nu * math.sqrt(1 / delta)
        expect = x[i] - delta * (v[i] + sig**2 / (2 * ti) * (x[i] + (1 - ti) * v[i]))
        assert torch.allclose(mean[i], expect, atol=1e-6)
        assert std[i].item() == pytest.approx(sig * math.sqrt(delta), rel=1e-6)


def test_logprob_equals_torch_normal():
    mean = torch.randn(5, 4, 3)
    std = torch.rand(5) + 0.1
    x = mean + std.reshape(-1, 1, 1) * torch.randn(5, 4, 3)
    ours = gaussian_logprob(x, mean, std)
    ref = torch.distributions.Normal(mean, std.reshape(-1, 1, 1).expand_as(mean)).log_prob(x).sum((-2, -1))
    assert ours.dtype == torch.float32
    assert torch.allclose(ours, ref, atol=1e-4)


def test_logprob_is_fp32_for_bf16_inputs():
    mean = torch.randn(2, 3, 2).bfloat16()
    out = gaussian_logprob(mean, mean, torch.ones(2))
    assert out.dtype == torch.float32


@pytest.mark.parametrize("sampler", ["sde", "ode"])
def test_sde_and_ode_marginals_match_data_by_monte_carlo(sampler):
    # Gaussian data N(m, s^2) with its exact velocity field. Both the ODE (Eq. A1) and the SDE
    # (Eq. A2) with that field must reach the data marginal; at N = 200 the discretisation bias is
    # well under the tolerance, and with 200k samples the MC s.e. of the variance is ~0.002.
    m, s, n_steps, nu = 1.5, 0.6, 200, 0.5
    field = gaussian_field(m, s)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200_000, 1, 1, generator=g, dtype=torch.float64)
    delta = 1 / n_steps
    for t in step_times(n_steps):
        tv = torch.full((x.shape[0],), t, dtype=torch.float64)
        v = field(x, tv)
        if sampler == "ode":
            x = x - delta * v
        else:
            mean, std = sde_mean_std(x, v, tv, delta, nu)
            x = mean.double() + std.double().reshape(-1, 1, 1) * torch.randn(x.shape, generator=g, dtype=torch.float64)
    assert x.mean().item() == pytest.approx(m, abs=0.02)
    assert x.var().item() == pytest.approx(s**2, abs=0.02)


def test_sde_and_ode_intermediate_marginals_agree():
    # At t = 0.5, after SDE steps from t = 1, the marginal must equal the exact x_t law
    # N((1-t) m, t^2 + (1-t)^2 s^2), which is also what the ODE gives.
    m, s, n_steps, nu = -0.8, 0.4, 200, 0.5
    field = gaussian_field(m, s)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(200_000, 1, 1, generator=g, dtype=torch.float64)
    delta = 1 / n_steps
    for t in step_times(n_steps)[: n_steps // 2]:
        tv = torch.full((x.shape[0],), t, dtype=torch.float64)
        mean, std = sde_mean_std(x, field(x, tv), tv, delta, nu)
        x = mean.double() + std.double().reshape(-1, 1, 1) * torch.randn(x.shape, generator=g, dtype=torch.float64)
    t = 0.5
    assert x.mean().item() == pytest.approx((1 - t) * m, abs=0.01)
    assert x.var().item() == pytest.approx(t**2 + (1 - t) ** 2 * s**2, abs=0.015)


def test_hybrid_sampling_one_stochastic_step_and_recomputable_logprob():
    torch.manual_seed(0)
    w = torch.randn(3, 3) * 0.3
    field = lambda x, t: x @ w + t.reshape(-1, 1, 1)
    x1 = torch.randn(256, 4, 3)
    g = torch.Generator().manual_seed(3)
    out = hybrid_sample(field, x1, num_steps=10, stochastic_window=3, noise_level=0.5, generator=g)
    assert out.actions.shape == (256, 4, 3)
    assert set(out.step_index.tolist()) <= {0, 1, 2}
    assert len(set(out.step_index.tolist())) == 3  # all three drawn in 256 chunks
    assert torch.allclose(out.t, 1.0 - out.step_index.float() / 10)
    # Recompute the stored transition's log-prob with unchanged parameters: the ratio is exactly 1.
    logp = transition_logprob(field, out.x_t, out.x_next, out.t, 10, 0.5)
    assert torch.equal(torch.exp(logp - out.logp), torch.ones(256))
    # Replaying with the stored stochastic state reproduces the action: the steps after it are Euler.
    for i in range(5):
        k = int(out.step_index[i])
        x = out.x_next[i : i + 1]
        for t in step_times(10)[k + 1 :]:
            x = x - 0.1 * field(x, torch.tensor([t]))
        assert torch.allclose(x, out.actions[i : i + 1], atol=1e-5)
    # And the steps before it are Euler too.
    for i in range(5):
        k = int(out.step_index[i])
        x = x1[i : i + 1]
        for t in step_times(10)[:k]:
            x = x - 0.1 * field(x, torch.tensor([t]))
        assert torch.allclose(x, out.x_t[i : i + 1], atol=1e-5)


def test_hybrid_sampling_deterministic_given_generator():
    field = lambda x, t: 0.5 * x
    x1 = torch.randn(8, 2, 2)
    a = hybrid_sample(field, x1, 10, 3, 0.5, torch.Generator().manual_seed(5))
    b = hybrid_sample(field, x1, 10, 3, 0.5, torch.Generator().manual_seed(5))
    assert torch.equal(a.actions, b.actions) and torch.equal(a.logp, b.logp)
    with pytest.raises(ValueError, match="stochastic_window"):
        hybrid_sample(field, x1, 10, 11, 0.5)


def test_hybrid_sampling_with_given_draws_matches_a_hand_computed_chain():
    torch.manual_seed(1)
    w = torch.randn(2, 2) * 0.3
    field = lambda x, t: x @ w + t.reshape(-1, 1, 1)
    x1, xi = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    k = torch.tensor([0, 1, 2, 1])
    out = hybrid_sample(field, x1, 10, 3, 0.5, step_index=k, xi=xi)
    for i in range(4):  # Euler everywhere except step k_i: mean + sigma_t sqrt(delta) xi (Eq. A2)
        x = x1[i : i + 1]
        for n, t in enumerate(step_times(10)):
            tt = torch.tensor([t])
            v = field(x, tt)
            if n == int(k[i]):
                sigma = 0.5 * math.sqrt((t if t < 1 else 1.0) / (1 - t if t < 1 else 0.1))
                x = x - 0.1 * (v + sigma**2 / (2 * t) * (x + (1 - t) * v)) + sigma * math.sqrt(0.1) * xi[i : i + 1]
            else:
                x = x - 0.1 * v
        assert torch.allclose(x, out.actions[i : i + 1], atol=1e-5)
    assert torch.equal(out.step_index, k)
    with pytest.raises(ValueError, match="step_index"):
        hybrid_sample(field, x1, 10, 3, 0.5, step_index=torch.tensor([0, 1, 3, 0]), xi=xi)


def test_beta_time_moments():
    t = sample_distill_time(400_000, torch.Generator().manual_seed(0))
    # Beta(1.5, 1): mean a/(a+b) = 0.6, var ab/((a+b)^2 (a+b+1)) = 1.5 / (6.25 * 3.5)
    assert t.mean().item() == pytest.approx(0.6, abs=2e-3)
    assert t.var().item() == pytest.approx(1.5 / (6.25 * 3.5), abs=1e-3)
    assert 0.0 <= t.min().item() and t.max().item() <= 1.0
    # Kolmogorov-Smirnov against scipy's Beta(1.5, 1)
    from scipy import stats

    assert stats.kstest(t[:20000].numpy(), stats.beta(1.5, 1).cdf).pvalue > 0.01


def test_distillation_loss_matches_hand_computation_and_holds_target_constant():
    torch.manual_seed(0)
    lin = torch.nn.Linear(3, 3)
    field = lambda x, t: lin(x) * t.reshape(-1, 1, 1)
    a_t = torch.randn(4, 5, 3, requires_grad=True)
    eps, t = torch.randn(4, 5, 3), torch.tensor([0.2, 0.5, 0.9, 1.0])
    loss = distillation_loss(field, a_t, eps, t)
    with torch.no_grad():
        xt = t.reshape(-1, 1, 1) * eps + (1 - t.reshape(-1, 1, 1)) * a_t
        ref = ((field(xt, t) - (eps - a_t)) ** 2).sum((-2, -1)) / (5 * 3)
    assert torch.allclose(loss, ref, atol=1e-6)
    loss.sum().backward()
    assert a_t.grad is None  # the teacher action is a constant
    assert lin.weight.grad is not None


def test_velocity_distillation_is_the_per_step_kernel_kl_up_to_a_constant_and_vanishes_at_the_teacher():
    """l_V against an independent computation: the KL between the Euler-Maruyama kernels (Eq. A2) of the
    teacher's and the student's fields at the same x_t, via torch.distributions, is c(t) * HD * l_V with
    one c(t) for every pair of fields; and where the fields agree l_V and its gradient are zero while
    Eq. 2's are not."""
    torch.manual_seed(0)
    H, D, B, delta, nu = 5, 3, 4, 0.1, 0.5
    a_t, eps = torch.randn(B, H, D), torch.randn(B, H, D)
    t = torch.full((B,), 0.7)
    ratios = []
    for _ in range(3):
        ws, wt = torch.randn(D, D), torch.randn(D, D)
        student, teacher = (lambda x, t, w=ws: x @ w), (lambda x, t, w=wt: x @ w)
        l_v = velocity_distillation_loss(student, teacher, a_t, eps, t)
        x_t = interpolate(a_t, eps, t)
        m_s, sd = sde_mean_std(x_t, student(x_t, t), t, delta, nu)
        m_t, _ = sde_mean_std(x_t, teacher(x_t, t), t, delta, nu)
        sd = sd.reshape(-1, 1, 1).expand_as(m_s)
        kl = torch.distributions.kl_divergence(
            torch.distributions.Normal(m_t, sd), torch.distributions.Normal(m_s, sd)
        ).sum((-2, -1))
        ratios.append(kl / (H * D * l_v))
    ratios = torch.stack(ratios)
    assert torch.allclose(ratios, ratios[0:1].expand_as(ratios), rtol=1e-4)
    lin = torch.nn.Linear(D, D)
    field = lambda x, t: lin(x)
    same = velocity_distillation_loss(field, field, a_t, eps, t)
    same.sum().backward()
    assert torch.equal(same, torch.zeros(B)) and all(torch.equal(p.grad, torch.zeros_like(p)) for p in lin.parameters())
    lin.zero_grad()
    distillation_loss(field, euler_sample(field, torch.randn(B, H, D), 4).detach(), eps, t).sum().backward()
    assert lin.weight.grad.abs().sum() > 0  # Eq. 2 toward the field's own Euler sample still pulls it


def test_weighted_objective_eq9():
    losses = torch.tensor([1.0, 2.0, 3.0, 4.0])
    w = torch.tensor([0.0, 0.0, 2.0, 0.5])
    assert weighted_distillation_objective(losses, w).item() == pytest.approx((2 * 3 + 0.5 * 4) / 4)
    with pytest.raises(ValueError):
        weighted_distillation_objective(losses, w[:3])
