"""Suite tools behind the CLI: evaluate the scripted expert in parallel, record an episode."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Sequence

from mosar.envs.expert import run_expert_episode
from mosar.envs.scenes import TRAINING_TASKS, get_task
from mosar.envs.tabletop import TabletopEnv, env_config_for
from mosar.envs.vector import stack_obs
from mosar.policy.act import policy_actions
from mosar.policy.checkpoint import load_policy


@dataclass
class ExpertCell:
    task: str
    distractors: bool
    episodes: int
    successes: int
    mean_steps: float

    @property
    def rate(self) -> float:
        return self.successes / max(self.episodes, 1)


def _expert_job(args) -> tuple[str, bool, list[tuple[bool, int]]]:
    task, distractors, indices, seed, config = args
    out = []
    for i in indices:
        env = TabletopEnv(task, config, seed=seed, env_index=i, distractors=distractors, render=False)
        out.append(run_expert_episode(env))
        env.close()
    return task, distractors, out


def evaluate_expert(
    tasks: Sequence[str],
    episodes: int,
    seed: int = 0,
    workers: int | None = None,
    distractor_variants: bool = True,
    config=None,
    progress: bool = True,
) -> list[ExpertCell]:
    """Success of the scripted expert per task (and distractor variant of the training tasks);
    episode i uses env index i (its own layout) and its first reset."""
    for t in tasks:
        get_task(t)
    cells = [(t, False) for t in tasks] + (
        [(t, True) for t in tasks if t in TRAINING_TASKS] if distractor_variants else []
    )
    chunk = max(1, episodes // 4)
    jobs = [
        (t, d, list(range(a, min(a + chunk, episodes))), seed, config)
        for t, d in cells
        for a in range(0, episodes, chunk)
    ]
    results: dict[tuple[str, bool], list] = {c: [] for c in cells}
    workers = workers or os.cpu_count() or 1
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        tid = bar.add_task("scripted expert episodes", total=len(cells) * episodes)
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            for task, dis, out in pool.map(_expert_job, jobs):
                results[(task, dis)].extend(out)
                bar.advance(tid, len(out))
    return [
        ExpertCell(t, d, len(r), sum(s for s, _ in r), sum(n for _, n in r) / max(len(r), 1))
        for (t, d), r in results.items()
    ]


def run_policy_episode(
    env, policy, frames: list | None, frame_size: int, num_steps: int = 10, noise_seed: int = 0
) -> tuple[bool, int]:
    """Closed-loop episode of a policy (deterministic sampler), recording frames every control step."""
    import numpy as np
    import torch

    gen = torch.Generator().manual_seed(noise_seed)
    obs = env.reset()
    while True:
        chunk = policy_actions(policy, stack_obs([obs]), [env.instruction], gen, num_steps)[0]
        for a in chunk:
            if frames is not None:
                frames.append(
                    np.concatenate([env.render("external", frame_size), env.render("wrist", frame_size)], axis=1)
                )
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                return bool(info["success"]), int(info["steps"])


def record_episode(
    task: str,
    out: str | Path,
    seed: int = 0,
    env_index: int = 0,
    distractors: bool = False,
    size: int = 160,
    instruction: str | None = None,
    fps: int = 15,
    config=None,
    checkpoint: str | None = None,
) -> tuple[bool, int, Path]:
    """Run the scripted expert (or a policy checkpoint) and write the external | wrist views to a
    GIF (or MP4 with imageio-ffmpeg)."""
    import imageio.v2 as imageio

    out = Path(out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"recording needs a .gif or .mp4 path, got {str(out)!r}")
    policy = None
    if checkpoint:
        policy = load_policy(checkpoint)
        config = config or env_config_for(policy)
    env = TabletopEnv(
        task,
        config,
        seed=seed,
        env_index=env_index,
        distractors=distractors,
        render=policy is not None,
        instruction=instruction,
    )
    frames: list = []
    if policy is None:
        success, steps = run_expert_episode(env, frames=frames, frame_size=size)
    else:
        success, steps = run_policy_episode(env, policy, frames, size)
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".mp4":
        try:
            imageio.mimsave(out, frames, fps=fps)
        except Exception as err:
            raise RuntimeError(f"writing MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg): {err}") from err
    else:
        imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    return success, steps, out


def cells_to_dict(cells: list[ExpertCell]) -> list[dict]:
    return [asdict(c) | {"rate": c.rate} for c in cells]
