"""FPO's ratio (``rl_objective flow``, mosar.rl.fpo): its loss estimate against a plain loop, the ratio's identity at
the rollout policy, its gradient's direction, the options' refusals, and a trainer iteration with Euler rollouts."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from mosar.method.config import SMOKE_TRAIN
from mosar.method import trainer as trainer_module
from mosar.method.trainer import Trainer
from mosar.rl.fpo import flow_draws, flow_matching_losses, fpo_log_ratio


def _field(w: torch.Tensor):
    """A small differentiable field v(x, t) = tanh(x W) + t, over the chunk's action dim."""
    return lambda x, t: torch.tanh(x @ w) + t.view(-1, 1, 1)


def _reference(w, actions, eps, t, steps, reduction="sum"):
    """Independent: per sample and draw, the flow path, the target and the squared error (summed or averaged over
    the entries), in float64 loops."""
    s, m = t.shape
    out = np.zeros(s)
    for i in range(s):
        total = 0.0
        for j in range(m):
            tj = float(t[i, j])
            x = tj * eps[i, j].double() + (1 - tj) * actions[i].double()
            v = torch.tanh(x @ w.double()) + tj
            err = (v - (eps[i, j].double() - actions[i].double()))[:steps]
            total += float(err.pow(2).sum() if reduction == "sum" else err.pow(2).mean())
        out[i] = total / m
    return out


GRPO_SMOKE = SMOKE_TRAIN.override(
    method="grpo",
    tasks=("LargerObjectRaisinBoxInBin",),
    envs_per_task=8,
    grpo_group_size=4,
    tensorboard=False,
)


def _batch(cfg):
    """The batch B of one collection by a trainer on ``cfg`` (closed after)."""
    trainer = Trainer(cfg, progress=False)
    try:
        return trainer.collect()[-1]
    finally:
        trainer.close()


@pytest.mark.parametrize("steps, reduction", [(None, "sum"), (3, "sum"), (3, "mean")])
def test_flow_losses_match_a_plain_loop(steps, reduction):
    g = torch.Generator().manual_seed(0)
    w = torch.randn(5, 5, generator=g) * 0.5
    actions = torch.randn(6, 8, 5, generator=g)
    eps, t = flow_draws(6, 4, 8, 5, g)
    got = flow_matching_losses(_field(w), actions, eps, t, steps, reduction)
    ref = _reference(w, actions, eps, t, steps if steps else 8, reduction)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-6)
    assert got.dtype == torch.float32 and got.shape == (6,)


def test_flow_draws_fixed_by_the_generator_and_t_from_beta():
    eps_a, t_a = flow_draws(2000, 3, 4, 2, torch.Generator().manual_seed(1))
    eps_b, t_b = flow_draws(2000, 3, 4, 2, torch.Generator().manual_seed(1))
    assert torch.equal(eps_a, eps_b) and torch.equal(t_a, t_b)
    assert abs(float(t_a.mean()) - 0.6) < 0.01  # Beta(1.5, 1): mean 1.5 / 2.5
    assert 0.0 <= float(t_a.min()) and float(t_a.max()) <= 1.0
    with pytest.raises(ValueError, match="flow draws must be >= 1, got 0"):
        flow_draws(2, 0, 4, 2)


def test_ratio_is_one_at_the_rollout_policy_and_its_gradient_regresses_onto_good_chunks():
    """At the rollout parameters log rho = 0 exactly (the same draws); one ascent step on A * rho lowers the loss of
    the chunk with A > 0 and raises the one with A < 0 — the sign the flip of ``fpo_log_ratio`` would break."""
    g = torch.Generator().manual_seed(2)
    w = (torch.randn(5, 5, generator=g) * 0.5).requires_grad_()
    actions = torch.randn(2, 8, 5, generator=g)
    eps, t = flow_draws(2, 8, 8, 5, g)
    old = flow_matching_losses(_field(w.detach()), actions, eps, t)
    new = flow_matching_losses(_field(w), actions, eps, t)
    log_ratio = fpo_log_ratio(new, old)
    assert torch.allclose(log_ratio, torch.zeros(2), atol=1e-6)
    adv = torch.tensor([1.0, -1.0])
    (-(torch.exp(log_ratio) * adv).sum()).backward()  # the PPO surrogate's loss at rho = 1
    with torch.no_grad():
        after = flow_matching_losses(_field(w - 1e-2 * w.grad), actions, eps, t)
    assert after[0] < old[0] and after[1] > old[1], (old, after)


def test_shapes_are_checked():
    eps, t = flow_draws(3, 2, 8, 5)
    with pytest.raises(ValueError, match="do not match actions"):
        flow_matching_losses(_field(torch.eye(5)), torch.zeros(3, 4, 5), eps, t)
    with pytest.raises(ValueError, match="steps must be in \\[1, H=8\\], got 9"):
        flow_matching_losses(_field(torch.eye(5)), torch.zeros(3, 8, 5), eps, t, steps=9)


@pytest.mark.parametrize(
    "fields, msg",
    [
        (dict(method="opsd-s", rl_objective="flow"), "rl_objective 'flow' is the RL step's ratio"),
        (dict(method="grpo", rollout_sampler="euler"), "use rl_objective 'flow'"),
        (
            dict(method="grpo", rl_objective="flow", rollout_sampler="euler", shared_noise=True),
            "shared_noise would make",
        ),
        (dict(method="grpo", rl_objective="flow", flow_draws=0), "flow_draws must be >= 1, got 0"),
        (dict(method="grpo", rl_objective="fpo"), "unknown rl_objective 'fpo'"),
        (dict(method="grpo", flow_loss="mean"), "flow_loss 'mean' shapes rl_objective 'flow'"),
        (dict(method="opsd-s", actor_advantages="positive"), "actor_advantages 'positive' shapes the RL step"),
        (dict(method="grpo", flow_draws=8), "flow_draws 8 shapes rl_objective 'flow'"),
        (
            dict(method="mosar", rl_objective="flow", flow_loss="mean", controller="clip"),
            "the clip fraction the step-size controller 'clip' reads stays",
        ),
    ],
)
def test_bad_combinations_are_refused(fields, msg):
    with pytest.raises(ValueError, match=msg):
        SMOKE_TRAIN.override(**fields)


@pytest.mark.slow
def test_an_iteration_with_euler_rollouts_and_the_flow_ratio(tmp_path):
    """The trainer's own iteration: Euler rollouts take no stochastic step, the batch carries each sample's draws and
    its old loss, and the on-policy check of the first minibatch (|rho - 1| at the rollout policy) passes."""
    cfg = GRPO_SMOKE.override(
        rl_objective="flow",
        rollout_sampler="euler",
        logp_steps="executed",
        iterations=1,
        out=str(tmp_path / "run"),
    )
    trainer = Trainer(cfg, progress=False)
    try:
        plans, _, raw, _, batch = trainer.collect()
        assert bool(raw.noisy.all()) and float(raw.x_next.abs().sum()) == 0.0  # no stochastic step was taken
        assert batch.flow_eps.shape == (len(batch), cfg.rl.flow_draws, trainer.H, trainer.D)
        assert bool((batch.logp < 0).all())  # minus a squared error
        m = trainer.iteration_step()
        assert m["ratio_dev"] < cfg.diagnostics.ratio_tolerance and np.isfinite(m["actor_loss"])
    finally:
        trainer.close()


@pytest.mark.parametrize("option", ["positive", "episode"])
def test_positive_advantages_and_episode_weighting_reshape_the_signed_ones(tmp_path, option):
    """actor_advantages positive: the batch's actor advantages are max(A, 0) of the signed ones, sample by sample;
    actor_weighting episode: the signed ones times each sample's episode weight (mosar.rl.advantages)."""
    cfg = GRPO_SMOKE.override(
        episode_chunks=3,
        advantage_control="random",  # signed values without waiting for a success (same seed: the same draws)
    )
    changed = dict(actor_advantages="positive") if option == "positive" else dict(actor_weighting="episode")
    batches = [
        _batch(cfg.override(out=str(tmp_path / name), **fields)) for name, fields in (("signed", {}), (option, changed))
    ]
    signed, other = (b.actor_adv for b in batches)
    assert bool((signed < 0).any()) and bool((signed > 0).any()), signed
    if option == "positive":
        assert torch.allclose(other, signed.clamp(min=0.0))
    else:  # these 3-chunk episodes are all equally long, so the weights are 1 here: the wiring test is below
        assert torch.allclose(other, signed)


def test_episode_weighting_multiplies_the_advantages_by_the_episode_weights(tmp_path, monkeypatch):
    """The trainer passes its samples' episodes and the kept mask to episode_weights and scales by the result (the
    weights replaced by known ones, since these short episodes are all equally long)."""
    seen = {}

    def fake(env, keep):
        seen["args"] = (env.clone(), keep.clone())
        return 1.0 + env.to(torch.float32)  # 1, 2, ...: distinct per episode

    cfg = GRPO_SMOKE.override(episode_chunks=2, advantage_control="random")
    out = [_batch(replace(cfg, out=str(tmp_path / "sample")))]
    monkeypatch.setattr(trainer_module, "episode_weights", fake)
    out.append(_batch(cfg.override(actor_weighting="episode", out=str(tmp_path / "episode"))))
    env, keep = seen["args"]
    assert torch.equal(env, out[0].env) and bool(keep.all())
    assert torch.allclose(out[1].actor_adv, out[0].actor_adv * (1.0 + env.to(torch.float32)))
