"""gymnasium: every task registered, passing gymnasium's env checker; seeds give the suite's layouts."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mosar.gym  # noqa: F401 -- registers the ids
from mosar.envs.expert import ScriptedExpert
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import EnvConfig, TabletopEnv


def test_every_task_is_registered_and_one_passes_the_env_checker():
    for task in TASKS:
        assert f"mosar/{task}-v1" in gym.registry and f"mosar/{task}-v3" in gym.registry
    for v in ("v1", "v2", "v3"):  # the id's version is the suite version the env runs
        assert gym.make(f"mosar/SauceBottlesCrate-{v}", image_size=32).unwrapped.env.config.suite == v
    env = gym.make("mosar/SauceBottlesCrate-v1", image_size=32, time_limit=24, chunk_horizon=4)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and obs["external"].shape == (32, 32, 3)
    assert env.action_space.shape == (4, 5)
    with pytest.raises(ValueError, match="action chunk must have shape"):
        env.step(np.zeros((4, 3)))
    env.close()
    env = gym.make("mosar.gym:mosar/BowlStackingLeftOnRight-v1", image_size=32, render_mode="rgb_array", render_size=48)
    env.reset(seed=0)
    assert env.render().shape == (48, 48, 3)


def test_a_seed_gives_the_suites_layout_and_the_expert_succeeds_through_gym():
    env = gym.make(
        "mosar/MustardInRightBin-v3", image_size=32, chunk_horizon=1, instruction="put the mustard in the right bin"
    )
    obs, _ = env.reset(seed=7)
    ref = TabletopEnv("MustardInRightBin", EnvConfig(image_size=32, suite="v3"), seed=7, env_index=0)
    np.testing.assert_array_equal(obs["external"], ref.reset()["external"])
    assert obs["instruction"] == "put the mustard in the right bin"
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(again["external"], obs["external"])
    expert, done, info = ScriptedExpert(env.unwrapped.env), False, {}
    while not done:
        _, reward, terminated, truncated, info = env.step(expert.act()[None].astype(np.float32))
        done = terminated or truncated
    assert terminated and reward == 1.0 and info["outcome"] == "success"


def test_vector_env_gives_each_sub_env_its_own_layout():
    vec = gym.make_vec(
        "mosar/SauceBottlesCrate-v1", num_envs=2, vectorization_mode="sync", image_size=32, chunk_horizon=2
    )
    obs, _ = vec.reset(seed=11)
    assert obs["external"].shape == (2, 32, 32, 3)
    assert not np.array_equal(obs["external"][0], obs["external"][1])
    obs, reward, term, trunc, _ = vec.step(np.zeros((2, 2, 5), np.float32))
    assert reward.shape == (2,) and obs["state"].shape == (2, 6)
    vec.close()
