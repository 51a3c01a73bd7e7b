"""Success-filtered self-imitation (mosar.pretrain.self_imitation): the policy's own episodes, labelled with the
actions the env executed, kept only when they succeed, and taught under the specific instruction."""

import json

import numpy as np
import pytest
import torch

from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import EnvConfig, TabletopEnv
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import load_policy, packaged_base, save_policy
from mosar.pretrain import ChunkDataset, PretrainConfig, batch_prompts, merge_demos, pretrain
from mosar.pretrain.self_imitation import collect_self_job, self_episode

TASK = "MustardInRightBin"
CFG = BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)
PROMPT = TASKS[TASK].instructions["specific"]


def _policy():
    torch.manual_seed(0)
    return BuiltinVLA(CFG).eval()


def _env(suite="v3", image_size=32, index=1):
    return TabletopEnv(TASK, EnvConfig(image_size=image_size, suite=suite), seed=5000, env_index=index)


def test_the_labels_are_the_actions_the_env_executed():
    ep = self_episode(_env(), _policy(), PROMPT, torch.Generator().manual_seed(0), 2, 1, 0.5)
    replay = _env()
    obs = replay.reset(instruction=PROMPT)
    for i, a in enumerate(ep["action"]):  # the same env, driven by the labels alone, passes through the frames
        assert np.abs(obs["state"] - ep["state"][i]).max() < 1e-5, f"frame {i} is not where the labels lead"
        obs, *_ = replay.step(a)
    assert len(ep["action"]) == replay.steps and ep["success"] == bool(replay.succeeded)


def test_the_hybrid_sampler_explores_and_noise_zero_is_the_deterministic_policy():
    det = self_episode(_env(), _policy(), PROMPT, torch.Generator().manual_seed(0), 2, 1, 0.0)
    det2 = self_episode(_env(), _policy(), PROMPT, torch.Generator().manual_seed(0), 2, 1, 0.0)
    noisy = self_episode(_env(), _policy(), PROMPT, torch.Generator().manual_seed(0), 2, 1, 0.5)
    np.testing.assert_array_equal(det["action"], det2["action"])  # one computation repeated
    n = min(len(det["action"]), len(noisy["action"]))
    assert np.abs(det["action"][:n] - noisy["action"][:n]).max() > 1e-2, "noise > 0 must change the rollout"


def test_only_successful_episodes_are_kept_and_every_rollouts_success_is_recorded():
    # the packaged base succeeds on some mustard layouts (and fails on others) under exploration, in its own suite
    policy = load_policy(packaged_base()).eval()
    suite, size = policy.cfg.suite, policy.cfg.image_size
    cfg = PretrainConfig().override(
        tasks=(TASK,),
        suite=suite,
        image_size=size,
        init=str(packaged_base()),
        self_episodes_per_task=6,
        recovery_num_steps=4,
        self_window=2,
        self_noise=0.5,
    )
    part = collect_self_job((TASK, list(range(6)), cfg))
    ok = part["episode_success"]
    assert ok.shape == (6,) and part["tried"] == 6
    assert 0 < ok.sum() < len(ok), "the packaged base succeeds on some of these mustard layouts, not all"
    assert len(part["lengths"]) == ok.sum() and part["action"].shape[0] == part["lengths"].sum()
    first = int(np.flatnonzero(ok)[0])  # the first kept episode is that env index's own rollout, re-run here
    gen = torch.Generator().manual_seed(
        int(np.random.default_rng([cfg.self_imitation.self_seed, first, 17]).integers(0, 2**31))
    )
    env = TabletopEnv(TASK, EnvConfig(image_size=size, suite=suite), seed=cfg.self_imitation.self_seed, env_index=first)
    again = self_episode(
        env,
        policy,
        PROMPT,
        gen,
        cfg.recovery.recovery_num_steps,
        cfg.self_imitation.self_window,
        cfg.self_imitation.self_noise,
    )
    assert again["success"] and len(again["action"]) == part["lengths"][0]
    np.testing.assert_allclose(again["action"], part["action"][: part["lengths"][0]], atol=1e-5)


def test_self_frames_get_the_specific_instruction_and_pretraining_records_the_rollouts(tmp_path):
    demos = {
        "external": np.zeros((5, 2, 2, 3), np.uint8),
        "wrist": np.zeros((5, 2, 2, 3), np.uint8),
        "state": np.zeros((5, 6), np.float32),
        "action": np.arange(25, dtype=np.float32).reshape(5, 5),
        "lengths": np.array([3, 2]),
        "episode_task": np.array([0, 0]),
        "tried": np.asarray(2),
    }
    own = {k: v[:3] + 100 for k, v in demos.items() if k in ("external", "wrist", "state", "action")}
    own.update(lengths=np.array([3]), episode_task=np.array([0]), tried=np.asarray(4))
    ds = ChunkDataset(merge_demos(demos, own, "episode_self"), 2)
    assert ds.frame_self.tolist() == [False] * 5 + [True] * 3 and not ds.frame_recovery.any()
    prompts = batch_prompts(ds, np.arange(8), np.zeros(8, int), np.zeros(8, bool), [("pool",)], ["specific"])
    assert prompts == ["pool"] * 5 + ["specific"] * 3
    np.testing.assert_array_equal(ds.chunk(np.array([5]))[0], own["action"][:2])  # chunks from its own actions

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
        recovery_num_steps=2,
    )
    meta = json.loads((pretrain(cfg, progress=False) / "meta.json").read_text())
    assert meta["self_frames"] == 0 and meta["self_policy"] == ""
    with pytest.raises(ValueError, match="self-imitation needs"):
        PretrainConfig().override(self_episodes_per_task=2)
    with pytest.raises(ValueError, match="self_window must be in .*got 11"):
        PretrainConfig().override(init=str(init), self_episodes_per_task=2, self_window=11)
    with pytest.raises(ValueError, match="self_noise must be .*got nan"):
        PretrainConfig().override(init=str(init), self_episodes_per_task=2, self_noise=float("nan"))
    with pytest.raises(ValueError, match="self_episodes_per_task must be >= 0, got -1"):
        PretrainConfig().override(self_episodes_per_task=-1)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        PretrainConfig().override(self_policy="nowhere")
