"""The RL levers of issue 43: rollout waves (more episodes per update), the ratio's log-prob over the executed
chunk steps, PPO / GRPO under the step-size controller; and the split-half gradient-signal statistics."""

import math

import numpy as np
import pytest
import torch

from mosar.flow.sampling import euler_sample, hybrid_sample, sde_mean_std, transition_logprob
from mosar.method.config import SMOKE_TRAIN
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy
from mosar.rl.advantages import explained_variance
from mosar.rl.signal import (
    CountSketch,
    cosine,
    episodes_for_cosine,
    group_outcome_spread,
    split_half_cosines,
    split_half_snr,
)


def test_the_executed_steps_log_prob_is_the_gaussian_marginal_over_those_steps():
    g = torch.Generator().manual_seed(0)
    x_t, x_next = torch.randn(3, 8, 5, generator=g), torch.randn(3, 8, 5, generator=g)
    t = torch.tensor([1.0, 0.9, 0.8])
    w = torch.randn(5, 5, generator=g)
    field = lambda x, tt: x @ w * tt[:, None, None]  # noqa: E731
    mean, std = sde_mean_std(x_t, field(x_t, t), t, 0.1, 0.5)
    by_hand = []  # independent: a sum of per-element univariate normal log-densities over the first 4 steps
    for i in range(3):
        d = torch.distributions.Normal(mean[i, :4], std[i])
        by_hand.append(float(d.log_prob(x_next[i, :4]).sum()))
    got = transition_logprob(field, x_t, x_next, t, 10, 0.5, steps=4)
    torch.testing.assert_close(got, torch.tensor(by_hand), rtol=1e-5, atol=1e-3)
    full = transition_logprob(field, x_t, x_next, t, 10, 0.5)
    assert (full - got).abs().min() > 1.0, "the other 4 steps are dropped"
    with pytest.raises(ValueError, match="steps must be in \\[1, H=8\\], got 9"):
        transition_logprob(field, x_t, x_next, t, 10, 0.5, steps=9)


def test_rollout_waves_give_one_update_every_waves_episodes_at_fresh_resets(make):
    tr = make(method="grpo", grpo_group_size=2, rollout_waves=3, iterations=1)
    resets = []
    real_reset = tr.envs.reset
    tr.envs.reset = lambda prompts, episode=None: resets.append(episode) or real_reset(prompts, episode=episode)
    tr.iteration = 2
    plans, _, raw, _, batch = tr.collect()
    n = tr.num_envs
    assert resets == [6, 7, 8], "wave w of iteration i resets the envs at episode i * waves + w"
    assert len(plans) == len(raw.success) == 3 * n and raw.rewards.shape[1] == 3 * n
    assert sorted(set(batch.env.tolist())) == list(range(3 * n)), "every wave's env is an episode of its own"
    tr.iteration = 0
    m = tr.iteration_step()
    assert np.isfinite(m["actor_loss"]) and 0 <= m["success"] <= 1
    assert "rl_prompt" not in m and len(m["rl_prompt_waves"]) == 3, "each wave's prompt logged, none credited alone"


@pytest.fixture(scope="module")
def open_loop_base(tmp_path_factory):
    """The tiny base, executing 2 of its 4 chunk steps before re-planning."""
    torch.manual_seed(0)
    policy = BuiltinVLA(
        BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4, open_loop_steps=2)
    )
    return str(save_policy(tmp_path_factory.mktemp("base") / "base", policy))


def test_executed_steps_ratio_is_on_policy_and_differs_from_the_full_chunk(make, open_loop_base):
    tr = make(method="ppo", logp_steps="executed", iterations=1, checkpoint=open_loop_base)
    assert tr.logp_steps == tr.k_exec < tr.H
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    b = tr.build_batch(raw, plans)
    m = tr.rl_step(b, torch.arange(len(b)), first=True)  # raises if the stored log-prob is not the recomputed one
    assert m["ratio_dev"] < 1e-3
    full = make(method="ppo", iterations=1, checkpoint=open_loop_base)
    raw_full = full.rollout(full.plan()[0])
    assert raw.logp.mean() > raw_full.logp.mean() + 1.0, "fewer dimensions: a larger log-density"


def test_baseline_controller_scales_ppo_and_grpo_by_s(make):
    for method in ("ppo", "grpo"):
        tr = make(
            method=method,
            baseline_controller=True,
            controller="drift",
            drift_target=1.0,
            iterations=3,
            **({"grpo_group_size": 2} if method == "grpo" else {}),
        )
        tr.iteration_step()  # drift << target: s grows by the cap
        assert tr.scale == pytest.approx(tr.cfg.step.controller_max_factor)
        rates = tr.optim.set_rates(tr.iteration, tr.scale)
        assert rates["eta_R"] == pytest.approx(tr.cfg.step.baseline_lr * tr.scale)  # the controller, no cosine under it
        tr.iteration_step()
        assert tr.optim.set_rates(tr.iteration, tr.scale)["eta_R"] == pytest.approx(
            tr.cfg.step.baseline_lr * tr.cfg.step.controller_max_factor**2
        )
        off = make(method=method, iterations=3, **({"grpo_group_size": 2} if method == "grpo" else {}))
        off.iteration_step()
        assert off.scale == 1.0, "without the option the paper's baselines keep their cosine rate"
    for kw, msg in [
        (dict(baseline_controller=True), "method 'mosar' has its controller already"),
        (dict(method="opsd-s", baseline_controller=True), "takes no RL step"),
        (dict(logp_steps="first"), "unknown logp_steps 'first'"),
        (dict(rollout_waves=0), "rollout_waves must be >= 1"),
    ]:
        with pytest.raises(ValueError, match=msg):
            SMOKE_TRAIN.override(**kw)


def test_count_sketch_keeps_cosines():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(200_000, generator=g)
    b = 0.6 * a + 0.8 * torch.randn(200_000, generator=g)
    sk = CountSketch(200_000, 2**16, seed=1)
    assert abs(cosine(sk(a), sk(b)) - cosine(a, b)) < 0.02
    with pytest.raises(ValueError, match="got a vector of shape \\(5,\\)"):
        sk(torch.zeros(5))


def test_split_half_cosine_matches_its_signal_to_noise_formula():
    """Per-episode vectors s + n_e with |s|^2 / E|n_e|^2 = r: two halves of m episodes have E cos ~ m r / (m r + 1)."""
    rng = np.random.default_rng(0)
    dim, r, groups, k = 4000, 0.02, 128, 4
    s = torch.randn(dim, dtype=torch.float64)
    s = s / s.norm() * math.sqrt(r * dim)  # E|n_e|^2 = dim
    u = s + torch.from_numpy(rng.standard_normal((groups * k, dim)))
    gid = np.repeat(np.arange(groups), k)
    c = split_half_cosines(u.float(), gid, 64, 200, rng)  # 32 groups = 128 episodes per half
    want = 128 * r / (128 * r + 1)
    assert abs(c.mean() - want) < 0.04, (c.mean(), want)
    assert split_half_snr(c.mean(), 128) == pytest.approx(r, rel=0.25)
    noise = split_half_cosines(torch.from_numpy(rng.standard_normal((groups * k, dim))).float(), gid, 64, 200, rng)
    assert abs(noise.mean()) < 0.02
    assert episodes_for_cosine(r) == pytest.approx(2 / r) and episodes_for_cosine(0.0) == math.inf
    with pytest.raises(ValueError, match="groups_per_draw must be in \\[2, 128\\]"):
        split_half_cosines(u.float(), gid, 129, 1, rng)


def test_explained_variance_against_its_definition():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(1000, generator=g)
    assert explained_variance(r, r) == pytest.approx(1.0)
    assert explained_variance(torch.zeros(1000), r) == pytest.approx(0.0, abs=1e-9)
    v = r + 0.5 * torch.randn(1000, generator=g)
    want = 1 - np.var((r - v).numpy(), ddof=1) / np.var(r.numpy(), ddof=1)
    assert explained_variance(v, r) == pytest.approx(want, rel=1e-6)
    assert math.isnan(explained_variance(r, torch.ones(1000)))


def test_ppo_logs_its_critics_explained_variance(make):
    m = make(method="ppo", iterations=1).iteration_step()
    assert "value_explained_variance" in m
    assert "value_explained_variance" not in make(method="grpo", grpo_group_size=2, iterations=1).iteration_step()


def test_grpo_with_drop_uniform_groups_keeps_only_the_mixed_groups_samples(make):
    kept, full = (make(method="grpo", grpo_group_size=2, drop_uniform_groups=drop) for drop in (True, False))
    assert kept.actor_only_batch and full.actor_only_batch
    plans, _ = kept.plan()
    raw = kept.rollout(plans)
    raw.success = np.array([1, 0, 0, 0, 1, 1, 0, 1], dtype=raw.success.dtype)  # groups 0 and 3 mixed
    b, b_full = kept.build_batch(raw, plans), full.build_batch(raw, plans)
    assert len(b_full) == len(raw.env)
    assert set(b.env.tolist()) == {0, 1, 6, 7} and len(b) == int(np.isin(raw.env, [0, 1, 6, 7]).sum())
    assert (b.actor_adv != 0).all() and b.vision.shape[0] == len(b) == len(b.prompts)
    assert torch.equal(b.actor_adv, b_full.actor_adv[b_full.actor_adv != 0]), "the same advantages, in order"
    raw.success[:] = 0  # every group uniform: too few samples to drop to, the batch stays whole
    assert len(kept.build_batch(raw, plans)) == len(raw.env)
    ppo = make(method="ppo", rollouts_per_state=2, drop_uniform_groups=True)
    assert not ppo.actor_only_batch  # the critic needs them
    plans, _ = ppo.plan()
    raw = ppo.rollout(plans)
    raw.success = np.array([1, 0, 0, 0, 1, 1, 0, 1], dtype=raw.success.dtype)
    assert len(ppo.build_batch(raw, plans)) == len(raw.env)


def test_a_resampled_null_averages_to_zero_where_one_realisation_need_not():
    """The null's vectors drawn afresh per draw sample its spread: pure-noise gradients give a mean split-half cosine
    near 0 (one fixed realisation, re-split, can sit anywhere within that spread)."""
    g = torch.Generator().manual_seed(0)
    groups = np.repeat(np.arange(64), 4)
    fresh = lambda: torch.randn(256, 200, generator=g)  # noqa: E731
    c = split_half_cosines(fresh, groups, 64, 200, np.random.default_rng(0))
    assert abs(c.mean()) < 0.02 and 0.03 < c.std() < 0.15


def test_explained_variance_from_moments_summed_over_ranks_is_the_whole_batchs():
    from mosar.rl.advantages import explained_variance_from_moments, explained_variance_moments

    g = torch.Generator().manual_seed(0)
    r = torch.randn(50, generator=g)
    v = r + 0.5 * torch.randn(50, generator=g)
    halves = explained_variance_moments(v[:20], r[:20]) + explained_variance_moments(v[20:], r[20:])  # two ranks
    assert explained_variance_from_moments(halves) == pytest.approx(explained_variance(v, r), abs=1e-9)
    assert explained_variance(v, r) == pytest.approx(1 - float((r - v).var() / r.var()), abs=1e-6)  # float32 by hand


def test_pairwise_signal_recovers_a_known_signal_share_and_its_permutation_test_tells_it_from_noise():
    from mosar.rl.signal import group_sums, pairwise_signal, permutation_signal, snr_from_rho

    g = torch.Generator().manual_seed(0)
    dim, k, m_groups, r = 4000, 4, 100, 0.05
    groups = np.repeat(np.arange(m_groups), k)
    s = torch.randn(dim, generator=g)
    s *= math.sqrt(r * dim) / s.norm()  # |s|^2 = r E|n_e|^2
    noise = lambda: torch.randn(k * m_groups, dim, generator=g)  # noqa: E731
    u = s + noise()
    sums = group_sums(u, groups)
    torch.testing.assert_close(sums[3], u[12:16].double().sum(0))
    by_hand = sum(
        float(a @ b) for i, a in enumerate(sums) for j, b in enumerate(sums) if i != j
    )  # every pair, one by one
    assert pairwise_signal(sums) == pytest.approx(by_hand / ((m_groups - 1) * float((sums * sums).sum())), rel=1e-9)
    want = k * r / (k * r + 1)  # a group's signal share: 0.167
    assert abs(pairwise_signal(sums) - want) < 0.04
    assert snr_from_rho(want, k) == pytest.approx(r, rel=1e-9)
    signs = lambda: u * (torch.randint(0, 2, (k * m_groups, 1), generator=g) * 2 - 1)  # noqa: E731
    test = permutation_signal(u, signs, groups, 49)
    assert test["p"] == pytest.approx(0.02) and abs(test["null_mean"]) < 0.01
    pure = permutation_signal(noise(), noise, groups, 49)
    assert abs(pure["rho"]) < 0.01 and pure["p"] > 0.02


def test_a_chunk_left_quiet_is_the_deterministic_chunk_and_carries_no_transition():
    """hybrid_sample's ``noisy`` mask: a False row follows Eq. A1 at every step (the Euler chunk of the same x_1),
    reports step -1 and log-prob 0; a True row takes its stochastic step as before."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(5, 5, generator=g) * 0.3
    field = lambda x, tt: x @ w + tt[:, None, None]  # noqa: E731
    x1 = torch.randn(6, 4, 5, generator=g)
    noisy = torch.tensor([True, False, True, False, False, True])
    hs = hybrid_sample(field, x1, 10, 3, 0.5, torch.Generator().manual_seed(1), noisy=noisy)
    euler = euler_sample(field, x1, 10)
    torch.testing.assert_close(hs.actions[~noisy], euler[~noisy], rtol=0, atol=1e-6)
    assert (hs.actions[noisy] - euler[noisy]).abs().amax(dim=(1, 2)).min() > 1e-3, "the noisy rows took their step"
    assert hs.step_index[~noisy].eq(-1).all() and (hs.step_index[noisy] >= 0).all()
    assert hs.logp[~noisy].eq(0).all() and hs.logp[noisy].ne(0).all()
    with pytest.raises(ValueError, match="noisy must be a \\(6,\\) bool tensor"):
        hybrid_sample(field, x1, 10, 3, 0.5, noisy=torch.ones(6))


def test_noisy_chunks_give_each_episode_m_stochastic_chunks_and_the_actor_only_those(make):
    tr = make(method="grpo", grpo_group_size=2, noisy_chunks=1, iterations=1)
    plan = tr.noisy_plan(tr.num_envs, 2)
    assert plan.shape == (2, tr.num_envs) and plan.sum(0).eq(1).all(), "one of the two chunks per episode"
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    for e in range(tr.num_envs):
        assert int(raw.noisy[raw.env == e].sum()) <= 1
    assert (raw.logp[~raw.noisy] == 0).all() and raw.t[~raw.noisy].eq(0).all()
    raw.success = np.array([1, 0] * (tr.num_envs // 2), dtype=raw.success.dtype)  # every group mixed
    b = tr.build_batch(raw, plans)
    assert b.noisy.all() and len(b) == int(raw.noisy.sum()), "GRPO's actor-only batch keeps only the noisy chunks"
    m = tr.iteration_step()
    assert np.isfinite(m["actor_loss"]) and m["first_minibatch_ratio_dev"] < 1e-3


def test_ppo_with_noisy_chunks_trains_its_critic_on_every_chunk_and_its_actor_on_the_noisy_ones(make):
    tr = make(method="ppo", noisy_chunks=1, iterations=1)
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    b = tr.build_batch(raw, plans)
    assert len(b) == len(raw.env) and not b.noisy.all(), "the value loss sees every chunk"
    assert (b.actor_adv[~b.noisy] == 0).all() and (b.actor_adv[b.noisy] != 0).any()
    m = tr.iteration_step()  # a quiet chunk's zero transition in the ratio would give a non-finite or off-policy one
    assert np.isfinite(m["actor_loss"]) and np.isfinite(m["value_loss"]) and m["first_minibatch_ratio_dev"] < 1e-3


def test_noisy_chunks_is_checked_against_the_episode_and_the_method():
    with pytest.raises(ValueError, match="noisy_chunks must be in \\[0, episode_chunks=2\\], got 3"):
        SMOKE_TRAIN.override(method="grpo", noisy_chunks=3)
    with pytest.raises(ValueError, match="noisy_chunks shapes the RL step's exploration, which 'opsd-s'"):
        SMOKE_TRAIN.override(method="opsd-s", noisy_chunks=1)


def test_shared_noise_gives_a_group_one_x1_so_its_rollouts_part_only_at_the_stochastic_steps(make):
    shared = make(method="grpo", grpo_group_size=2, shared_noise=True, iterations=1)
    x1 = shared.initial_noise(np.arange(shared.num_envs))
    assert torch.equal(x1[0], x1[1]) and torch.equal(x1[2], x1[3]) and not torch.equal(x1[1], x1[2])
    # nothing stochastic but x_1 (no noisy chunk): a group's rollouts are one rollout twice; without sharing they part
    for tr, same in ((shared, True), (make(method="grpo", grpo_group_size=2, iterations=1), False)):
        tr.noisy_plan = lambda n_env, chunks: torch.zeros((chunks, n_env), dtype=torch.bool)
        raw = tr.rollout(tr.plan()[0])
        first = raw.chunk == 0
        a = raw.actions[first][torch.argsort(raw.env[first])]
        assert torch.allclose(a[0], a[1]) == same and torch.allclose(a[2], a[3]) == same


def test_shared_noise_needs_groups():
    with pytest.raises(ValueError, match="shared_noise shares x_1 within a group.*groups of 1"):
        SMOKE_TRAIN.override(method="ppo", shared_noise=True)
    assert SMOKE_TRAIN.override(method="ppo", rollouts_per_state=2, shared_noise=True).rollout.shared_noise


def test_group_outcome_spread_against_a_hand_count():
    s = np.array([1, 0, 1, 1, 0, 0, 1, 1], dtype=float)  # groups of 2: mixed, uniform, uniform, uniform
    got = group_outcome_spread(s, 2)
    assert got["mixed"] == pytest.approx(0.25)
    # within: group variances 0.25, 0, 0, 0 -> mean 1/16; total variance of five 1s in 8: 5/8 * 3/8
    assert got["within"] == pytest.approx((1 / 16) / (15 / 64))
    assert group_outcome_spread(np.repeat([0.0, 1.0], 4), 4)["within"] == 0.0  # each group uniform
    with pytest.raises(ValueError, match="7 episodes do not split into groups of 2"):
        group_outcome_spread(np.ones(7), 2)
