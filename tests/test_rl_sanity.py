"""The RL step climbs on a clean reward (issue 43): the trainer's own iteration, a synthetic one-chunk reward on
real benchmark observations, the packaged base at the cpu preset's step size. True advantages climb from ~30 %
to >= 85 % (deterministic sampler) in 6 iterations, for GRPO and for PPO, and with FPO's flow ratio from Euler
rollouts; negated ones fall."""

import pytest

from mosar.method.config import CPU_TRAIN
from mosar.method.sanity import climb
from mosar.policy.checkpoint import packaged_base

TASK = "LargerObjectRaisinBoxInBin"


def _climb(tmp_path, method: str, control: str = "none", iterations: int = 6, **fields) -> list[float]:
    groups = dict(grpo_group_size=8) if method == "grpo" else dict(rollouts_per_state=8)
    cfg = CPU_TRAIN.override(
        method=method,
        tasks=(TASK,),
        envs_per_task=64,
        advantage_control=control,
        workers=1,
        checkpoint=str(packaged_base()),
        out=str(tmp_path / f"{method}_{control}"),
        **groups,
        **fields,
    )
    return [r["success"] for r in climb(cfg, iterations, base_samples=32)]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["grpo", "ppo"])
def test_true_advantages_climb_on_a_clean_reward(tmp_path, method):
    s = _climb(tmp_path, method)
    assert 0.15 <= s[0] <= 0.45, s  # the base clears the 70th percentile about 30 % of the time
    assert s[-1] >= 0.85, s


@pytest.mark.slow
def test_negated_advantages_fall(tmp_path):
    s = _climb(tmp_path, "grpo", "negate", iterations=4)
    assert s[-1] <= s[0] - 0.15, s


FLOW_EULER = dict(rl_objective="flow", rollout_sampler="euler")  # FPO's ratio on the evaluation's own sampler


@pytest.mark.slow
def test_the_flow_ratio_climbs_from_euler_rollouts_and_falls_negated(tmp_path):
    """FPO (mosar.rl.fpo) with x_1 the rollouts' only randomness: true advantages climb, negated ones fall."""
    s = _climb(tmp_path, "grpo", **FLOW_EULER)
    assert 0.15 <= s[0] <= 0.45 and s[-1] >= 0.85, s
    neg = _climb(tmp_path, "grpo", "negate", iterations=4, **FLOW_EULER)
    assert neg[-1] <= neg[0] - 0.15, neg
