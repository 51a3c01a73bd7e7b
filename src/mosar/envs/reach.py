"""A small suite without MuJoCo, the env seam's worked example (``docs/envs.md``): reach a coloured goal.

A point moves in the unit square toward the (x, y) an action commands, at most ``SPEED`` per control step; the
episode succeeds when it is within ``RADIUS`` of its task's goal. Two tasks share one scene (a red and a blue
square) and differ by which square to reach, so the instruction decides the task, as in the tabletop suite. The
images are drawn with numpy (the goal squares and the point), the state is the point's position padded to the
policy's state size. It is a real env, small enough for a test to train on, and the
shape of an adapter for an external benchmark: ``--env-suite mosar.envs.reach:suite``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from mosar.data import Prompt, TaskPrompts
from mosar.envs.suite import Split, SuiteTask, run_chunk, unknown_task

SPEED = 0.08  # largest move per control step (unit square)
RADIUS = 0.12  # success: the point within this distance of its goal
GOALS = {"ReachRed": (0.25, 0.7), "ReachBlue": (0.75, 0.3)}
COLOURS = {"ReachRed": (220, 40, 40), "ReachBlue": (40, 60, 220)}
_TYPES = ("S-PROP", "S-LANG", "S-MO", "S-AFF", "S-INT")


def _prompts(task: str, colour: str) -> TaskPrompts:
    words = (
        [f"reach the {colour} square", f"go to the {colour} one"],
        [f"move to the {colour} target", f"touch the {colour} mark"],
        [f"the {colour} square, reach it", f"head for the {colour} box"],
        [f"get to the {colour} patch", f"point at the {colour} square"],
        [f"could you reach the {colour} square", f"please go to the {colour} target"],
    )
    unseen = (f"travel to the {colour} square", f"approach the {colour} goal", f"find the {colour} tile")
    specific = f"move the point onto the {colour} square"
    return TaskPrompts(
        task=task,
        teacher=specific,
        opsd_s_student=f"go {colour}",
        train=tuple(Prompt(t, ty) for ty, pair in zip(_TYPES, words) for t in pair),
        unseen=tuple(Prompt(t, _TYPES[i]) for i, t in enumerate(unseen)),
        instructions={"vague": f"go {colour}", "default": f"reach the {colour} square", "specific": specific},
    )


class ReachEnv:
    """One env of the reach suite (the members ``mosar.envs.suite.SuiteEnv`` names)."""

    def __init__(self, task: str, seed: int, env_index: int, image_size: int, time_limit: int, render: bool) -> None:
        self.task, self.goal = task, np.array(GOALS[task])
        self.seed, self.env_index, self.image_size, self.time_limit, self._render = (
            seed,
            env_index,
            image_size,
            time_limit,
            render,
        )
        self.instruction = _prompts(task, task[5:].lower()).instructions["default"]
        self.reset_count, self.steps, self.succeeded = 0, 0, False
        self.also_result: dict = {}
        self.outcome = ""
        self.pos = np.zeros(2)

    def reset(self, instruction: str | None = None, episode: int | None = None) -> dict:
        if episode is not None:
            self.reset_count = int(episode)
        if instruction is not None:
            self.instruction = instruction
        rng = np.random.default_rng([self.seed, self.env_index, 3, self.reset_count])
        self.reset_count += 1
        self.pos = rng.uniform(0.1, 0.9, size=2)
        self.steps, self.succeeded, self.outcome = 0, False, ""
        return self.observation()

    def step_chunk(self, actions: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        acts = np.asarray(actions, dtype=np.float64)
        if acts.ndim != 2 or acts.shape[1] != ReachSuite.action_dim or not np.all(np.isfinite(acts)):
            raise ValueError(f"action chunk must be finite with shape (H, {ReachSuite.action_dim}), got {acts.shape}")
        executed, terminated, truncated = run_chunk(self, acts, self._step, failure="never_grasped")
        info = {"success": self.succeeded, "executed": executed, "steps": self.steps}
        return self.observation(), float(terminated), terminated, truncated, info

    def _step(self, a: np.ndarray) -> bool:
        """One control step toward the commanded (x, y); whether the point is at its goal."""
        target = (np.clip(a[:2], -1, 1) + 1) / 2  # [-1, 1] -> the unit square
        move = target - self.pos
        self.pos = self.pos + move * min(1.0, SPEED / max(float(np.linalg.norm(move)), 1e-9))
        return bool(np.linalg.norm(self.pos - self.goal) < RADIUS)

    def observation(self) -> dict:
        obs = {"state": np.array([*(2 * self.pos - 1), 0, 0, 1, 0], dtype=np.float32), "instruction": self.instruction}
        if self._render:
            s = self.image_size
            img = np.full((s, s, 3), 90, dtype=np.uint8)
            for task, (gx, gy) in GOALS.items():
                a, b = int((gx - RADIUS) * s), int((gx + RADIUS) * s)
                c, d = int((gy - RADIUS) * s), int((gy + RADIUS) * s)
                img[c:d, a:b] = COLOURS[task]
            x, y = (self.pos * (s - 1)).astype(int)
            img[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2] = 255
            obs["external"] = img
            obs["wrist"] = img[::-1].copy()
        return obs

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class ReachSuite:
    """The reach suite (the members ``mosar.envs.suite.Suite`` names)."""

    image_size: int = 64
    time_limit: int = 48
    name: str = "reach"
    action_dim: int = 5
    state_dim: int = 6
    cameras: tuple[str, ...] = field(default=("external", "wrist"))

    def tasks(self, split: Split | None = None) -> tuple[str, ...]:
        return tuple(GOALS) if split in (None, "train") else ()

    def task(self, name: str) -> SuiteTask:
        if name not in GOALS:
            raise unknown_task(name, tuple(GOALS))
        p = _prompts(name, name[5:].lower())
        return SuiteTask(name, p.instructions, "train", p)

    def goal_swap(self) -> Mapping[str, str]:
        return {}

    def make_env(self, spec, seed: int, render: bool) -> ReachEnv:
        seed = seed if spec.seed is None else spec.seed
        return ReachEnv(spec.task, seed, spec.env_index, self.image_size, self.time_limit, render)


def suite(config=None) -> ReachSuite:
    """``--env-suite mosar.envs.reach:suite``: the policy's camera size and episode length from ``config``."""
    if config is None:
        return ReachSuite()
    return ReachSuite(image_size=config.image_size, time_limit=config.time_limit)
