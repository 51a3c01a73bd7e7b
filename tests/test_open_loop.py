"""The open-loop horizon: how many steps of each chunk run before the policy re-plans, in evaluation
and in training rollouts, taken from the policy's config (the packaged base: 4 of H = 8)."""

import numpy as np
import pytest
import torch

from mosar.envs.tabletop import EnvConfig
from mosar.envs.vector import SerialEnvs
from mosar.eval.rollout import EpisodeRequest, run_episodes
from mosar.policy.act import executed_steps
from mosar.method.config import SMOKE_TRAIN
from mosar.method.trainer import Trainer
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import load_policy, save_policy


def _tiny(open_loop_steps: int = 0) -> BuiltinVLA:
    torch.manual_seed(0)
    return BuiltinVLA(
        BuiltinVLAConfig(
            image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4, open_loop_steps=open_loop_steps
        )
    )


class CountingEnvs(SerialEnvs):
    """Serial envs that record the chunk lengths they were asked to execute."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.chunk_lengths: list[int] = []

    def step_chunk(self, actions):
        self.chunk_lengths.append(int(np.asarray(actions).shape[1]))
        return super().step_chunk(actions)


def test_config_validates_and_defaults_to_the_whole_chunk(tmp_path):
    assert _tiny().open_loop_steps == 4 and _tiny(3).open_loop_steps == 3
    with pytest.raises(ValueError, match="open_loop_steps"):
        BuiltinVLAConfig(chunk_horizon=4, open_loop_steps=5)
    assert load_policy(save_policy(tmp_path / "p", _tiny(2))).open_loop_steps == 2  # survives a checkpoint
    assert executed_steps(_tiny(3)) == 3 and executed_steps(_tiny(3), 1) == 1
    with pytest.raises(ValueError, match="open-loop steps"):
        executed_steps(_tiny(), 9)


def test_the_packaged_base_replans_every_four_steps():
    from mosar.policy.checkpoint import packaged_base

    assert load_policy(packaged_base()).open_loop_steps == 4


@pytest.mark.parametrize("k,expected_calls", [(4, 2), (3, 3), (1, 7)])
def test_evaluation_executes_k_steps_then_replans(k, expected_calls):
    policy = _tiny(k)
    req = EpisodeRequest("BowlStackingLeftOnRight", "stack the bowls", "custom", 7, 0)
    cfg = EnvConfig(image_size=32, time_limit=7)
    envs = CountingEnvs([req.env_spec()], cfg)
    try:
        (res,) = run_episodes(policy, [req], cfg, num_steps=2, progress=False, backend=envs)
    finally:
        envs.close()
    assert res.steps == 7  # an untrained policy runs to the time limit
    assert envs.chunk_lengths == [k] * expected_calls


def test_training_rollouts_execute_the_policys_open_loop_steps(tmp_path):
    base = str(save_policy(tmp_path / "base", _tiny(2)))
    cfg = SMOKE_TRAIN.override(checkpoint=base, out=str(tmp_path / "run"), threads=1, iterations=1, episode_chunks=3)
    tr = Trainer(cfg)
    lengths = []
    step = tr.envs.step_chunk
    tr.envs.step_chunk = lambda a: (lengths.append(np.asarray(a).shape[1]), step(a))[1]
    try:
        assert tr.env_config.time_limit == 3 * 2  # L chunks of 2 executed steps
        raw = tr.rollout(tr.plan()[0])
    finally:
        tr.close()
    assert raw.valid.all() and raw.valid.shape[0] == 3  # every env ran all L chunks
    assert lengths == [2, 2, 2]
