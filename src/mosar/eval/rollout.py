"""Closed-loop evaluation episodes of a policy on the tabletop suite: batched inference in this
process, envs in worker processes, the deterministic sampler (App. A.6)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from mosar.policy.device import autocast, policy_device, to_device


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
        from mosar.envs.vector import EnvSpec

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
        return {"task": q.task, "protocol": q.protocol, "prompt": q.prompt, "prompt_type": q.prompt_type, "seed": q.seed,
                "layout": q.env_index, "distractors": int(q.distractors), "success": int(self.success), "steps": self.steps,
                "other_scorer": other, "other_success": int(self.also_success.get(other, False)) if other else "",
                "outcome": self.outcome}


def obs_to_torch(obs: dict, cameras: Sequence[str], index: np.ndarray | None = None) -> tuple[dict, torch.Tensor]:
    sel = slice(None) if index is None else index
    images = {c: torch.from_numpy(np.ascontiguousarray(obs[c][sel])) for c in cameras}
    return images, torch.from_numpy(np.ascontiguousarray(obs["state"][sel]))


def episode_seed(request: EpisodeRequest, noise_seed: int = 0) -> int:
    """A stable seed for one episode's sampler noise, so a result does not depend on which other
    episodes share its batch."""
    import zlib

    key = f"{noise_seed}|{request.task}|{request.prompt}|{request.seed}|{request.env_index}|{int(request.distractors)}"
    return zlib.crc32(key.encode())


@torch.no_grad()
def policy_actions(policy, obs: dict, prompts: list[str], generator, num_steps: int,
                   index: np.ndarray | None = None, noise: torch.Tensor | None = None,
                   sde: tuple[int, float] | None = None) -> np.ndarray:
    """Deterministic (Euler) action chunks ``(B, H, D)`` for the selected envs, clipped to [-1, 1].
    ``generator`` is one ``torch.Generator`` for the batch or a list with one per selected env;
    ``noise`` (B, H, D), when given, is the x_1 instead. A remote policy (``mosar.serve.RemotePolicy``)
    gets the same x_1 sent along with each observation. ``sde`` = (J, nu): the chunks come from the
    rollouts' hybrid ODE-SDE sampler instead (App. B.3; a diagnostic, the paper evaluates with Euler),
    its step index and Gaussian draw taken from each env's own generator after x_1."""
    from mosar.policy.interface import sample_actions, sample_actions_hybrid

    shape = (policy.chunk_horizon, policy.action_dim)
    b = len(prompts)
    gens = generator if isinstance(generator, (list, tuple)) else None
    if noise is None:
        if gens is not None:
            noise = torch.stack([torch.randn(shape, generator=g) for g in gens])
        else:
            noise = torch.randn((b, *shape), generator=generator)
    if sde is not None:
        if getattr(policy, "is_remote", False) or gens is None:
            raise ValueError("the hybrid sampler needs a local policy and one generator per env")
        window = int(sde[0])
        step_index = torch.cat([torch.randint(0, window, (1,), generator=g) for g in gens])
        xi = torch.stack([torch.randn(shape, generator=g) for g in gens])
    if getattr(policy, "is_remote", False):
        sel = slice(None) if index is None else index
        return policy.remote_actions({k: obs[k][sel] for k in (*policy.cfg.cameras, "state")}, prompts, noise.numpy())
    device = policy_device(policy)
    images, state, noise = to_device(*obs_to_torch(obs, policy.cfg.cameras, index), noise, device=device)  # one transfer in
    with autocast(device):
        prefix = policy.encode_prefix(policy.encode_vision(images), state, prompts)
        if sde is None:
            actions = sample_actions(policy, prefix, noise, num_steps)
        else:
            actions = sample_actions_hybrid(policy, prefix, noise, num_steps, window, float(sde[1]), step_index=step_index,
                                            xi=xi.to(device)).actions
    return actions.float().clamp(-1, 1).cpu().numpy()


def executed_steps(policy, override: int | None = None) -> int:
    """How many steps of each chunk run before the policy re-plans (the open-loop horizon): the
    override, else the policy's own (``open_loop_steps``), else the whole chunk H."""
    h = int(policy.chunk_horizon)
    k = int(override) if override else int(getattr(policy, "open_loop_steps", h) or h)
    if not 1 <= k <= h:
        raise ValueError(f"open-loop steps must be in [1, H={h}], got {k}")
    return k


def run_episodes(policy, requests: Sequence[EpisodeRequest], env_config=None, num_steps: int = 10, workers: int | None = None,
                 wave: int = 48, noise_seed: int = 0, progress: bool = True, backend=None,
                 open_loop_steps: int | None = None, sde: tuple[int, float] | None = None,
                 on_wave=None) -> list[EpisodeResult]:
    """Run every request once, ``wave`` envs at a time; returns results in request order (``on_wave``,
    if given, is called with the results finished so far after every wave). Each chunk's
    first ``open_loop_steps`` actions (default: the policy's, see :func:`executed_steps`) are executed,
    then the policy re-plans. ``sde`` = (J, nu): chunks from the hybrid sampler (see :func:`policy_actions`)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from mosar.envs.scenes import get_task
    from mosar.envs.tabletop import env_config_for
    from mosar.envs.vector import SubprocEnvs

    for r in requests:
        get_task(r.task)
        if r.scorer:
            get_task(r.scorer)
    env_config = env_config or env_config_for(policy)
    if env_config.image_size != policy.cfg.image_size:
        raise ValueError(f"env image size {env_config.image_size} != policy image size {policy.cfg.image_size}")
    k_exec = executed_steps(policy, open_loop_steps)
    policy.eval()
    results: list[EpisodeResult | None] = [None] * len(requests)
    own = backend is None
    with Progress(TextColumn("evaluating"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), disable=not progress,
                  transient=True) as bar:
        tid = bar.add_task("episodes", total=len(requests))
        for start in range(0, len(requests), wave):
            batch = list(requests[start : start + wave])
            specs = [r.env_spec() for r in batch]
            if backend is None:
                backend = SubprocEnvs(specs, env_config, num_workers=workers)
            else:
                backend.reconfigure(specs)
            obs = backend.reset([r.prompt for r in batch])
            gens = [torch.Generator().manual_seed(episode_seed(r, noise_seed)) for r in batch]
            active = np.ones(len(batch), dtype=bool)
            outcome = [(False, 0, {}, "")] * len(batch)
            while active.any():
                idx = np.nonzero(active)[0]
                acts = np.zeros((len(batch), policy.chunk_horizon, policy.action_dim))
                acts[idx] = policy_actions(policy, obs, [batch[i].prompt for i in idx], [gens[i] for i in idx], num_steps, idx, sde=sde)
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
