"""The grasp bonus (issue 43, a lever for a denser RL signal): the episode score, its use in GRPO's group
advantages, GAE's per-chunk rewards and the uniform-group filter, and its validation."""

from types import SimpleNamespace

import numpy as np
import pytest

from mosar.envs.outcomes import OUTCOMES
from mosar.method.config import SMOKE_TRAIN
from mosar.method.trainer import Trainer
from mosar.rl.rewards import GRASPED_OUTCOMES, episode_scores


def test_a_failure_that_held_a_picked_object_scores_the_bonus_and_a_success_one():
    succ = np.array([1, 0, 0, 0, 0, 0, 0, 1], bool)
    out = ["success", "dropped", "timeout_holding", "wrong_goal", "never_grasped", "wrong_object", "", "success"]
    np.testing.assert_allclose(episode_scores(succ, out, 0.3), [1, 0.3, 0.3, 0.3, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_array_equal(episode_scores(succ, out, 0.0), succ.astype(np.float32))  # the paper's reward
    assert set(GRASPED_OUTCOMES) < set(OUTCOMES)
    with pytest.raises(ValueError, match=r"grasp_bonus must be in \[0, 1\).*got 1.0"):
        episode_scores(succ, out, 1.0)
    with pytest.raises(ValueError, match="7 outcomes for 8 episodes"):
        episode_scores(succ, out[:7], 0.3)


def _by_hand_group_advantages(scores, k):
    g = np.asarray(scores, np.float64).reshape(-1, k)
    return ((g - g.mean(1, keepdims=True)) / (g.std(1, keepdims=True) + 1e-8)).reshape(-1)


def test_grpo_standardises_the_scores_with_the_bonus_and_the_rollout_records_each_outcome(make):
    tr = make(method="grpo", grpo_group_size=4, grasp_bonus=0.5, drop_uniform_groups=True)
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    assert len(raw.success) == 8 and all(o in OUTCOMES for o in raw.outcome), raw.outcome  # every episode ended
    raw.success = np.array([1, 0, 0, 0, 0, 0, 0, 0], dtype=raw.success.dtype)
    raw.outcome = np.array(
        ["success", "dropped", "never_grasped", "never_grasped"] + ["never_grasped"] * 3 + ["dropped"], dtype=object
    )
    b = tr.build_batch(raw, plans)
    per_env = {int(e): float(a) for e, a in zip(b.env, b.actor_adv)}
    want = _by_hand_group_advantages([1, 0.5, 0, 0, 0, 0, 0, 0.5], 4)
    np.testing.assert_allclose([per_env[e] for e in range(8)], want, atol=1e-5)
    assert abs(per_env[1] - 0.3015) < 1e-3, "the dropped episode is above its group's mean with the bonus"
    plain = make(method="grpo", grpo_group_size=4)
    b0 = plain.build_batch(raw, plans)
    assert {int(e): round(float(a), 4) for e, a in zip(b0.env, b0.actor_adv)}[1] < 0, "without it, below"


def test_gae_pays_a_failed_episodes_bonus_at_its_last_chunk():
    valid = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0]], bool)  # (L chunks, 3 envs): envs end at chunks 2, 1, 0
    rewards = np.array([[0, 0, 0], [0, 0, 0], [0, 1, 0]], np.float32)  # env 1 succeeded at its last chunk
    raw = SimpleNamespace(rewards=rewards, valid=valid, success=np.array([0, 1, 0], bool))
    got = Trainer.chunk_rewards(raw, np.array([0.4, 1.0, 0.4], np.float32))
    np.testing.assert_allclose(got, [[0, 0, 0.4], [0, 0, 0], [0.4, 1, 0]], atol=1e-6)
    assert Trainer.chunk_rewards(raw, np.array([0, 1, 0], np.float32)) is rewards  # no bonus: the env's rewards


def test_a_bad_grasp_bonus_is_named_before_any_work(tiny_base):
    with pytest.raises(ValueError, match="grasp_bonus must be in"):
        SMOKE_TRAIN.override(checkpoint=tiny_base, method="grpo", grasp_bonus=-0.1)
    with pytest.raises(ValueError, match="grasp_bonus shapes the RL step's reward, which 'opsd-s' does not take"):
        SMOKE_TRAIN.override(checkpoint=tiny_base, method="opsd-s", grasp_bonus=0.3)
