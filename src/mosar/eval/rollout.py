"""Closed-loop evaluation episodes of a policy on an env suite (the built-in tabletop one by default): batched
inference in this process, envs in worker processes, the deterministic sampler (App. A.6)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from mosar.policy.act import executed_steps, policy_actions
from mosar.envs.suite import as_suite, check_tasks
from mosar.envs.tabletop import EnvConfig, env_config_for
from mosar.envs.vector import EnvSpec, SubprocEnvs


@dataclass(frozen=True)
class EpisodeRequest:
    """One evaluation episode: a task instance (layout seed and env index) and a prompt."""

    task: str
    prompt: str
    prompt_type: str
    seed: int
    env_index: int
    distractors: bool = False
    protocol: str = ""
    scorer: str | None = None  # score the episode with another task's predicate (goal swap)

    def env_spec(self):
        """The env this episode runs in."""
        return EnvSpec(self.task, self.env_index, self.distractors, self.seed, (self.scorer,) if self.scorer else ())


@dataclass
class EpisodeResult:
    request: EpisodeRequest
    success: bool
    steps: int
    also_success: dict = field(default_factory=dict)  # extra scorers (goal swap: both bowl scorers)
    outcome: str = ""  # success | wrong_object | wrong_goal | never_grasped | dropped | timeout_holding

    def row(self) -> dict:
        """One line of episodes.csv (fixed columns)."""
        q = self.request
        other = q.scorer or ""
        return {
            "task": q.task,
            "protocol": q.protocol,
            "prompt": q.prompt,
            "prompt_type": q.prompt_type,
            "seed": q.seed,
            "layout": q.env_index,
            "distractors": int(q.distractors),
            "success": int(self.success),
            "steps": self.steps,
            "other_scorer": other,
            "other_success": int(self.also_success.get(other, False)) if other else "",
            "outcome": self.outcome,
        }


def episode_seed(request: EpisodeRequest, noise_seed: int = 0) -> int:
    """A stable seed for one episode's sampler noise, so a result does not depend on which other
    episodes share its batch."""
    import zlib

    key = f"{noise_seed}|{request.task}|{request.prompt}|{request.seed}|{request.env_index}|{int(request.distractors)}"
    return zlib.crc32(key.encode())


def run_episodes(
    policy,
    requests: Sequence[EpisodeRequest],
    env_config=None,
    num_steps: int = 10,
    workers: int | None = None,
    wave: int = 48,
    noise_seed: int = 0,
    progress: bool = True,
    backend=None,
    open_loop_steps: int | None = None,
    sde: tuple[int, float] | None = None,
    on_wave=None,
) -> list[EpisodeResult]:
    """Run every request once, ``wave`` envs at a time; returns results in request order (``on_wave``,
    if given, is called with the results finished so far after every wave). Each chunk's
    first ``open_loop_steps`` actions (default: the policy's, see :func:`executed_steps`) are executed,
    then the policy re-plans. ``sde`` = (J, nu): chunks from the hybrid sampler (see :func:`policy_actions`)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    env_config = env_config or env_config_for(policy)  # an EnvConfig (the built-in suite) or any Suite
    if isinstance(env_config, EnvConfig) and env_config.image_size != policy.cfg.image_size:
        raise ValueError(f"env image size {env_config.image_size} != policy image size {policy.cfg.image_size}")
    suite = as_suite(env_config)
    check_tasks(suite, [r.task for r in requests] + [r.scorer for r in requests if r.scorer])
    k_exec = executed_steps(policy, open_loop_steps)
    policy.eval()
    results: list[EpisodeResult | None] = [None] * len(requests)
    own = backend is None
    with Progress(
        TextColumn("evaluating"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not progress,
        transient=True,
    ) as bar:
        tid = bar.add_task("episodes", total=len(requests))
        for start in range(0, len(requests), wave):
            batch = list(requests[start : start + wave])
            specs = [r.env_spec() for r in batch]
            if backend is None:
                backend = SubprocEnvs(specs, suite, num_workers=workers)
            else:
                backend.reconfigure(specs)
            obs = backend.reset([r.prompt for r in batch])
            gens = [torch.Generator().manual_seed(episode_seed(r, noise_seed)) for r in batch]
            active = np.ones(len(batch), dtype=bool)
            outcome = [(False, 0, {}, "")] * len(batch)
            while active.any():
                idx = np.nonzero(active)[0]
                acts = np.zeros((len(batch), policy.chunk_horizon, policy.action_dim))
                acts[idx] = policy_actions(
                    policy, obs, [batch[i].prompt for i in idx], [gens[i] for i in idx], num_steps, idx, sde=sde
                )
                step = backend.step_chunk(np.ascontiguousarray(acts[:, :k_exec]))
                obs = step.obs
                for i in idx:
                    if step.terminated[i] or step.truncated[i]:
                        active[i] = False
                        outcome[i] = (bool(step.success[i]), int(step.steps[i]), dict(step.also[i]), step.outcome[i])
            for i, r in enumerate(batch):
                results[start + i] = EpisodeResult(r, *outcome[i])
            bar.advance(tid, len(batch))
            if on_wave is not None:
                on_wave([x for x in results if x is not None])
    if own and backend is not None:
        backend.close()
    return results  # type: ignore[return-value]
