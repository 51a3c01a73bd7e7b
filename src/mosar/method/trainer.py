"""One trainer for MOSAR (Alg. 1, App. B.2), its baselines (PPO, GRPO, OPSD-S, OPSD-M) and its
ablations, as configurations. Each iteration: prompt schedule -> rollouts with the hybrid sampler ->
gate update (held fixed during the update) -> E epochs of minibatches, each an RL step U_R, then
teacher targets regenerated at theta_{i+1/2} and a distillation step U_D with its own AdamW state
-> step-size controller. Everything is logged, checkpointed atomically and resumable."""

from __future__ import annotations

import contextlib
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from torch import Tensor

from mosar.policy.act import executed_steps, obs_to_torch
from mosar.flow.distill import (
    distillation_loss,
    sample_distill_time,
    velocity_distillation_loss,
    weighted_distillation_objective,
)
from mosar.flow.sampling import HybridSample, euler_sample, transition_logprob
from mosar.rl.fpo import FPO_MAX_LOG_RATIO, flow_draws, flow_matching_losses
from mosar.io import check_writable_dir
from mosar.method.anchor import Anchor
from mosar.method.batch import Batch, EnvPlan, Rollout, concat_rollouts
from mosar.method.checkpointing import RunDir, SignalGuard, check_same_config, progress_bar, report_line
from mosar.method.config import TrainConfig
from mosar.method.schedule import PromptSchedule, owned_envs
from mosar.method.teacher_update import HeldTeacher
from mosar.method.dist import (
    all_reduce_max,
    all_reduce_min,
    all_reduce_sum,
    average_gradients,
    barrier,
    init_from_env,
    mean_over_ranks,
    normalize_over_ranks,
)
from mosar.method.drift import Probe, shrink_update, snapshot, update_norms
from mosar.method.gate import TaskGate
from mosar.method.optim import Optimizers, clipped_step, rms_gradient, set_lr
from mosar.io import exclusive_dir
from mosar.policy.checkpoint import load_matching_state, policy_fingerprint, resolve_checkpoint
from mosar.policy.device import autocast, resolve_device, to_device
from mosar.policy.interface import Prefix, sample_actions_hybrid
from mosar.rl.advantages import (
    episode_weights,
    explained_variance_from_moments,
    explained_variance_moments,
    gae,
    grpo_advantages,
    mixed_group_mask,
    shuffle_within_groups,
)
from mosar.rl.critic import discounted_returns, fit_value_head
from mosar.rl.ppo import clipped_value_loss, dual_clip_actor_loss
from mosar.rl.rewards import episode_scores
from mosar.rl.schedule import controller_update
from mosar.envs.tabletop import env_config_for
from mosar.normalize import normalized
from mosar.envs.suite import check_policy_fits, get_suite
from mosar.envs.vector import EnvSpec, make_envs
from mosar.policy.checkpoint import load_policy


class NonFiniteLoss(FloatingPointError):
    """Raised when a loss is NaN or infinite; the last good checkpoint is kept."""


class Trainer:
    """One run of a method (``cfg.method``, mosar.method.methods): its policy, envs and the pieces it is composed
    of (the prompt schedule, the AdamW states, the gate, the held teacher, the RL anchor, the run directory)."""

    def __init__(self, cfg: TrainConfig, envs=None, progress: bool = True) -> None:
        self.cfg = cfg
        self.method = cfg.training_method  # what differs between MOSAR, PPO, GRPO, OPSD-S, OPSD-M
        self.rank, self.world = init_from_env()  # torchrun: data-parallel learners (mosar.method.dist)
        self.progress = progress and self.rank == 0
        self._guard = SignalGuard()
        if cfg.infra.threads:
            torch.set_num_threads(cfg.infra.threads)
        self.out = check_writable_dir(cfg.out) if self.rank == 0 else Path(cfg.out)  # before any slow start-up
        self.device = resolve_device(cfg.infra.device)  # an unusable device fails here, before any rollout
        start = resolve_checkpoint(cfg.checkpoint)  # a packaged name or a run directory, resolved once
        self.policy = load_policy(start).to(self.device)
        self.base_fingerprint = policy_fingerprint(start)  # resume checks it
        self.policy.set_mode("posttrain")
        for g in cfg.freeze:  # e.g. the prefix transformer: Table A1 adapts the VLM body by LoRA only
            for p in self.policy.parameter_groups()[g]:
                p.requires_grad_(False)
        self.reference = None  # the frozen base: the OPSD teacher, and the RL step's anchor (rl_anchor > 0)
        if cfg.frozen_teacher or cfg.rl.rl_anchor > 0:
            self.reference = load_policy(start).to(self.device)
            self.reference.requires_grad_(False)
            self.reference.eval()
        self.frozen_teacher = self.reference if cfg.frozen_teacher else None
        # teacher ratchet / ema: a held copy of the trainable parameters relabels (mosar.method.teacher_update)
        self.held_teacher = (
            HeldTeacher.of(self.policy, cfg.distill.teacher, cfg.distill.teacher_ema_tau)
            if cfg.distill.teacher in ("ratchet", "ema") and cfg.uses_distillation
            else None
        )
        self.teacher_policy = self.frozen_teacher or (self.held_teacher.policy if self.held_teacher else None)
        self.H, self.D = self.policy.chunk_horizon, self.policy.action_dim
        self.k_exec = executed_steps(self.policy)  # steps of a chunk run before re-planning (open-loop horizon)
        self.env_config = env_config_for(self.policy, time_limit=cfg.rollout.episode_chunks * self.k_exec)
        # the benchmark (its tasks, prompt pools and envs), behind the policy's state / action normalisation if any
        self.suite = normalized(get_suite(cfg.env_suite, self.env_config), getattr(self.policy, "normalization", None))
        check_policy_fits(self.suite, self.policy)
        self.schedule = PromptSchedule(cfg, self.suite)  # each iteration's prompts and roles
        self.teacher_prompts = self.schedule.teacher_prompts  # p_T of each task
        self.anchor = (
            Anchor(self.reference, self.teacher_prompts, cfg.rl.anchor_prompt, cfg.rl.anchor_scope, self.device)
            if cfg.rl.rl_anchor > 0
            else None
        )
        self.gate = TaskGate(cfg.gate)
        self.scale = 1.0  # s of the step-size controller
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(cfg.seed + 7919 * self.rank)  # each rank its own sampler noise
        self.optim = Optimizers(cfg, self.policy)
        self.optim.set_rates(self.iteration, self.scale)
        self.group_size = cfg.group_size
        specs = []
        for k, task in enumerate(cfg.tasks):
            for j in range(cfg.rollout.envs_per_task):
                specs.append(EnvSpec(task, j // self.group_size, False, cfg.seed))  # a group shares its initial state
        self.own = owned_envs(
            len(specs), cfg.rollout.envs_per_task, self.group_size, self.rank, self.world
        )  # this rank's
        self.logp_steps = (
            self.k_exec if cfg.rl.logp_steps == "executed" else None
        )  # the PPO ratio's chunk steps (None: all H)
        # whether U_R leaves the whole prefix pathway (language LoRA, prefix transformer) alone: frozen or kept out of
        # its AdamW, with the value loss detached from it; then its forward runs without a graph (3x cheaper on CPU)
        prefix_path = {"language_lora", "prefix"} & set(self.policy.parameter_groups())
        self.rl_prefix_fixed = prefix_path <= set(cfg.freeze) | set(cfg.rl.rl_freeze) and (
            cfg.critic.value_detach or not cfg.uses_value
        )
        # where the loss is the actor's alone (no critic, anchor or distillation), a sample with no actor signal
        # (a uniform group's under drop_uniform_groups, a deterministic chunk's under noisy_chunks) leaves the batch:
        # the update costs only the samples that carry signal
        self.actor_only_batch = not cfg.uses_value and not cfg.uses_distillation and cfg.rl.rl_anchor == 0
        mine = [specs[i] for i in self.own]
        if envs is None and cfg.infra.env_backend == "ray":
            from mosar.envs.ray_envs import RayEnvs  # optional: the [ray] extra

            envs = RayEnvs(
                mine, self.suite, seed=cfg.seed, num_workers=cfg.infra.workers or None, address=cfg.infra.ray_address
            )
        self.envs = envs or make_envs(mine, self.suite, seed=cfg.seed, num_workers=cfg.infra.workers or None)
        self.num_envs = len(self.own)
        self.probe: Probe | None = None  # fixed observations for the deterministic policy's drift
        self.events: list[tuple] = []  # (kind, iteration, minibatch): the order of updates, for tests
        self.run_dir = RunDir(self.out, self.rank, self.world, cfg.infra.tensorboard)
        self.checkpointed_metrics: dict | None = None  # the record kept in the checkpoint resumed from

    @property
    def opt_r(self):
        """psi_R, the RL step's AdamW state (None: the method takes no RL step)."""
        return self.optim.opt_r

    @property
    def opt_d(self):
        """psi_D, the distillation step's (the same object as psi_R in the shared-optimizer ablation)."""
        return self.optim.opt_d

    @property
    def step_sizes(self) -> dict:
        return self.optim.step_sizes

    @property
    def selector(self):
        return self.schedule.selector

    def plan(self) -> tuple[list[EnvPlan], dict[int, str]]:
        """This iteration's prompt plan: per env its prompt and role, per task its teacher prompt."""
        return self.schedule.plan(self.iteration)

    # ------------------------------------------------------------------ rollouts
    @torch.no_grad()
    def rollout(self, plans: list[EnvPlan], episode: int | None = None) -> Rollout:
        """One fixed-budget episode per env with the hybrid sampler (the envs' reset number ``episode``, default
        the iteration); returns the raw samples."""
        cfg, pol = self.cfg, self.policy
        obs = self.envs.reset([p.prompt for p in plans], episode=self.iteration if episode is None else episode)
        n_env, L = self.num_envs, cfg.rollout.episode_chunks
        active = np.ones(n_env, dtype=bool)
        rec: dict[str, list] = {
            k: []
            for k in ("vision", "state", "x_t", "x_next", "t", "actions", "logp", "value", "env", "chunk", "noisy")
        }
        noisy_plan = self.noisy_plan(n_env, L)  # (L, n_env): the chunks that take the stochastic step
        rewards = np.zeros((L, n_env), np.float32)
        term = np.zeros((L, n_env), bool)
        trunc = np.zeros((L, n_env), bool)
        valid = np.zeros((L, n_env), bool)
        values = np.zeros((L, n_env), np.float32)
        final_value = np.zeros(n_env, np.float32)
        success = np.zeros(n_env, bool)
        outcome = np.full(n_env, "", dtype=object)
        dev = self.device
        for c in range(L):
            idx = np.nonzero(active)[0]
            images, state = to_device(*obs_to_torch(obs, pol.cfg.cameras, idx), device=dev)  # one transfer in per chunk
            prompts = [plans[i].prompt for i in idx]
            x1 = self.initial_noise(idx).to(dev)
            with autocast(dev):
                vision = pol.encode_vision(images)
                prefix = pol.encode_prefix(vision, state, prompts)
                v = pol.value(prefix).float() if cfg.uses_value else torch.zeros(len(idx), device=dev)
                noisy = None if noisy_plan is None else noisy_plan[c, idx]
                hs = self.sample_chunk(prefix, x1, noisy)
                logp = (
                    hs.logp
                    if self.logp_steps is None or cfg.rl.rl_objective == "flow"  # flow: its own, in build_batch
                    else transition_logprob(  # the executed steps' density only
                        lambda x, t: pol.velocity(prefix, x, t),
                        hs.x_t,
                        hs.x_next,
                        hs.t,
                        cfg.rollout.num_denoise_steps,
                        cfg.rollout.noise_level,
                        self.logp_steps,
                    )
                )
            if not torch.isfinite(hs.actions).all():
                raise NonFiniteLoss(f"the policy produced non-finite actions at iteration {self.iteration}")
            acts = np.zeros((n_env, self.H, self.D))
            acts[idx] = hs.actions.float().clamp(-1, 1).cpu().numpy()
            step = self.envs.step_chunk(np.ascontiguousarray(acts[:, : self.k_exec]))
            obs = step.obs
            for key, val in (
                ("vision", vision),
                ("state", state),
                ("x_t", hs.x_t),
                ("x_next", hs.x_next),
                ("t", hs.t),
                ("actions", hs.actions.float()),
                ("logp", logp),
                ("value", v),
            ):
                rec[key].append(val)
            rec["env"].append(torch.as_tensor(idx))
            rec["chunk"].append(torch.full((len(idx),), c))
            rec["noisy"].append(
                torch.ones(len(idx), dtype=torch.bool) if noisy is None else noisy
            )  # euler: every chunk is a decision the actor learns from (its x_1)
            valid[c, idx] = True
            values[c, idx] = v.cpu().numpy()
            rewards[c, idx] = step.reward[idx]
            term[c, idx] = step.terminated[idx]
            trunc[c, idx] = step.truncated[idx] | (c == L - 1) & ~step.terminated[idx]
            success[idx] = step.success[idx]
            done_now = idx[term[c, idx] | trunc[c, idx]]
            if step.outcome:  # a backend that reports outcomes (the built-in envs do)
                outcome[done_now] = [step.outcome[i] for i in done_now]
            boot = done_now[trunc[c, done_now]]
            if len(boot) and cfg.uses_value:  # value of the final observation after a time-limit truncation
                im, st = to_device(*obs_to_torch(obs, pol.cfg.cameras, boot), device=dev)
                with autocast(dev):
                    fv = pol.value(pol.encode_prefix(pol.encode_vision(im), st, [plans[i].prompt for i in boot]))
                final_value[boot] = fv.float().cpu().numpy()
            active[done_now] = False
            if not active.any():
                break
        return Rollout(
            **{k: torch.cat(v) for k, v in rec.items()},
            rewards=rewards,
            term=term,
            trunc=trunc,
            valid=valid,
            values=values,
            final_value=final_value,
            success=success,
            outcome=outcome,
        )

    def sample_chunk(self, prefix, x1: Tensor, noisy: Tensor | None = None) -> HybridSample:
        """One rollout chunk per row: the hybrid ODE-SDE sampler (App. B.3; ``noisy`` the rows that take its
        stochastic step, None: all), or with ``rollout_sampler`` euler the deterministic chunk (no row does)."""
        cfg = self.cfg
        if cfg.rollout.rollout_sampler == "euler":
            noisy = torch.zeros(x1.shape[0], dtype=torch.bool)
        return sample_actions_hybrid(
            self.policy,
            prefix,
            x1,
            cfg.rollout.num_denoise_steps,
            cfg.rollout.stochastic_window,
            cfg.rollout.noise_level,
            self.gen,
            noisy=noisy,
        )

    def initial_noise(self, idx: np.ndarray) -> Tensor:
        """x_1 of this chunk for the active envs ``idx``: independent draws, or with ``shared_noise`` one draw per group
        of k envs that share an initial state (common random numbers), so the group's rollouts part only where the
        sampler's stochastic step (the transition the RL step credits) sends them apart."""
        if not self.cfg.rollout.shared_noise:
            return torch.randn((len(idx), self.H, self.D), generator=self.gen)
        group = torch.as_tensor(idx // self.group_size)
        draws = torch.randn((-(-self.num_envs // self.group_size), self.H, self.D), generator=self.gen)
        return draws[group]

    def noisy_plan(self, n_env: int, chunks: int) -> Tensor | None:
        """``noisy_chunks`` m > 0: per env the m chunks of the episode (of ``chunks``, uniformly, without replacement)
        whose sampling takes the stochastic step, as an (L, n_env) bool; the others run deterministic (Eq. A1), so an
        outcome that differs within a group is credited to m decisions instead of every chunk's. None: every chunk."""
        m = self.cfg.rollout.noisy_chunks
        if not m:
            return None
        plan = torch.zeros((chunks, n_env), dtype=torch.bool)
        for e in range(n_env):
            plan[torch.randperm(chunks, generator=self.gen)[:m], e] = True
        return plan

    def episode_scores(self, raw: Rollout) -> np.ndarray:
        """Each episode's score for the RL step: its success, plus ``grasp_bonus`` for a failure that held a picked
        object (mosar.rl.rewards; 0 by default, the paper's reward)."""
        return episode_scores(raw.success, list(raw.outcome), self.cfg.rl.grasp_bonus)

    @staticmethod
    def chunk_rewards(raw: Rollout, score: np.ndarray) -> np.ndarray:
        """The per-chunk rewards (L, n_env) for GAE: the env's (+1 at the success) with a failed episode's grasp
        bonus paid at its last chunk."""
        bonus = np.where(raw.success, 0.0, score).astype(np.float32)
        if not bonus.any():
            return raw.rewards
        last = raw.valid.shape[0] - 1 - np.argmax(raw.valid[::-1], axis=0)  # each env's last valid chunk
        rewards = raw.rewards.copy()
        rewards[last, np.arange(rewards.shape[1])] += bonus
        return rewards

    def build_batch(self, raw: Rollout, plans: list[EnvPlan]) -> Batch:
        """GAE (or GRPO group advantages: GRPO, MOSAR with ``rl_advantage`` group), batch normalisation and
        alpha_S scaling (App. B.3)."""
        cfg = self.cfg
        env, chunk = raw.env.numpy(), raw.chunk.numpy()
        score = self.episode_scores(raw)
        if cfg.group_advantages:
            ret_env = score
            adv_env = grpo_advantages(torch.from_numpy(ret_env), cfg.rl.grpo_group_size)
            if (
                cfg.diagnostics.advantage_control == "shuffle"
            ):  # the control: the same values, tied to other episodes of the group
                adv_env = shuffle_within_groups(adv_env, cfg.rl.grpo_group_size, self.gen)
            adv = adv_env[raw.env]
            returns = torch.from_numpy(ret_env[env])
        else:
            rewards = torch.from_numpy(self.chunk_rewards(raw, score))
            trunc = raw.trunc
            if cfg.critic.value_fit_steps:  # each sample's Monte-Carlo return: the critic fit's target
                mc = discounted_returns(rewards, torch.from_numpy(raw.term), torch.from_numpy(trunc), cfg.rl.gamma)
                mc = mc[chunk, env]
            values = raw.values
            if cfg.critic.value_crossfit:
                values = self.crossfit_values(raw, plans, mc)
                # the cross-fitted values' fit to the returns they were not fitted on
                self.crossfit_ev = self.explained_variance(torch.from_numpy(values)[chunk, env], mc)
            next_values = np.zeros_like(values)
            next_values[:-1] = values[1:]
            final = 0.0 if cfg.critic.value_crossfit else raw.final_value  # the cross-fit returns end at the time limit
            next_values[trunc] = np.broadcast_to(final, values.shape)[trunc]
            a, r = gae(
                rewards,
                *(torch.from_numpy(x) for x in (values, next_values, raw.term, trunc)),
                cfg.rl.gamma,
                cfg.rl.gae_lambda,
            )
            adv = a[chunk, env]
            returns = r[chunk, env]
        is_student = torch.tensor([plans[e].is_student for e in env])
        # GRPO differs from PPO only in the advantage (App. A.5): its group-standardised returns are
        # used as they are; GAE advantages are normalised over B (Table A1)
        keep = raw.noisy.clone()  # the samples the actor learns from: the chunks that took a stochastic step
        if cfg.rl.drop_uniform_groups:  # all-success / all-failure groups of k rollouts of one state: no actor signal
            keep &= mixed_group_mask(torch.from_numpy(score), self.group_size)[torch.from_numpy(env)]
        if cfg.group_advantages:
            actor_adv = adv.to(torch.float32) * raw.noisy
        else:
            actor_adv = torch.zeros(len(env), dtype=torch.float32)
            actor_adv[keep] = normalize_over_ranks(adv[keep])
        if cfg.diagnostics.advantage_control == "negate":  # controls: an update that should not help
            actor_adv = -actor_adv
        elif cfg.diagnostics.advantage_control == "random":
            actor_adv = torch.randn(actor_adv.shape, generator=self.gen) * keep
        elif cfg.diagnostics.advantage_control == "constant":  # every learned sample pulled alike: own chunks regressed
            actor_adv = keep.to(torch.float32)
        if cfg.rl.actor_advantages == "positive":  # only the better-than-baseline samples pull
            actor_adv = actor_adv.clamp(min=0.0)
        if cfg.rl.actor_weighting == "episode":  # GRPO's per-episode mean: every episode the same total weight
            actor_adv = actor_adv * episode_weights(raw.env, keep)
        actor_adv = self.method.actor_advantages(actor_adv, is_student)  # MOSAR: alpha_S on the students'
        dev = self.device
        batch = Batch(
            raw.vision,
            raw.state,
            [plans[e].prompt for e in env],
            torch.tensor([plans[e].task for e in env]),
            is_student,
            raw.x_t,
            raw.x_next,
            raw.t,
            raw.actions,
            raw.logp,
            raw.value,
            returns.to(dev),
            actor_adv.to(dev),
            raw.env,
            raw.noisy,
        )
        if self.actor_only_batch and not bool(keep.all()) and int(keep.sum()) >= cfg.rl.num_minibatches:
            batch = batch.subset(
                keep
            )  # a sample outside keep adds nothing to the actor-only loss: neither kept nor run
        if cfg.critic.value_fit_steps:
            batch.mc_returns = mc
        if cfg.rl.rl_objective == "flow":
            self.flow_old_losses(batch)
        return batch

    def cap_drift(self, before: dict, groups: dict) -> dict:
        """drift_cap: the iteration's update scaled back toward ``before`` (the value head left as it is) while the
        probe's drift since the last iteration exceeds the cap, by sqrt(cap / drift) (the drift grows as the step's
        square) up to 3 times; logs the drift before the cap and the factor the update was scaled by."""
        cfg = self.cfg
        actor = {k: v for k, v in groups.items() if k != "value"}

        def drift() -> float:  # since the last iteration, the mean over ranks
            return mean_over_ranks({"d": self.probe.peek(self.policy, cfg.rollout.num_denoise_steps)})["d"]

        d = drift()
        out, factor = {"drift_uncapped": d}, 1.0
        for _ in range(3):
            if d <= cfg.step.drift_cap:
                break
            alpha = (cfg.step.drift_cap / d) ** 0.5
            shrink_update(before, actor, alpha)
            factor *= alpha
            d = drift()
        return out | {"drift_cap_factor": factor}

    @staticmethod
    def explained_variance(values: Tensor, returns: Tensor) -> float:
        """The critic's explained variance of ``returns`` over every rank's samples (mosar.rl.advantages)."""
        return explained_variance_from_moments(all_reduce_sum(explained_variance_moments(values.cpu(), returns.cpu())))

    def pooled_features(self, vision: Tensor, state: Tensor, prompts: list[str]) -> Tensor:
        """The value head's input, the prefix's pooled features, of every sample (no graph), in minibatch-sized
        chunks."""
        size = max(1, -(-len(prompts) // self.cfg.rl.num_minibatches))
        with torch.no_grad(), autocast(self.device):
            return torch.cat(
                [
                    self.policy.encode_prefix(vision[mb], state[mb], [prompts[i] for i in mb.tolist()]).pooled
                    for mb in torch.arange(len(prompts)).split(size)
                ]
            ).float()

    def _value_of_features(self, f: Tensor) -> Tensor:
        mask = torch.ones(len(f), 1, dtype=torch.bool, device=f.device)
        return self.policy.value(Prefix(f[:, None], mask, f))  # the value head reads the pooled features alone

    def _fit_value(self, feats: Tensor, target: Tensor) -> float:
        cfg = self.cfg
        head = self.policy.parameter_groups()["value"]
        return fit_value_head(
            self._value_of_features,
            head,
            feats,
            target,
            cfg.critic.value_fit_steps,
            cfg.critic.value_fit_lr,
            self.gen,
            average_gradients,
        )

    def fit_critic(self, b: Batch) -> dict:
        """value_fit_steps: the value head fitted alone to the batch's Monte-Carlo returns on its prefix features
        (mosar.rl.critic), after the update; logs the critic's explained variance of these returns before (the
        rollouts' values: a critic that had not seen this batch) and after."""
        feats = self.pooled_features(b.vision, b.state, b.prompts)
        loss = self._fit_value(feats, b.mc_returns.to(feats.device))
        with torch.no_grad():
            after = self._value_of_features(feats)
        return {
            "value_mc_explained_variance": self.explained_variance(b.value, b.mc_returns),
            "value_fit_explained_variance": self.explained_variance(after, b.mc_returns),
            "value_fit_loss": loss,
        }

    def crossfit_values(self, raw: Rollout, plans: list[EnvPlan], target: Tensor) -> np.ndarray:
        """value_crossfit: V(s) per chunk x env, (L, n_env), from the value head fitted on the other half of the
        batch's groups to their Monte-Carlo returns ``target`` (per sample; from the head's current weights, restored
        after; mosar.rl.critic)."""
        feats = self.pooled_features(raw.vision, raw.state, [plans[e].prompt for e in raw.env.tolist()])
        fold = (raw.env // self.group_size) % 2 == 1
        head = self.policy.parameter_groups()["value"]
        start = [p.detach().clone() for p in head]
        values = raw.values.copy()
        for f in (False, True):
            self._fit_value(feats[fold != f], target[fold != f].to(feats.device))
            with torch.no_grad():
                v = self._value_of_features(feats[fold == f]).float().cpu().numpy()
                for p, p0 in zip(head, start):
                    p.copy_(p0)
            values[raw.chunk[fold == f].numpy(), raw.env[fold == f].numpy()] = v
        return values

    @torch.no_grad()
    def flow_old_losses(self, b: Batch) -> None:
        """rl_objective flow: each sample's fixed draws and, in ``b.logp``, minus its flow-matching loss under the
        rollout policy (FPO's l_old, mosar.rl.fpo), in chunks of the minibatch size."""
        b.flow_eps, b.flow_t = (
            x.to(self.device) for x in flow_draws(len(b), self.cfg.rl.flow_draws, self.H, self.D, self.gen)
        )
        b.logp = torch.zeros(len(b), dtype=torch.float32, device=self.device)
        size = max(1, -(-len(b) // self.cfg.rl.num_minibatches))
        for start in range(0, len(b), size):
            mb = torch.arange(start, min(start + size, len(b)))
            with autocast(self.device):
                _, field_fn = self._velocity(
                    self.policy, b.vision[mb], b.state[mb], [b.prompts[i] for i in mb.tolist()]
                )
                b.logp[mb.to(self.device)] = -self._flow_losses(field_fn, b, mb)

    def _flow_losses(self, field_fn, b: Batch, rows: Tensor) -> Tensor:
        """FPO's per-sample loss at the samples ``rows`` of ``b`` (``field_fn``: the field on their contexts, one row
        each)."""
        return flow_matching_losses(
            field_fn, b.actions[rows], b.flow_eps[rows], b.flow_t[rows], self.logp_steps, self.cfg.rl.flow_loss
        )

    # ------------------------------------------------------------------ gate
    def update_gate(self, raw: Rollout, plans: list[EnvPlan]) -> dict[int, float]:
        """Alg. 1 lines 5-7 once per iteration; returns the weights held during the update."""
        cfg = self.cfg
        succ = raw.success
        weights: dict[int, float] = {}
        self.success_rates = {}  # per task: (teacher, student) rollout success of this iteration
        counts = []  # per task: teacher successes, teacher episodes, student successes, student episodes
        for k in range(len(cfg.tasks)):
            te = [i for i, p in enumerate(plans) if p.task == k and not p.is_student]
            st = [i for i, p in enumerate(plans) if p.task == k and p.is_student]
            counts += [float(succ[te].sum()), len(te), float(succ[st].sum()), len(st)]
        counts = all_reduce_sum(torch.tensor(counts)).view(-1, 4).tolist()  # over every rank's envs
        for k, task in enumerate(cfg.tasks):
            ts, tn, ss, sn = counts[k]
            r_t = ts / tn if tn else float("nan")
            r_s = ss / sn if sn else float("nan")
            self.success_rates[k] = (r_t, r_s)
            weights[k] = self.method.task_weight(self.gate, task, r_t, r_s, tn)  # MOSAR: the gate's; else 1
        return weights

    # ------------------------------------------------------------------ update steps
    def _velocity(self, policy, vision, state, prompts):
        prefix = policy.encode_prefix(vision, state, prompts)
        return prefix, (lambda x, t: policy.velocity(prefix, x, t))

    def rl_step(self, b: Batch, mb: Tensor, first: bool) -> dict:
        """U_R: PPO on Eq. 10 over the minibatch (dual clip A4, clipped value loss, alpha_S); with
        ``rl_anchor`` = beta > 0, plus beta times ``Anchor.loss`` (mosar.method.anchor; logged as ``anchor_loss``; not in the paper)."""
        cfg = self.cfg
        prompts = [b.prompts[i] for i in mb.tolist()]
        with autocast(self.device):  # bf16 on CUDA; the log-prob and the losses are fp32 (App. B.3)
            with torch.set_grad_enabled(
                not self.rl_prefix_fixed
            ):  # U_R trains no prefix parameter: no graph through it
                prefix, field_fn = self._velocity(self.policy, b.vision[mb], b.state[mb], prompts)
            rows = self._noisy_rows(b, mb)  # the actor's samples: those whose chunk took a stochastic step
            if rows is not None:
                field_fn = lambda x, t, sub=prefix.select(rows): self.policy.velocity(sub, x, t)  # noqa: E731
            act = mb if rows is None else mb[rows]
            if cfg.rl.rl_objective == "flow":  # FPO: log rho = l_old - l_theta (b.logp holds -l_old)
                logp = -self._flow_losses(field_fn, b, act)
                old = b.logp[act]  # |log rho| <= 20: a squared norm over a large chunk cannot overflow rho to inf
                logp = old + (logp - old).clamp(-FPO_MAX_LOG_RATIO, FPO_MAX_LOG_RATIO)
            else:
                logp = transition_logprob(
                    field_fn,
                    b.x_t[act],
                    b.x_next[act],
                    b.t[act],
                    cfg.rollout.num_denoise_steps,
                    cfg.rollout.noise_level,
                    self.logp_steps,
                )
            vprefix = prefix.detach() if cfg.critic.value_detach else prefix
            value = self.policy.value(vprefix).float() if cfg.uses_value else None
            anchor = self.anchor.loss(self.policy, b, mb, prefix, prompts, self.gen) if self.anchor else None
        actor = dual_clip_actor_loss(logp, b.logp[act], b.actor_adv[act], cfg.rl.clip_eps, cfg.rl.dual_clip)
        warmup = self.iteration < cfg.critic.value_warmup  # value warm-up: the critic learns before the actor moves
        no_actor = warmup or len(act) == 0  # no actor gradient at all
        loss = torch.zeros((), device=self.device) if no_actor else actor.loss.mean()
        loss = loss if anchor is None or warmup else loss + cfg.rl.rl_anchor * anchor
        logs = {} if anchor is None else {"anchor_loss": float(anchor.detach())}
        vloss = torch.zeros((), device=self.device)
        if cfg.uses_value:
            vloss = clipped_value_loss(value, b.value[mb], b.returns[mb], cfg.critic.value_clip).mean()
            loss = loss + cfg.critic.value_loss_coef * vloss
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"non-finite RL loss at iteration {self.iteration}")
        dev = float((actor.ratio.detach() - 1).abs().max()) if len(act) else 0.0
        if first and dev > cfg.diagnostics.ratio_tolerance:
            raise RuntimeError(
                f"on-policy ratio check failed: max |rho - 1| = {dev:.2e} on the first minibatch "
                f"(tolerance {cfg.diagnostics.ratio_tolerance}); the log-prob recomputation is off-policy"
            )
        self.policy.zero_grad(set_to_none=True)  # also the rl_freeze groups, whose gradient U_R leaves unused
        if loss.requires_grad:  # no graph: a minibatch without a noisy chunk in an actor-only loss
            loss.backward()
        average_gradients(self._params(self.opt_r))
        set_lr(self.opt_r, self.step_sizes["eta_R"])  # one state may serve both steps (shared-optimizer ablation)
        clipped_step(self.opt_r, cfg.step.max_grad_norm)
        if len(act):
            logs.update(
                actor_loss=float(actor.loss.detach().mean()),
                clip_fraction=float(actor.clip_fraction),
                approx_kl=float(actor.approx_kl),
                ratio_dev=dev,
            )
        return {"value_loss": float(vloss.detach()), **logs}

    @staticmethod
    def _noisy_rows(b: Batch, mb: Tensor) -> Tensor | None:
        """Positions within ``mb`` of the samples whose chunk took the stochastic step; None when all did."""
        noisy = b.noisy[mb]
        return None if bool(noisy.all()) else torch.nonzero(noisy).squeeze(1)

    @torch.no_grad()
    def teacher_targets(self, b: Batch, idx: Tensor, teachers: dict[int, str]) -> Tensor:
        """a_T = sg[pi(o, p_T; x_1)], fresh x_1, deterministic sampler, under the task's teacher
        prompt, at the current parameters (theta_{i+1/2}) for MOSAR, the frozen initial policy for OPSD
        (``teacher`` frozen / current overrides either)."""
        policy = self.teacher_policy or self.policy
        prompts = [teachers[int(b.task[i])] for i in idx.tolist()]
        x1 = torch.randn((len(idx), self.H, self.D), generator=self.gen).to(self.device)
        with autocast(self.device):
            _, field_fn = self._velocity(policy, b.vision[idx], b.state[idx], prompts)
            return euler_sample(field_fn, x1, self.cfg.rollout.num_denoise_steps).float()

    def distill_objective(
        self, b: Batch, idx: Tensor, targets: Tensor, weights: dict[int, float], teachers: dict[int, str] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Eq. 9 on a minibatch's student samples ``idx``: ``sum_z w_k(z) l_D(z) / |B~_S|``, the sum
        over the samples of tasks with w_k > 0 and the normalisation over *all* student samples of
        the minibatch. Returns the objective and the per-sample losses of the kept samples.
        ``distill_loss == "velocity"`` takes l_D from ``velocity_distillation_loss``, which needs the
        task's teacher prompts ``teachers``."""
        w = torch.tensor([weights[int(k)] for k in b.task[idx]], dtype=torch.float32)
        keep = w > 0  # the gradient comes only from samples of tasks with w_k > 0
        n_students = len(idx)
        idx, w, targets = idx[keep], w[keep], targets[keep.to(targets.device)]
        dev = self.device
        eps = torch.randn(targets.shape, generator=self.gen).to(dev)
        t = sample_distill_time(len(idx), self.gen).to(dev)
        with autocast(dev):
            _, field_fn = self._velocity(self.policy, b.vision[idx], b.state[idx], [b.prompts[i] for i in idx.tolist()])
            if self.cfg.distill.distill_loss == "velocity":
                if teachers is None:
                    raise ValueError("distill_loss 'velocity' needs the teacher prompts")
                with torch.no_grad():  # the teacher's field at the same points: sg[v(x_t, t | o, p_T)]
                    _, teacher_fn = self._velocity(
                        self.teacher_policy or self.policy,
                        b.vision[idx],
                        b.state[idx],
                        [teachers[int(b.task[i])] for i in idx.tolist()],
                    )
                per = velocity_distillation_loss(field_fn, teacher_fn, targets, eps, t)  # fp32
            else:
                per = distillation_loss(field_fn, targets, eps, t)  # fp32
        keep = keep.to(dev)
        per_all = per.new_zeros(n_students).masked_scatter(keep, per)  # zero-weight samples: no forward, no gradient
        w_all = torch.zeros(n_students, device=dev).masked_scatter(keep, w.to(dev))
        return weighted_distillation_objective(per_all, w_all), per

    def distill_step(
        self, b: Batch, idx: Tensor, targets: Tensor, weights: dict[int, float], teachers: dict[int, str] | None = None
    ) -> dict:
        """U_D: Eq. 9 over the minibatch's student samples with its own AdamW state and eta_D."""
        loss, per = self.distill_objective(b, idx, targets, weights, teachers)
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"non-finite distillation loss at iteration {self.iteration}")
        self.opt_d.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients(self._params(self.opt_d))
        set_lr(self.opt_d, self.step_sizes["eta_D"])  # in the shared-optimizer ablation: 0.55 eta_0 on the shared state
        clipped_step(self.opt_d, self.cfg.step.max_grad_norm)
        return {"distill_loss": float(per.detach().mean()), "distill_objective": float(loss.detach())}

    @staticmethod
    def _params(opt) -> list:
        return [p for g in opt.param_groups for p in g["params"]]

    def idle_distill_step(self) -> None:
        """Data-parallel only: this rank has no kept student sample in the minibatch but another has;
        it joins the step with a zero gradient, so the parameters stay the same on every rank."""
        self.opt_d.zero_grad(set_to_none=True)
        average_gradients(self._params(self.opt_d))
        set_lr(self.opt_d, self.step_sizes["eta_D"])
        clipped_step(self.opt_d, self.cfg.step.max_grad_norm)

    # ------------------------------------------------------------------ one iteration
    def collect(self) -> tuple[list[EnvPlan], dict[int, str], Rollout, dict[int, float], Batch]:
        """Alg. 1 lines 1-9: prompt schedule, rollouts, gate update, the batch B."""
        waves, plans, teachers = [], [], {}
        for w in range(self.cfg.rollout.rollout_waves):  # each wave: a fresh prompt plan, every env's next reset
            wave_plans, teachers = self.plan()
            wave_plans = [wave_plans[i] for i in self.own]  # this rank's envs
            waves.append(self.rollout(wave_plans, episode=self.iteration * self.cfg.rollout.rollout_waves + w))
            plans += wave_plans
        raw = waves[0] if len(waves) == 1 else concat_rollouts(waves, self.num_envs)
        teachers = self.schedule.choose_teachers(raw, plans, teachers)  # OPSD-M: the better prompt of its pair
        weights = self.update_gate(raw, plans)
        if self.selector is not None:
            self.schedule.observe_teachers(raw, plans, self.iteration)
        return plans, teachers, raw, weights, self.build_batch(raw, plans)

    def iteration_step(self) -> dict:
        cfg = self.cfg
        times = {"rollout": 0.0, "rl": 0.0, "teacher_targets": 0.0, "distill": 0.0}
        t0 = time.perf_counter()
        rates = self.optim.set_rates(self.iteration, self.scale)
        plans, teachers, raw, weights, batch = self.collect()
        times["rollout"] = time.perf_counter() - t0
        if (
            self.held_teacher is not None
        ):  # ratchet: the rollouts just made judge the current policy against the snapshot
            te = [i for i, p in enumerate(plans) if p.condition == "teacher"]
            hits, n = all_reduce_sum(torch.tensor([float(raw.success[te].sum()), float(len(te))])).tolist()
            self.held_teacher.observe(self.iteration, hits, n, self.policy)
        if self.probe is None and cfg.diagnostics.probe_per_cell:
            self.probe = Probe.from_batch(
                batch, plans, cfg.tasks, cfg.diagnostics.probe_per_cell, self.H, self.D, cfg.seed + 101
            )
            self.probe.measure(self.policy, cfg.rollout.num_denoise_steps)
        groups = {k: v for k, v in self.policy.parameter_groups().items() if v and v[0].requires_grad}
        before = snapshot(groups)
        logs: dict[str, list] = {}
        mb_count, first = 0, True
        if (
            self.world > 1 and all_reduce_min(float(len(batch))) < cfg.rl.num_minibatches
        ):  # every rank must step together
            raise ValueError(
                f"a rank collected fewer samples than num_minibatches={cfg.rl.num_minibatches}; use more envs"
            )
        for epoch in range(cfg.rl.epochs):
            perm = torch.randperm(len(batch), generator=self.gen)
            for mb in torch.tensor_split(perm, cfg.rl.num_minibatches):
                if len(mb) == 0 and self.world == 1:
                    continue
                if cfg.uses_rl:
                    t1 = time.perf_counter()
                    for k, v in self.rl_step(batch, mb, first).items():
                        logs.setdefault(k, []).append(v)
                    self.events.append(("rl", self.iteration, mb_count))
                    times["rl"] += time.perf_counter() - t1
                    first = False
                if cfg.uses_distillation:
                    stud = mb[batch.is_student[mb]]
                    local = bool(len(stud)) and any(weights[int(k)] > 0 for k in batch.task[stud])
                    if all_reduce_max(local) and not local:
                        self.idle_distill_step()
                    elif local:
                        t1 = time.perf_counter()
                        targets = self.teacher_targets(batch, stud, teachers)
                        self.events.append(("targets", self.iteration, mb_count))
                        times["teacher_targets"] += time.perf_counter() - t1
                        t1 = time.perf_counter()
                        for k, v in self.distill_step(batch, stud, targets, weights, teachers).items():
                            logs.setdefault(k, []).append(v)
                        self.events.append(("distill", self.iteration, mb_count))
                        times["distill"] += time.perf_counter() - t1
                mb_count += 1
        capped = self.cap_drift(before, groups) if cfg.step.drift_cap else {}
        fit = self.fit_critic(batch) if cfg.critic.value_fit_steps else {}
        samples, hits, episodes = all_reduce_sum(
            torch.tensor([len(batch), float(raw.success.sum()), len(raw.success)])
        ).tolist()  # over every rank
        metrics = {
            "iteration": self.iteration,
            "samples": int(samples),
            "success": hits / episodes,
            "s": self.scale,
            **rates,
        }
        if self.held_teacher is not None:
            self.held_teacher.after_iteration(self.policy)  # ema: one average step toward the updated policy
            metrics.update(self.held_teacher.log())
        if cfg.uses_value:  # the critic's fit to this batch's GAE returns, before the update
            metrics["value_explained_variance"] = self.explained_variance(batch.value, batch.returns)
        metrics.update(fit | capped)
        if cfg.critic.value_crossfit:
            metrics["value_crossfit_explained_variance"] = self.crossfit_ev
        metrics["eta_D_over_eta_R"] = rates["eta_D"] / rates["eta_R"] if rates["eta_R"] else float("nan")
        metrics.update(self._mean_logs(logs))
        if "ratio_dev" in logs:
            metrics["first_minibatch_ratio_dev"] = -all_reduce_min(-logs["ratio_dev"][0])  # the worst rank's
        metrics.update({f"update_norm/{k}": v for k, v in update_norms(before, groups).items()})
        if self.probe is not None:  # per-cell drift from this rank's probe; the totals averaged over ranks
            drift = self.probe.measure(self.policy, cfg.rollout.num_denoise_steps)
            drift.update(mean_over_ranks({k: drift[k] for k in ("drift", "drift_total")}))
            metrics.update(drift)
        metrics["rms_grad_R"] = rms_gradient(self.opt_r) if self.opt_r is not None else float("nan")
        metrics["rms_grad_D"] = rms_gradient(self.opt_d) if self.opt_d is not None else float("nan")
        for k, task in enumerate(cfg.tasks):
            r_t, r_s = self.success_rates[k]
            st = self.gate.states.get(task)
            metrics[f"{task}/r_T_raw"] = r_t
            metrics[f"{task}/r_S_raw"] = r_s
            if st is not None:
                metrics.update(
                    {
                        f"{task}/r_T": st.r_teacher,
                        f"{task}/r_S": st.r_student,
                        f"{task}/delta": st.delta,
                        f"{task}/lambda": st.lam,
                        f"{task}/brake": st.brake,
                    }
                )
            metrics[f"{task}/w"] = weights[k]
        if self.method.mixes_prompts:  # every prompt in every wave: its rollout success, over every rank
            metrics["rl_prompt_success"] = self.schedule.prompt_success(raw, plans)
        elif self.method.reports_rl_prompt:  # the one prompt each task rolled out (--rl-prompts train draws one each)
            n = len(plans) // cfg.rollout.rollout_waves
            if cfg.rollout.rollout_waves == 1:
                metrics["rl_prompt"] = {cfg.tasks[p.task]: p.prompt for p in plans}
            else:  # each wave drew its own: the iteration's success is theirs together, not one prompt's
                metrics["rl_prompt_waves"] = [
                    {cfg.tasks[p.task]: p.prompt for p in plans[w * n : (w + 1) * n]}
                    for w in range(cfg.rollout.rollout_waves)
                ]
        if self.selector is not None:  # the teacher each task will use next, its estimate and interval; the changes
            metrics["teacher"] = self.selector.log()
            metrics["teacher_changes"] = [h for h in self.selector.history if h["iteration"] == self.iteration]
        if cfg.uses_controller:
            # App. A.3: s <- s sqrt(f*/f) on the clip fraction; or, as an option, on the measured drift
            # of the deterministic policy (the same rule with the drift and its target); PPO / GRPO with
            # baseline_controller: the same rule on their cosine rate (a trust region; not in the paper)
            if cfg.step.controller == "drift":  # under drift_cap, the update's own drift: the cap's cut hides it
                f, target = metrics.get("drift_uncapped", metrics.get("drift", 0.0)), cfg.step.drift_target
            else:
                f, target = metrics.get("clip_fraction", 0.0), cfg.step.clip_fraction_target
            self.scale = controller_update(
                self.scale, f, target, cfg.step.controller_max_factor, cfg.step.scale_min, cfg.step.scale_max
            )
        times["total"] = time.perf_counter() - t0
        metrics.update({f"time/{k}": v for k, v in times.items()})
        self.iteration += 1
        return metrics

    LOG_KEYS = (
        "actor_loss",
        "value_loss",
        "clip_fraction",
        "approx_kl",
        "ratio_dev",
        "anchor_loss",
        "distill_loss",
        "distill_objective",
    )

    def _mean_logs(self, logs: dict[str, list]) -> dict[str, float]:
        """Per-minibatch logs averaged over minibatches (and ranks: a rank may have no entry of a key,
        e.g. no distillation step of its own)."""
        keys = [k for k in self.LOG_KEYS if k in logs or self.world > 1]
        if not keys:
            return {}
        sums = all_reduce_sum(torch.tensor([[float(np.sum(logs.get(k, []))), len(logs.get(k, []))] for k in keys]))
        return {k: s / n for k, (s, n) in zip(keys, sums.tolist()) if n}

    # ------------------------------------------------------------------ state, checkpoints and the run loop
    def state_dict(self, metrics: dict | None = None) -> dict:
        """What a checkpoint holds besides the weights; ``metrics``: the record of the iteration just finished,
        kept so that resume can restore its log line."""
        return {
            "iteration": self.iteration,
            "scale": self.scale,
            "gate": self.gate.state_dict(),
            **self.optim.state_dict(),  # opt_r, opt_d
            "gen": self.gen.get_state(),
            **self.schedule.state_dict(),  # np_rng, selector
            "config": self.cfg.to_dict(),
            "base_fingerprint": self.base_fingerprint,
            "probe": self.probe.state_dict() if self.probe is not None else None,
            "metrics": metrics,
            "held_teacher": self.held_teacher.state_dict() if self.held_teacher is not None else None,
        }

    def load_state_dict(self, state: dict, rank_state: dict | None = None) -> None:
        self.optim.load_state_dict(state)
        self.gate.load_state_dict(state["gate"])
        self.scale = state["scale"]
        self.iteration = state["iteration"]
        self.checkpointed_metrics = state.get("metrics")  # the last finished iteration's record (None: older ones)
        self.gen.set_state(state["gen"])
        self.schedule.load_state_dict(state)
        self.probe = Probe.from_state(state["probe"]) if state.get("probe") else None
        if self.held_teacher is not None:  # the ratchet's snapshot / the EMA, as the interrupted run held it
            self.held_teacher.load_state_dict(state["held_teacher"])
        if rank_state is not None:  # data-parallel: this rank's own sampler and probe
            self.gen.set_state(rank_state["gen"])
            self.probe = Probe.from_state(rank_state["probe"]) if rank_state.get("probe") else None

    def save(self, metrics: dict | None = None) -> Path:
        """Atomic checkpoint of iteration ``self.iteration`` (mosar.method.checkpointing.RunDir)."""
        cfg = self.cfg
        meta = {
            "kind": "posttrained",
            "method": cfg.method,
            "ablation": cfg.ablation,
            "iteration": self.iteration,
            "seed": cfg.seed,
            "train_config": cfg.to_dict(),
            "base": cfg.checkpoint,
        }
        rank_state = {"gen": self.gen.get_state(), "probe": self.probe.state_dict() if self.probe is not None else None}
        state = self.state_dict(metrics) if self.rank == 0 else {}
        return self.run_dir.save(self.iteration, self.policy, meta, state, rank_state)

    def load(self) -> bool:
        """Resume from out/latest if present (the newest intact kept iteration); returns whether it did."""
        found = self.run_dir.load()
        if found is None:
            return False
        d, state, weights = found
        check_same_config(  # before anything is read into this run
            self.out, self.cfg, state["config"], self.base_fingerprint, state.get("base_fingerprint")
        )
        load_matching_state(self.policy, weights, d)  # a renamed or missing tensor is refused, not skipped
        self.load_state_dict(state, self.run_dir.rank_state(d))
        return True

    def log(self, metrics: dict) -> None:
        self.run_dir.log(metrics)

    def run(self) -> list[dict]:
        """Iterations to ``cfg.iterations``, each checkpointed and logged; resumes with ``cfg.resume``."""
        console = Console()
        self.out.mkdir(parents=True, exist_ok=True)
        with exclusive_dir(self.out, "training run") if self.rank == 0 else contextlib.nullcontext():
            if self.cfg.resume and self.load():
                console.print(f"resumed {self.out} at iteration {self.iteration}")
                if self.rank == 0:
                    self.run_dir.repair_log(self.iteration, self.checkpointed_metrics, console)
            elif (self.out / "latest").exists():
                raise ValueError(
                    f"{self.out} already holds a run; pass --resume to continue it or choose another --out"
                )
            else:
                self.run_dir.start(self.cfg)
            barrier()
            history = []
            bar = progress_bar(self.cfg.method, console, self.progress)
            task = bar.add_task("train", total=self.cfg.iterations, completed=self.iteration)
            with bar, self._guard:
                while self.iteration < self.cfg.iterations:
                    m = self.iteration_step()
                    with self._guard.critical():  # a signal here waits until the checkpoint and its log line are in
                        self.save(m)
                        self.log(m)
                    history.append(m)
                    if self.rank == 0:
                        bar.update(task, completed=self.iteration)
                        console.print(report_line(m, self.cfg.tasks))
            return history

    def close(self) -> None:
        self.envs.close()
        self.run_dir.close()


def train_to_end(cfg: TrainConfig, progress: bool = True) -> None:
    """Train ``cfg`` through its last iteration, resuming from ``cfg.out/latest`` when a run is there
    (a finished run only reloads), and release its envs whatever happens."""
    trainer = Trainer(replace(cfg, resume=(Path(cfg.out) / "latest").exists()), progress=progress)
    try:
        trainer.run()
    finally:
        trainer.close()
