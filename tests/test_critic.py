"""The critic fit (``value_fit_steps``, mosar.rl.critic): Monte-Carlo returns against a plain loop, the fit against a
target it can reach, and the trainer's fit on a batch's returns after its update."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from mosar.method.config import SMOKE_TRAIN
from mosar.method.trainer import Trainer
from mosar.rl.advantages import explained_variance_from_moments, explained_variance_moments
from mosar.rl.critic import discounted_returns, fit_value_head

#: PPO at smoke size on one task, its value head fitted to the returns
PPO_FIT = SMOKE_TRAIN.override(
    method="ppo", tasks=("LargerObjectRaisinBoxInBin",), envs_per_task=8, value_fit_steps=300, iterations=1
)


def explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    return explained_variance_from_moments(explained_variance_moments(pred, target))


def test_discounted_returns_match_a_plain_loop():
    g = np.random.default_rng(0)
    T, B, gamma = 7, 5, 0.9
    rewards = g.random((T, B)).astype(np.float32) * (g.random((T, B)) < 0.3)
    term = g.random((T, B)) < 0.15
    trunc = (g.random((T, B)) < 0.1) & ~term
    want = np.zeros((T, B))
    for b in range(B):  # independent: forward over each episode segment, summing its discounted future
        start = 0
        for t in range(T):
            if term[t, b] or trunc[t, b] or t == T - 1:
                for s in range(start, t + 1):
                    want[s, b] = sum(gamma ** (u - s) * rewards[u, b] for u in range(s, t + 1))
                start = t + 1
    got = discounted_returns(*(torch.from_numpy(x) for x in (rewards, term, trunc)), gamma)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        discounted_returns(
            torch.zeros(3, 2), torch.zeros(3, 2, dtype=torch.bool), torch.zeros(2, 2, dtype=torch.bool), 0.9
        )


def test_the_fit_reaches_a_target_a_head_can_represent():
    torch.manual_seed(0)
    feats = torch.randn(400, 16)
    target = torch.tanh(feats @ torch.randn(16)) * 0.5 + 0.2
    head = torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.GELU(), torch.nn.Linear(32, 1))
    value = lambda f: head(f).squeeze(-1)  # noqa: E731
    before = explained_variance(value(feats).detach(), target)
    fit_value_head(value, list(head.parameters()), feats, target, 400, 1e-2, torch.Generator().manual_seed(0))
    after = explained_variance(value(feats).detach(), target)
    assert before < 0.2 and after > 0.9, (before, after)
    with pytest.raises(ValueError, match="feature rows"):
        fit_value_head(value, list(head.parameters()), feats, target[:3], 1, 1e-2, torch.Generator())


def test_explained_variance():
    """The existing moments form (mosar.rl.advantages) the critic fit logs with."""
    y = torch.tensor([0.0, 1.0, 2.0, 3.0])
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 1.5), y) == pytest.approx(0.0, abs=1e-6)
    assert np.isnan(explained_variance(y, torch.ones(4)))


def test_the_trainer_fits_the_value_head_to_the_batchs_returns(tmp_path, monkeypatch):
    """A PPO iteration with value_fit_steps: the batch carries each sample's Monte-Carlo return of its episode's
    scores (alternating 0 / 0.5 here, paid at the last chunk), and after the update the value head predicts them (the
    rollouts' critic did not)."""
    scores = lambda self, raw: np.where(np.arange(len(raw.success)) % 2 == 1, 0.5, 0.0)  # noqa: E731
    monkeypatch.setattr(Trainer, "episode_scores", scores)
    cfg = replace(PPO_FIT, out=str(tmp_path / "run"))
    trainer = Trainer(cfg, progress=False)
    try:
        _, _, raw, _, batch = trainer.collect()
        rewards = trainer.chunk_rewards(raw, scores(trainer, raw))
        want = discounted_returns(*(torch.from_numpy(x) for x in (rewards, raw.term, raw.trunc)), cfg.rl.gamma)
        np.testing.assert_allclose(batch.mc_returns.numpy(), want[raw.chunk, raw.env].numpy(), atol=1e-6)
        assert float(batch.mc_returns.max()) > 0.4 and float(batch.mc_returns.min()) == 0.0
        m = trainer.fit_critic(batch)
        assert m["value_fit_explained_variance"] > 0.5 > m["value_mc_explained_variance"], m
    finally:
        trainer.close()


@pytest.mark.parametrize(
    "fields, msg",
    [
        (dict(method="grpo", value_fit_steps=10), "value_fit_steps"),
        (dict(method="ppo", value_fit_steps=-1), "value_fit_steps"),
        (dict(method="ppo", value_fit_steps=10, value_fit_lr=0.0), "value_fit_lr"),
        (dict(method="ppo", value_crossfit=True), "value_crossfit"),
        (dict(method="ppo", value_fit_steps=10, value_crossfit=True, rollouts_per_state=1), "value_crossfit"),
    ],
)
def test_bad_fits_are_refused(fields, msg):
    with pytest.raises(ValueError, match=msg):
        SMOKE_TRAIN.override(**fields)


def test_crossfit_values_come_from_the_other_half_of_the_groups(tmp_path, monkeypatch):
    """value_crossfit: with the returns 0.5 in the even groups and 0 in the odd ones, each half's values come from the
    fit on the other: the even groups are valued near 0 and the odd ones near 0.5 (a fit on its own half would give
    the reverse); the value head is left as it was."""
    scores = lambda self, raw: np.where((np.arange(len(raw.success)) // 2) % 2 == 0, 0.5, 0.0)  # noqa: E731
    monkeypatch.setattr(Trainer, "episode_scores", scores)
    cfg = PPO_FIT.override(rollouts_per_state=2, value_crossfit=True, out=str(tmp_path / "run"))
    trainer = Trainer(cfg, progress=False)
    try:
        head = [p.detach().clone() for p in trainer.policy.parameter_groups()["value"]]
        plans, _, raw, _, batch = trainer.collect()
        assert np.isfinite(trainer.crossfit_ev)  # build_batch's cross-fitted values against the returns, logged
        values = trainer.crossfit_values(raw, plans, batch.mc_returns)
        v = torch.from_numpy(values[raw.chunk.numpy(), raw.env.numpy()])
        odd = (raw.env // 2) % 2 == 1
        assert float(v[~odd].abs().mean()) < 0.15 and float(v[odd].mean()) > 0.3, (v[~odd], v[odd])
        assert all(torch.equal(p, q) for p, q in zip(trainer.policy.parameter_groups()["value"], head))
    finally:
        trainer.close()
