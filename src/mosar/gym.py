"""The tabletop suite as gymnasium environments (optional extra ``[gym]``).

    import gymnasium as gym
    import mosar.gym  # registers mosar/<Task>-vN for every task and suite version N (v1: the packaged bases')
    env = gym.make("mosar/SauceBottlesCrate-v1", instruction="put the red bottle in the crate")
    vec = gym.make_vec("mosar/MustardInRightBin-v1", num_envs=8, vectorization_mode="async")

Observation: ``Dict(external, wrist: uint8 (S, S, 3); state: float32 (6,); instruction: Text)``. Action:
a chunk ``Box(-1, 1, (H, 5))`` of normalised end-effector targets (x, y, z, yaw, gripper), executed
until the chunk ends or the episode does; reward 1 on success, which terminates; the time limit
truncates. ``reset(seed=s)`` gives the layout of (s, env_index) and its first episode; a reset without a
seed gives that layout's next episode (App. A.1), as the suite's own API does, which stays unchanged.
``info`` carries ``success``, ``steps``, ``executed`` and, at the end, ``outcome``."""

from __future__ import annotations

import json
import string

import gymnasium
import numpy as np
from gymnasium import spaces

from mosar.data import prompt_sets
from mosar.envs.pretrain_instructions import pretrain_instructions
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import ACTION_DIM, STATE_DIM, EnvConfig, TabletopEnv, layout_for_env
from mosar.suites import SUITE, SUITES, check_suite


def _charset(extra: str = "") -> str:
    """Printable ASCII plus every character of the packaged prompt sets, instructions and ``extra``."""
    texts = [json.dumps(prompt_sets(), ensure_ascii=False), extra]
    texts += [i for t in TASKS for i in pretrain_instructions(t)]
    texts += [i for t in TASKS.values() for i in t.instructions.values()]
    return "".join(sorted(set(string.printable) | {c for t in texts for c in t}))


class TabletopGymEnv(gymnasium.Env):
    """One task instance of the suite behind gymnasium's API."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        task: str,
        instruction: str | None = None,
        chunk_horizon: int = 8,
        image_size: int = 64,
        time_limit: int = 150,
        distractors: bool = False,
        env_index: int = 0,
        render_mode: str | None = None,
        render_size: int = 256,
        suite: str = SUITE,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if chunk_horizon < 1:
            raise ValueError(f"chunk_horizon must be >= 1, got {chunk_horizon}")
        self.env = TabletopEnv(
            task,
            EnvConfig(image_size=image_size, time_limit=time_limit, suite=suite),
            seed=0,
            env_index=env_index,
            distractors=distractors,
            instruction=instruction,
        )
        self.render_mode, self.render_size = render_mode, render_size
        image = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {
                "external": image,
                "wrist": image,
                "state": spaces.Box(
                    -2.0, 2.0, (STATE_DIM,), np.float32
                ),  # normalised TCP xyz (beyond +-1 at the joint limits), sin/cos yaw, opening
                "instruction": spaces.Text(max_length=512, min_length=1, charset=_charset(instruction or "")),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (chunk_horizon, ACTION_DIM), np.float32)

    def _obs(self, obs: dict) -> dict:
        return {
            "external": obs["external"],
            "wrist": obs["wrist"],
            "state": obs["state"],
            "instruction": obs["instruction"],
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        episode = options.get("episode")
        if seed is not None:
            self.env.seed = int(seed)
            self.env.layout = layout_for_env(self.env.scene, self.env.seed, self.env.env_index, self.env.config)
            episode = 0 if episode is None else episode
        obs = self.env.reset(instruction=options.get("instruction"), episode=episode)
        return self._obs(obs), {
            "layout_seed": self.env.seed,
            "env_index": self.env.env_index,
            "episode": self.env.reset_count - 1,
        }

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step_chunk(action)
        if terminated or truncated:
            info = dict(info, outcome=self.env.outcome)
        return self._obs(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.env.render("external", self.render_size)
        return None

    def close(self) -> None:
        self.env.close()


def env_id(task: str, suite: str = SUITE) -> str:
    """``mosar/<Task>-v<n>``: the id's version is the suite version (``mosar.suites``) the env runs."""
    return f"mosar/{task}-{check_suite(suite)}"


def register_envs() -> None:
    """Register ``mosar/<Task>-vN`` for every task and suite version N (idempotent): ``-v1`` is suite v1 (the
    packaged bases' and the default), ``-v3`` the newest."""
    for suite in SUITES:
        for task in TASKS:
            if env_id(task, suite) not in gymnasium.registry:
                gymnasium.register(
                    env_id(task, suite),
                    entry_point="mosar.gym:TabletopGymEnv",
                    kwargs={"task": task, "suite": suite},
                    disable_env_checker=True,
                )


register_envs()
