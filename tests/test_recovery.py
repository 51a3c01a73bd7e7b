"""Recovery demonstrations (mosar.pretrain.recovery): the expert's part of an episode that a policy began,
with the expert's own labels; their frames always carry the specific instruction in pretraining."""

import json

import numpy as np
import pytest
import torch

from mosar.envs.expert import ScriptedExpert
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import EnvConfig, TabletopEnv
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy
from mosar.pretrain import ChunkDataset, PretrainConfig, batch_prompts, merge_demos, pretrain
from mosar.pretrain.recovery import recovery_episode

TASK = "MustardInRightBin"
CFG = BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)


def _policy():
    torch.manual_seed(0)
    return BuiltinVLA(CFG).eval()


def _env():
    return TabletopEnv(TASK, EnvConfig(image_size=32), seed=2000, env_index=1)


def test_takeover_at_zero_is_the_pure_expert_episode():
    env = _env()
    obs, expert, states, actions, done = env.reset(), None, [], [], False
    expert = ScriptedExpert(env)
    while not done:
        a = expert.act()
        states.append(obs["state"])
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    assert env.succeeded
    env2 = _env()
    ep = recovery_episode(
        env2,
        ScriptedExpert(env2),
        _policy(),
        TASKS[TASK].instructions["specific"],
        0,
        torch.Generator().manual_seed(0),
        2,
    )
    assert ep is not None and len(ep["action"]) == len(actions)
    np.testing.assert_allclose(ep["action"], np.stack(actions), atol=1e-6)
    np.testing.assert_allclose(ep["state"], np.stack(states), atol=1e-6)


def test_the_policy_acts_before_the_takeover_and_only_the_expert_part_is_kept():
    takeover = 12
    env = _env()
    ep = recovery_episode(
        env,
        ScriptedExpert(env),
        _policy(),
        TASKS[TASK].instructions["specific"],
        takeover,
        torch.Generator().manual_seed(0),
        2,
    )
    assert ep is not None, "the expert finishes the episode a random policy began"
    assert len(ep["action"]) == env.steps - takeover
    pure = _env()
    pure.reset()
    expert = ScriptedExpert(pure)
    for _ in range(takeover):
        obs, *_ = pure.step(expert.act())
    assert np.abs(ep["state"][0] - obs["state"]).max() > 1e-3, "the first kept frame must be where the policy left it"


def test_recovery_frames_get_the_specific_instruction_and_pretraining_uses_them(tmp_path):
    demos = {
        "external": np.zeros((5, 2, 2, 3), np.uint8),
        "wrist": np.zeros((5, 2, 2, 3), np.uint8),
        "state": np.zeros((5, 6), np.float32),
        "action": np.zeros((5, 5), np.float32),
        "lengths": np.array([3, 2]),
        "episode_task": np.array([0, 0]),
        "tried": np.asarray(2),
        "episode_recovery": np.zeros(2, bool),
    }
    rec = {k: v[:2] for k, v in demos.items() if k in ("external", "wrist", "state", "action")}
    rec.update(lengths=np.array([2]), episode_task=np.array([0]), tried=np.asarray(4))
    ds = ChunkDataset(merge_demos(demos, rec), 2)
    assert ds.n == 7 and ds.frame_recovery.tolist() == [False] * 5 + [True] * 2
    idx = np.arange(7)
    prompts = batch_prompts(ds, idx, np.zeros(7, int), np.zeros(7, bool), [("pool",)], ["specific"])
    assert prompts == ["pool"] * 5 + ["specific"] * 2

    init = save_policy(tmp_path / "init", _policy())
    cfg = PretrainConfig().override(
        out=str(tmp_path / "run"),
        tasks=(TASK,),
        episodes_per_task=1,
        image_size=32,
        chunk_horizon=4,
        workers=1,
        batch_size=8,
        steps=1,
        init=str(init),
        recovery_episodes_per_task=2,
        recovery_num_steps=2,
        recovery_max_takeover=10,
    )
    meta = json.loads((pretrain(cfg, progress=False) / "meta.json").read_text())
    assert 0 < meta["recovery_frames"] < meta["frames"]
    with np.load(tmp_path / "run" / "recovery.npz") as z:
        assert int(z["tried"]) == 2 and z["lengths"].sum() == meta["recovery_frames"]


def test_a_recovery_policy_of_another_resolution_is_refused_before_any_episode(tmp_path):
    """The packaged base sees 64-px images: at --image-size 32 its recovery episodes would fail in a worker with a
    tensor-size traceback after the expert demonstrations; the run is refused first, naming both sizes."""
    cfg = PretrainConfig().override(
        out=str(tmp_path / "run"),
        tasks=("SauceBottlesCrate",),
        episodes_per_task=1,
        image_size=32,
        recovery_episodes_per_task=1,
        recovery_policy="base",
        workers=1,
    )
    with pytest.raises(ValueError, match="recovery policy 'base' sees 64-px images; this run's --image-size is 32"):
        pretrain(cfg, progress=False)
    assert not (tmp_path / "run" / "demos.npz").exists()  # refused before the expert demonstrations
