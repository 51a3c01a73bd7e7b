"""The environment-suite seam: what the trainer, the evaluation protocols and the env workers need from a benchmark.

A **suite** is a catalogue of tasks (each with its instructions, split and prompt pools) and a factory of envs;
an **env** is one task instance the env workers drive: reset by (task, layout seed, env index, episode), stepped
one action chunk at a time. The built-in MuJoCo tabletop suite (:class:`TabletopSuite`) implements it; so does
any object with the same members (``docs/envs.md`` shows how to add one). Suites travel to env worker processes
and Ray actors by pickling, so they are small frozen dataclasses that build their envs inside the worker.

``get_suite`` names them: ``tabletop`` (the built-in suite, its version in ``EnvConfig.suite``) or
``package.module:factory``, a callable that takes the env settings (``EnvConfig``: camera size, cameras, time
limit, control rate) and returns a suite.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import import_module
from typing import TYPE_CHECKING, Any, Literal, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from mosar.data import Prompt, TaskPrompts, task_prompts
from mosar.envs.scenes import GOAL_SWAP, OOD_TASKS, TASKS, TRAINING_TASKS, get_task

if TYPE_CHECKING:  # lazy: types only (the env classes load MuJoCo, only inside the workers)
    from mosar.envs.tabletop import EnvConfig  # lazy: a type only
    from mosar.envs.vector import EnvSpec  # lazy: a type only (vector imports this module)

Split = Literal["train", "ood", "mirror"]
#: the instruction levels every task names (Table A4): a vague, the default and a specific (teacher) one
LEVELS = ("vague", "default", "specific")


@dataclass(frozen=True)
class SuiteTask:
    """One task of a suite, as the trainer and the protocols see it."""

    name: str
    instructions: Mapping[str, str]
    """vague / default / specific: the default is what an env shows without a prompt, specific the teacher's"""
    split: Split = "train"
    """train (trained on, has prompt pools) | ood (unseen tasks) | mirror (a training task's goal swapped)"""
    prompts: TaskPrompts | None = None
    """train / unseen paraphrase pools (App. A.7); None for a task that is not trained on"""


@runtime_checkable
class SuiteEnv(Protocol):
    """One env, as the env workers drive it (``mosar.envs.vector.EnvGroup``)."""

    succeeded: bool
    """the episode has succeeded (at the last chunk or before)"""
    steps: int
    """control steps since the reset"""
    also_result: dict
    """at the episode's end: {task: success} of the extra scorers its EnvSpec named (goal swap), else {}"""
    outcome: str
    """at the episode's end: why it ended (mosar.envs.outcomes, "" where the suite cannot tell), else \"\""""

    def reset(self, instruction: str | None = None, episode: int | None = None) -> dict:
        """Start the env index's ``episode``-th episode (None: the next one); the observation."""
        ...

    def step_chunk(self, actions: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """Run an (H, action_dim) chunk, stopping at the episode's end: (obs, reward, terminated, truncated,
        info with ``success``, ``executed`` control steps and ``steps`` since the reset)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Suite(Protocol):
    """A benchmark: its tasks and the envs that run them."""

    name: str
    action_dim: int
    state_dim: int
    cameras: tuple[str, ...]
    """the image keys of an observation (each uint8 (S, S, 3)); beside them ``state`` and ``instruction``"""

    def tasks(self, split: Split | None = None) -> tuple[str, ...]:
        """Task names, all or of one split, in a fixed order."""
        ...

    def task(self, name: str) -> SuiteTask:
        """The task called ``name``; an unknown name raises a ValueError listing the known ones."""
        ...

    def goal_swap(self) -> Mapping[str, str]:
        """Training task -> its mirror (the same scene, another goal); empty where the suite has none."""
        ...

    def make_env(self, spec: EnvSpec, seed: int, render: bool) -> SuiteEnv:
        """The env of ``spec`` (its layout from ``spec.seed`` or ``seed`` and ``spec.env_index``); called inside
        the env worker, so heavy imports belong here."""
        ...


SUITE_MEMBERS = ("name", "action_dim", "state_dim", "cameras", "tasks", "task", "goal_swap", "make_env")


def unknown_task(name: Any, known: Sequence[str]) -> ValueError:
    return ValueError(f"unknown task {name!r}; known tasks: {', '.join(known)}")


@dataclass(frozen=True)
class TabletopSuite:
    """The built-in MuJoCo tabletop suite (the paper's RoboLab tasks mirrored, ``mosar.envs.scenes``)."""

    config: EnvConfig | None = None
    """env settings (None: the default EnvConfig, built in the worker)"""
    name: str = "tabletop"
    action_dim: int = 5
    state_dim: int = 6
    cameras: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if not self.cameras:
            object.__setattr__(
                self, "cameras", self.config.cameras if self.config is not None else ("external", "wrist")
            )

    def tasks(self, split: Split | None = None) -> tuple[str, ...]:
        if split is None:
            return tuple(TASKS)
        return {"train": TRAINING_TASKS, "ood": OOD_TASKS}.get(split) or tuple(
            t for t, s in TASKS.items() if s.split == split
        )

    def task(self, name: str) -> SuiteTask:
        spec = get_task(name)
        return SuiteTask(
            spec.name, dict(spec.instructions), spec.split, task_prompts(name) if name in TRAINING_TASKS else None
        )

    def goal_swap(self) -> Mapping[str, str]:
        return dict(GOAL_SWAP)

    def make_env(self, spec: EnvSpec, seed: int, render: bool) -> SuiteEnv:
        from mosar.envs.tabletop import TabletopEnv  # lazy: MuJoCo loads in the env workers

        return TabletopEnv(
            spec.task,
            self.config,
            seed=seed if spec.seed is None else spec.seed,
            env_index=spec.env_index,
            distractors=spec.distractors,
            render=render,
            also_score=spec.also_score,
        )


def as_suite(suite_or_config: Any) -> Suite:
    """A suite from what the env backends are given: a Suite as it is; an EnvConfig or None: the built-in
    suite with those settings. Anything else is refused, naming what it lacks."""
    if isinstance(suite_or_config, Suite):
        return suite_or_config
    if suite_or_config is None or type(suite_or_config).__name__ == "EnvConfig":
        return TabletopSuite(suite_or_config)
    missing = [m for m in SUITE_MEMBERS if not hasattr(suite_or_config, m)]
    raise TypeError(f"{type(suite_or_config).__name__} is not an env suite: it lacks {', '.join(missing)}")


def get_suite(name: str = "tabletop", config: EnvConfig | None = None) -> Suite:
    """The suite called ``name``: ``tabletop`` (built in) or ``package.module:factory``, a callable taking the env
    settings and returning a suite. A bad name is a ValueError naming it, before any env starts."""
    if name == "tabletop":
        return TabletopSuite(config)
    if not isinstance(name, str) or name.count(":") != 1 or not all(name.split(":")):
        raise ValueError(f"unknown env suite {name!r}: 'tabletop' (built in) or 'package.module:factory'")
    module, attr = name.split(":")
    try:
        factory = getattr(import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"env suite {name!r}: cannot load {attr!r} from {module!r} ({err})") from None
    return as_suite(factory(config))


def check_tasks(suite: Suite, tasks: Sequence[str]) -> None:
    """Refuse a task the suite does not have, listing the ones it has."""
    known = suite.tasks()
    for t in tasks:
        if t not in known:
            raise unknown_task(t, known)


def train_prompts(suite: Suite, task: str) -> tuple[Prompt, ...]:
    """The training prompt pool of ``task``; a task without one is refused, naming it."""
    p = suite.task(task).prompts
    if p is None or not p.train:
        raise ValueError(f"task {task!r} of suite {suite.name!r} has no training prompts to train on")
    return p.train


def run_chunk(env, actions: np.ndarray, step, failure: str = "") -> tuple[int, bool, bool]:
    """Run ``step(action) -> success`` over a chunk's actions until the episode ends: success, or ``env.steps``
    reaching ``env.time_limit``. Counts ``env.steps``; at the end sets ``env.succeeded`` and ``env.outcome``
    (``success`` or ``failure``). Returns (control steps executed, terminated, truncated)."""
    executed, terminated, truncated = 0, False, False
    for a in actions:
        terminated = bool(step(a))
        env.steps += 1
        executed += 1
        truncated = not terminated and env.steps >= env.time_limit
        if terminated or truncated:
            env.succeeded = terminated
            env.outcome = "success" if terminated else failure
            break
    return executed, terminated, truncated


def check_policy_fits(suite: Suite, policy) -> None:
    """Refuse a policy whose action or state size is not the suite's, before any env starts (a policy without
    the attribute, e.g. a remote one, is not checked on it)."""
    acts = getattr(policy, "action_dim", None)
    if acts is not None and acts != suite.action_dim:
        raise ValueError(f"the policy acts in {acts}-d actions; suite {suite.name!r} takes {suite.action_dim}-d")
    state = getattr(getattr(policy, "cfg", None), "state_dim", None)
    if state is not None and state != suite.state_dim:
        raise ValueError(f"the policy reads a {state}-d state; suite {suite.name!r} gives {suite.state_dim}-d")
