"""Does the RL step climb when the reward is clean? A synthetic-reward check of the trainer's own RL step.

The trainer runs its real iteration (prompt plan, hybrid ODE-SDE sampler, GAE or GRPO advantages, batch
normalisation, E epochs of the dual-clip PPO step with AdamW, drift probe, step-size controller) on real
benchmark observations, but each "episode" is one chunk whose reward is known exactly: success = the first
action's x above the base's ``quantile`` at that observation (per observation, over the base's hybrid samples),
so the base succeeds ~30 % of the time. Success is scored with the deterministic Euler sampler on fixed x_1,
as evaluation scores it. The RL maths is right when true advantages climb to ~100 % in a few iterations and
random ones do not; flip the advantage's sign or stale the old log-probs and it fails (tests/test_rl_sanity.py).
"""

from __future__ import annotations


import numpy as np
import torch

from mosar.flow.sampling import euler_sample
from mosar.method.config import TrainConfig
from mosar.method.batch import EnvPlan
from mosar.method.batch import Rollout
from mosar.method.trainer import Trainer
from mosar.policy.act import obs_to_torch
from mosar.policy.device import autocast
from mosar.policy.interface import sample_actions_hybrid


class SyntheticRewardTrainer(Trainer):
    """``Trainer`` whose rollout is one chunk per env at fixed stored observations, rewarded by a threshold on
    the chunk's first x action; everything after the rollout is the trainer's own."""

    def __init__(
        self,
        cfg: TrainConfig,
        quantile: float = 0.7,
        base_samples: int = 64,
        eval_noise: int = 8,
        progress: bool = False,
    ) -> None:
        super().__init__(cfg, progress=progress)
        plans, _ = self.plan()
        obs = self.envs.reset([p.prompt for p in plans], episode=0)
        images, self.state = obs_to_torch(obs, self.policy.cfg.cameras)
        with torch.no_grad():
            self.vision = self.policy.encode_vision(images)
        self.prompt = plans[0].prompt  # PPO / GRPO with rl_prompts teacher: one prompt for every env
        g = torch.Generator().manual_seed(cfg.seed + 31)
        n = self.num_envs
        with torch.no_grad():  # the base's first-x distribution per observation, from the rollout sampler
            prefix = self._prefix()
            xs = torch.stack(
                [
                    sample_actions_hybrid(
                        self.policy,
                        prefix,
                        torch.randn((n, self.H, self.D), generator=g),
                        cfg.rollout.num_denoise_steps,
                        cfg.rollout.stochastic_window,
                        cfg.rollout.noise_level,
                        g,
                    ).actions[:, 0, 0]
                    for _ in range(base_samples)
                ],
                dim=1,
            )
        self.threshold = torch.quantile(xs.float(), quantile, dim=1)  # (n,)
        self.eval_x1 = torch.randn((eval_noise, n, self.H, self.D), generator=g)

    def _prefix(self):
        return self.policy.encode_prefix(self.vision, self.state, [self.prompt] * self.num_envs)

    @torch.no_grad()
    def deterministic_success(self) -> float:
        """Share of (observation, fixed x_1) whose Euler chunk's first x clears the observation's threshold."""
        prefix = self._prefix()
        hits = [
            euler_sample(lambda x, t: self.policy.velocity(prefix, x, t), x1, self.cfg.rollout.num_denoise_steps)[
                :, 0, 0
            ]
            > self.threshold
            for x1 in self.eval_x1
        ]
        return float(torch.stack(hits).float().mean())

    @torch.no_grad()
    def rollout(self, plans: list[EnvPlan], episode: int | None = None) -> Rollout:
        cfg, n = self.cfg, self.num_envs
        x1 = torch.randn((n, self.H, self.D), generator=self.gen)
        with autocast(self.device):
            prefix = self._prefix()
            v = self.policy.value(prefix).float() if cfg.uses_value else torch.zeros(n)
            hs = self.sample_chunk(prefix, x1)
        success = (hs.actions[:, 0, 0] > self.threshold).numpy()
        one = np.ones((1, n), bool)
        return Rollout(
            self.vision,
            self.state,
            hs.x_t,
            hs.x_next,
            hs.t,
            hs.actions.float(),
            hs.logp,
            v,
            torch.arange(n),
            torch.zeros(n, dtype=torch.long),
            rewards=success[None].astype(np.float32),
            term=one,
            trunc=~one,
            valid=one,
            values=v.numpy()[None],
            final_value=np.zeros(n, np.float32),
            success=success,
        )


def climb(cfg: TrainConfig, iterations: int, **kw) -> list[dict]:
    """Per iteration (0 = before any update) the deterministic success and the step's diagnostics."""
    cfg = cfg.override(episode_chunks=1, iterations=iterations, tensorboard=False, rl_prompts="teacher")
    trainer = SyntheticRewardTrainer(cfg, **kw)
    try:
        out = [{"iteration": 0, "success": trainer.deterministic_success()}]
        for i in range(iterations):
            m = trainer.iteration_step()
            out.append(
                {
                    "iteration": i + 1,
                    "success": trainer.deterministic_success(),
                    "rollout_success": m["success"],
                    "clip_fraction": m.get("clip_fraction", float("nan")),
                    "approx_kl": m.get("approx_kl", float("nan")),
                    "drift": m.get("drift", float("nan")),
                }
            )
        return out
    finally:
        trainer.close()
