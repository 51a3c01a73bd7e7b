"""DAgger with chunks (mosar.pretrain.dagger): the expert labels, from a copy of the state, the chunk it would run
there, leaving the policy's env untouched; its frames keep their own chunk labels and the specific
instruction in pretraining."""

import json

import numpy as np
import pytest
import torch

from mosar.pretrain.dagger import dagger_episode, expert_chunk
from mosar.envs.expert import ScriptedExpert
from mosar.envs.tabletop import EnvConfig, TabletopEnv
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy
from mosar.pretrain import (
    ChunkDataset,
    PretrainConfig,
    batch_prompts,
    check_dagger_data,
    policy_rollout_success,
    merge_demos,
    pretrain,
    sample_frames,
)

TASK = "MustardInRightBin"
CFG = BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)


def _env(render=True):
    """On suite v3, whose assisted grasp attaches what the gripper holds (the carry phase reads it)."""
    return TabletopEnv(TASK, EnvConfig(image_size=32, suite="v3"), seed=4000, env_index=1, render=render)


def _to_carrying(env):
    env.reset()
    expert = ScriptedExpert(env)
    while expert.phase != "carry":
        env.step(expert.act(), render=False)
    for _ in range(3):
        env.step(expert.act(), render=False)


def test_the_expert_chunk_comes_from_a_copy_and_leaves_the_env_as_it_was():
    env, shadow = _env(False), _env(False)
    _to_carrying(env)
    assert env.attached == "mustard"
    before = (env.data.qpos.copy(), env.data.qvel.copy(), env.steps, env.attached)
    chunk = expert_chunk(shadow, env, 8)
    assert np.array_equal(env.data.qpos, before[0]) and np.array_equal(env.data.qvel, before[1])
    assert (env.steps, env.attached) == before[2:]
    # independent: the same state reached again in a third env, the resumed expert run there for real
    twin = _env(False)
    _to_carrying(twin)
    expert = ScriptedExpert.resume(twin)
    assert expert.phase == "carry", "holding the bottle high: the resumed expert carries (it does not re-approach)"
    want = []
    for _ in range(8):
        a = expert.act()
        want.append(a)
        twin.step(a, render=False)
    np.testing.assert_allclose(chunk, np.stack(want), atol=1e-6)
    assert chunk[:, 4].min() > 0.9, "the label keeps the gripper closed while carrying"


def test_dagger_frames_keep_their_own_chunks_and_the_specific_instruction(tmp_path):
    torch.manual_seed(0)
    policy = BuiltinVLA(CFG).eval()
    ep = dagger_episode(
        _env(), _env(False), policy, "put the mustard in the right bin", torch.Generator().manual_seed(0), 2
    )
    n = len(ep["action"])
    assert ep["dagger_chunk"].shape == (n, 4, 5) and np.array_equal(ep["action"], ep["dagger_chunk"][:, 0])
    z = lambda k: np.zeros((k, 2, 2, 3), np.uint8)
    demos = {
        "external": z(5),
        "wrist": z(5),
        "state": np.zeros((5, 6), np.float32),
        "action": np.zeros((5, 5), np.float32),
        "lengths": np.array([5]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
    }
    dag = {
        "external": z(3),
        "wrist": z(3),
        "state": np.zeros((3, 6), np.float32),
        "action": np.ones((3, 5), np.float32),
        "dagger_chunk": np.arange(3 * 4 * 5, dtype=np.float32).reshape(3, 4, 5),
        "lengths": np.array([3]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
    }
    ds = ChunkDataset(merge_demos(demos, dag, "episode_dagger"), 4)
    got = ds.chunk(np.array([0, 5, 6, 7]))
    assert np.array_equal(got[0], np.zeros((4, 5))) and np.array_equal(got[1:], dag["dagger_chunk"])
    assert (
        batch_prompts(ds, np.arange(8), np.zeros(8, int), np.zeros(8, bool), [("pool",)], ["specific"])
        == ["pool"] * 5 + ["specific"] * 3
    )

    init = save_policy(tmp_path / "init", policy)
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
        dagger_episodes_per_task=1,
        recovery_num_steps=2,
    )
    meta = json.loads((pretrain(cfg, progress=False) / "meta.json").read_text())
    assert 0 < meta["dagger_frames"] < meta["frames"]


def test_a_dagger_share_draws_that_share_of_each_batch_from_the_dagger_frames():
    z = lambda k: np.zeros((k, 2, 2, 3), np.uint8)
    demos = {
        "external": z(90),
        "wrist": z(90),
        "state": np.zeros((90, 6), np.float32),
        "action": np.zeros((90, 5), np.float32),
        "lengths": np.array([90]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
    }
    dag = {
        "external": z(10),
        "wrist": z(10),
        "state": np.zeros((10, 6), np.float32),
        "action": np.ones((10, 5), np.float32),
        "dagger_chunk": np.ones((10, 4, 5), np.float32),
        "lengths": np.array([10]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
    }
    ds = ChunkDataset(merge_demos(demos, dag, "episode_dagger"), 4)
    gen = torch.Generator().manual_seed(0)
    for share, want in (
        (0.0, 0.10),
        (0.5, 0.5),
        (0.8, 0.8),
    ):  # share 0: uniform, so the DAgger frames' 10 % of the data
        idx = sample_frames(ds, 20_000, share, gen)
        assert idx.min() >= 0 and idx.max() < ds.n
        got = ds.frame_dagger[idx].mean()
        assert abs(got - want) < 0.02, (share, got)
        assert len(np.unique(idx[ds.frame_dagger[idx]])) == 10 and len(np.unique(idx[~ds.frame_dagger[idx]])) == 90


def test_dagger_success_is_each_tasks_share_of_successful_rollouts():
    dag = {"episode_success": np.array([1, 0, 0, 1, 1, 1, 0], bool), "episode_task": np.array([0, 0, 0, 1, 1, 2, 2])}
    got = policy_rollout_success(dag, ("a", "b", "c", "d"))
    want = {}
    for i, t in enumerate("abcd"):  # independent: count by hand over the episodes
        mine = [s for s, k in zip(dag["episode_success"], dag["episode_task"]) if k == i]
        if mine:
            want[t] = sum(mine) / len(mine)
    assert got.keys() == want.keys() and all(abs(got[t] - want[t]) < 1e-12 for t in want)


@pytest.mark.slow
def test_a_dagger_round_records_its_rollouts_success_and_aggregates_earlier_rounds(tmp_path):
    torch.manual_seed(0)
    init = save_policy(tmp_path / "init", BuiltinVLA(CFG).eval())
    base = dict(
        tasks=(TASK,),
        episodes_per_task=1,
        image_size=32,
        chunk_horizon=4,
        workers=1,
        batch_size=8,
        steps=1,
        init=str(init),
        dagger_episodes_per_task=1,
        recovery_num_steps=2,
    )
    first = json.loads(
        (
            pretrain(PretrainConfig().override(out=str(tmp_path / "r1"), **base), progress=False) / "meta.json"
        ).read_text()
    )
    with np.load(tmp_path / "r1" / "dagger.npz") as z:
        assert z["episode_success"].shape == z["lengths"].shape == (1,)
        assert first["dagger_policy_rollout_success"] == {TASK: float(z["episode_success"][0])}
        assert (
            first["dagger_policy"] == str(init)
            and [str(t) for t in z["tasks"]] == [TASK]
            and str(z["suite"]) == PretrainConfig().suite
        )
    again = PretrainConfig().override(
        out=str(tmp_path / "r2"),
        dagger_seed=4001,
        dagger_share=0.5,
        dagger_data=(str(tmp_path / "r1" / "dagger.npz"),),
        **base,
    )
    second = json.loads((pretrain(again, progress=False) / "meta.json").read_text())
    with np.load(tmp_path / "r2" / "dagger.npz") as z:
        mine = int(z["lengths"].sum())
    assert second["dagger_frames"] == mine + first["dagger_frames"]
    r1 = str(tmp_path / "r1" / "dagger.npz")
    refusals = [
        (dict(dagger_data=(r1, r1)), "twice"),
        (dict(dagger_data=(str(tmp_path / "r1" / "demos.npz"),)), "no DAgger chunk"),
        (dict(dagger_data=(r1,), image_size=48), "32 x 32 images"),
        (dict(dagger_data=(r1,), chunk_horizon=8), "chunks of 4"),
        (dict(dagger_data=(r1,), tasks=(TASK, "MustardInLeftBin")), "collected for tasks"),
        (
            dict(dagger_data=(r1,), suite="v1" if PretrainConfig().suite != "v1" else "v2"),
            f"suite {PretrainConfig().suite}",
        ),
        (dict(dagger_data=(r1,), out=str(tmp_path / "r1")), "own dagger.npz"),
    ]
    for change, message in refusals:  # each before any collection (the run dir stays empty of new files)
        cfg = PretrainConfig().override(
            **{**base, "out": str(tmp_path / "bad"), "init": "", "dagger_episodes_per_task": 0, **change}
        )
        with pytest.raises(ValueError, match=message):
            check_dagger_data(cfg)
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):
        PretrainConfig().override(dagger_data=("nowhere.npz",))
    with pytest.raises(ValueError, match="dagger_share 0.5 needs DAgger frames"):
        PretrainConfig().override(dagger_share=0.5)


def test_frames_of_several_dagger_files_keep_each_files_own_chunk_labels():
    z = lambda k: np.zeros((k, 2, 2, 3), np.uint8)
    part = lambda n, value: {
        "external": z(n),
        "wrist": z(n),
        "state": np.zeros((n, 6), np.float32),
        "action": np.full((n, 5), value, np.float32),
        "lengths": np.array([n]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
        "dagger_chunk": value + np.arange(n * 4 * 5, dtype=np.float32).reshape(n, 4, 5) / 1000,
    }
    demos = {k: v for k, v in part(5, 0.0).items() if k != "dagger_chunk"}
    files = [part(3, 10.0), part(2, 20.0), part(4, 30.0)]
    merged = demos
    for f in files:
        merged = merge_demos(merged, f, "episode_dagger")
    ds = ChunkDataset(merged, 4)
    start = 5
    for f in files:  # independent: each file's frames sit after the earlier ones, in order
        n = len(f["action"])
        np.testing.assert_array_equal(ds.chunk(np.arange(start, start + n)), f["dagger_chunk"])
        start += n
