"""One trainer for MOSAR (Alg. 1, App. B.2), its baselines (PPO, GRPO, OPSD-S, OPSD-M) and its
ablations, as configurations. Each iteration: prompt schedule -> rollouts with the hybrid sampler ->
gate update (held fixed during the update) -> E epochs of minibatches, each an RL step U_R, then
teacher targets regenerated at theta_{i+1/2} and a distillation step U_D with its own AdamW state
-> step-size controller. Everything is logged, checkpointed atomically and resumable."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import shutil
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mosar.data import PERTURBATION_TYPES, task_prompts
from mosar.envs.scenes import TASKS
from mosar.policy.act import executed_steps, obs_to_torch
from mosar.flow.distill import distillation_loss, sample_distill_time, velocity_distillation_loss, weighted_distillation_objective
from mosar.flow.sampling import euler_sample, transition_logprob
from mosar.io import check_writable_dir, read_metrics_lines
from mosar.eval.protocols import load_prompt_file
from mosar.method.config import TrainConfig, legacy_config
from mosar.method.teacher_select import TeacherSelector
from mosar.policy.checkpoint import read_pointer
from mosar.method.dist import (all_reduce_max, all_reduce_min, all_reduce_sum, average_gradients, barrier, init_from_env, mean_over_ranks,
                               normalize_over_ranks)
from mosar.method.drift import Probe, snapshot, update_norms
from mosar.method.gate import TaskGate
from mosar.method.optim import AdamWConfig, clipped_step, make_adamw, rms_gradient, set_lr
from mosar.policy.device import autocast, resolve_device, to_device
from mosar.policy.interface import Prefix, sample_actions_hybrid
from mosar.rl.advantages import gae, grpo_advantages, mixed_group_mask, normalize_advantages, scale_actor_advantages
from mosar.rl.ppo import clipped_value_loss, dual_clip_actor_loss
from mosar.rl.schedule import controller_update, cosine_factor


class TrainingInterrupted(Exception):
    """SIGTERM or SIGINT during training: the unfinished iteration was dropped, the last checkpoint kept."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_code = 128 + signum


class SignalGuard:
    """While entered (in the main thread), SIGTERM and SIGINT raise ``TrainingInterrupted``, which drops
    the iteration in progress; inside ``critical()`` they are held until the section ends."""

    def __init__(self) -> None:
        self._in_critical = False
        self._pending: int | None = None
        self._old: dict = {}

    def _handler(self, signum, frame) -> None:
        if self._in_critical:
            self._pending = signum
        else:
            raise TrainingInterrupted(signum)

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGTERM, signal.SIGINT)}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    @contextlib.contextmanager
    def critical(self):
        self._in_critical = True
        try:
            yield
        finally:
            self._in_critical = False
        if self._pending is not None:
            signum, self._pending = self._pending, None
            raise TrainingInterrupted(signum)


class NonFiniteLoss(FloatingPointError):
    """Raised when a loss is NaN or infinite; the last good checkpoint is kept."""


@dataclass
class EnvPlan:
    """What one env does this iteration."""

    task: int  # index into cfg.tasks
    prompt: str
    is_student: bool  # its samples are distilled (and alpha_S-scaled in the actor term)
    condition: str  # teacher | student | ppo | opsd-a | opsd-b ...


@dataclass
class Batch:
    """The rollout batch B, flat over samples (one sample = one chunk's stochastic transition)."""

    vision: Tensor
    state: Tensor
    prompts: list[str]
    task: Tensor
    is_student: Tensor
    x_t: Tensor
    x_next: Tensor
    t: Tensor
    actions: Tensor  # the chunk the sampler returned (before clamping), (B, H, D)
    logp: Tensor
    value: Tensor
    returns: Tensor
    actor_adv: Tensor
    env: Tensor

    def __len__(self) -> int:
        return self.task.shape[0]


class Trainer:
    def __init__(self, cfg: TrainConfig, envs=None, progress: bool = True) -> None:
        from mosar.envs.tabletop import env_config_for
        from mosar.envs.vector import EnvSpec, make_envs
        from mosar.policy.checkpoint import load_policy

        self.cfg = cfg
        self.rank, self.world = init_from_env()  # torchrun: data-parallel learners (mosar.method.dist)
        self.progress = progress and self.rank == 0
        self._guard = SignalGuard()
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.out = check_writable_dir(cfg.out) if self.rank == 0 else Path(cfg.out)  # before any slow start-up
        self.device = resolve_device(cfg.device)  # an unusable device fails here, before any rollout
        self.policy = load_policy(cfg.checkpoint).to(self.device)
        self.policy.set_mode("posttrain")
        for g in cfg.freeze:  # e.g. the prefix transformer: Table A1 adapts the VLM body by LoRA only
            for p in self.policy.parameter_groups()[g]:
                p.requires_grad_(False)
        self.reference = None  # the frozen base: the OPSD teacher, and the RL step's anchor (rl_anchor > 0)
        if cfg.frozen_teacher or cfg.rl_anchor > 0:
            self.reference = load_policy(cfg.checkpoint).to(self.device)
            self.reference.requires_grad_(False)
            self.reference.eval()
        self.frozen_teacher = self.reference if cfg.frozen_teacher else None
        self.H, self.D = self.policy.chunk_horizon, self.policy.action_dim
        self.prompt_sets = {t: task_prompts(t) for t in cfg.tasks}
        self.teacher_prompts = [TASKS[t].instructions["specific"] for t in cfg.tasks]  # p_T of each task index
        self.gate = TaskGate(cfg.gate)
        self.selector = self._make_selector() if cfg.teacher_selection == "auto" else None
        self.scale = 1.0  # s of the step-size controller
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(cfg.seed + 7919 * self.rank)  # each rank its own sampler noise
        self.np_rng = np.random.default_rng([cfg.seed, 17])
        self._build_optimizers()
        self._set_rates()
        self.group_size = cfg.grpo_group_size if cfg.method == "grpo" else cfg.rollouts_per_state
        specs = []
        for k, task in enumerate(cfg.tasks):
            for j in range(cfg.envs_per_task):
                specs.append(EnvSpec(task, j // self.group_size, False, cfg.seed))  # a group shares its initial state
        self.own = self._owned_envs(len(specs))  # this rank's envs (all of them in one process)
        self.k_exec = executed_steps(self.policy)  # steps of a chunk run before re-planning (open-loop horizon)
        self.env_config = env_config_for(self.policy, time_limit=cfg.episode_chunks * self.k_exec)
        mine = [specs[i] for i in self.own]
        if envs is None and cfg.env_backend == "ray":
            from mosar.envs.ray_envs import RayEnvs  # optional extra

            envs = RayEnvs(mine, self.env_config, seed=cfg.seed, num_workers=cfg.workers or None, address=cfg.ray_address)
        self.envs = envs or make_envs(mine, self.env_config, seed=cfg.seed, num_workers=cfg.workers or None)
        self.num_envs = len(self.own)
        self.probe: Probe | None = None  # fixed observations for the deterministic policy's drift
        self.events: list[tuple] = []  # (kind, iteration, minibatch): the order of updates, for tests
        self.writer = None

    def _make_selector(self) -> TeacherSelector:
        """``teacher_selection auto``: candidates per task (training prompts; + Table A4's three; or a file)."""
        cfg = self.cfg
        if cfg.teacher_candidates in ("training", "training+table-a4"):
            cands = {t: [p.text for p in self.prompt_sets[t].train] for t in cfg.tasks}
            if cfg.teacher_candidates == "training+table-a4":
                for t in cfg.tasks:
                    cands[t] += [TASKS[t].instructions[k] for k in ("vague", "default", "specific")]
        else:
            data = load_prompt_file(cfg.teacher_candidates)
            cands = {t: [text for text, _ in data[t]] for t in cfg.tasks}
        return TeacherSelector({t: list(dict.fromkeys(c)) for t, c in cands.items()}, cfg.teacher_explore_iterations,
                               cfg.gate.tau_hi, cfg.gate.alpha_ema)

    def _owned_envs(self, total: int) -> list[int]:
        """Env ids of this rank: blocks of ``unit`` envs (a GRPO group stays on one rank) dealt
        round-robin over the ranks, so every rank holds every task."""
        cfg = self.cfg
        if self.world == 1:
            return list(range(total))
        unit = self.group_size
        if (cfg.envs_per_task // unit) % self.world:
            raise ValueError(f"envs_per_task {cfg.envs_per_task} does not split over {self.world} ranks "
                             f"(in blocks of {unit}); use a multiple of {unit * self.world}")
        return [i for i in range(total) if (i // unit) % self.world == self.rank]

    # ------------------------------------------------------------------ optimizers
    def _groups(self):
        pol = [p for n, p in self.policy.named_parameters() if p.requires_grad and not n.startswith("value_head.")]
        val = list(self.policy.value_head.parameters())
        return pol, val

    def _build_optimizers(self) -> None:
        cfg = self.cfg
        pol, val = self._groups()
        adam = AdamWConfig(max_grad_norm=cfg.max_grad_norm)
        kept_out = {id(p) for g in cfg.rl_freeze for p in self.policy.parameter_groups()[g]}
        rl_groups = [{"params": [p for p in pol if id(p) not in kept_out], "lr_scale": 1.0}]  # rl_freeze: not moved by U_R
        if cfg.uses_value:
            rl_groups.append({"params": val, "lr_scale": cfg.value_lr / (cfg.eta_0 if cfg.method == "mosar" else cfg.baseline_lr)})
        self.opt_r = self.opt_d = None
        if cfg.method == "mosar":
            if cfg.uses_rl:
                self.opt_r = make_adamw(rl_groups, cfg.eta_0, adam)
            if cfg.ablation == "shared-optimizer":
                self.opt_d = self.opt_r  # one AdamW state fed by both steps (App. C.1)
            else:
                self.opt_d = make_adamw([{"params": pol}], cfg.eta_0, adam)
        elif cfg.method in ("ppo", "grpo"):
            self.opt_r = make_adamw(rl_groups, cfg.baseline_lr, adam)
        else:  # opsd-s / opsd-m
            self.opt_d = make_adamw([{"params": pol}], cfg.baseline_lr, adam)

    def _set_rates(self) -> dict:
        """The step sizes of this iteration. MOSAR: eta_R = s eta_0 (controller), eta_D = 0.55 c_i eta_0
        with c_i a cosine over ``cosine_iterations`` scheduled iterations (App. A.3); the
        shared-optimizer ablation: eta_0 and 0.55 eta_0, no controller (App. C.1). Baselines: one rate,
        a cosine from ``baseline_lr`` over the run's own ``iterations`` (App. A.5: "a cosine learning
        rate starting from 5e-6" for the 20 iterations they train)."""
        cfg, i = self.cfg, self.iteration
        if cfg.method == "mosar":
            c = cosine_factor(i, cfg.cosine_iterations, cfg.cosine_floor)
            if cfg.ablation == "shared-optimizer":
                eta_r, eta_d = cfg.eta_0, cfg.distill_lr_scale * cfg.eta_0
            else:
                eta_r, eta_d = self.scale * cfg.eta_0, cfg.distill_lr_scale * c * cfg.eta_0
        else:
            c = cosine_factor(i, cfg.iterations, cfg.cosine_floor)
            eta_r = eta_d = cfg.baseline_lr * c
        self.rates = {"eta_R": eta_r if self.opt_r is not None else 0.0, "eta_D": eta_d if self.opt_d is not None else 0.0, "cosine": c}
        return self.rates

    # ------------------------------------------------------------------ prompt schedule
    def plan(self) -> tuple[list[EnvPlan], dict[int, str]]:
        """Per env its prompt and role for this iteration; per task its teacher prompt."""
        cfg, rng = self.cfg, self.np_rng
        plans: list[EnvPlan] = []
        teachers: dict[int, str] = {}
        for k, task in enumerate(cfg.tasks):
            spec = TASKS[task]
            if cfg.method == "mosar" and self.selector is not None and self.selector.exploring(self.iteration):
                # auto teacher, exploration: every env rolls out a candidate, all students, no teacher yet
                plans += [EnvPlan(k, p, True, "explore")
                          for p in self.selector.exploration_prompts(task, self.iteration, cfg.envs_per_task)]
            elif cfg.method == "mosar":
                auto = self.selector is not None
                pool = self.selector.students(task) if auto else [p.text for p in self.prompt_sets[task].train]
                students = [pool[i] for i in rng.choice(len(pool), cfg.num_student_prompts, replace=False)]
                teachers[k] = self.selector.teacher(task) if auto else self.teacher_prompts[k]
                plans += [EnvPlan(k, teachers[k], False, "teacher")] * cfg.teacher_envs_per_task
                for s, n in zip(students, cfg.student_env_split):
                    plans += [EnvPlan(k, s, True, "student")] * n
            elif cfg.method in ("ppo", "grpo"):
                if cfg.rl_prompts == "teacher":
                    prompt = self.teacher_prompts[k]
                else:
                    pool = [p.text for p in self.prompt_sets[task].train]
                    prompt = pool[int(rng.integers(len(pool)))]
                plans += [EnvPlan(k, prompt, False, "rl")] * cfg.envs_per_task
            elif cfg.method == "opsd-s":
                teachers[k] = self.teacher_prompts[k]
                plans += [EnvPlan(k, spec.instructions["vague"], True, "student")] * cfg.envs_per_task
            else:  # opsd-m: one perturbation type, its two training prompts on half the envs each
                ptype = PERTURBATION_TYPES[int(rng.integers(len(PERTURBATION_TYPES)))]
                a, b = [p.text for p in self.prompt_sets[task].train if p.type == ptype][:2]
                half = cfg.envs_per_task // 2
                plans += [EnvPlan(k, a, True, "opsd-a")] * half + [EnvPlan(k, b, True, "opsd-b")] * half
        return self._shuffle_roles(plans), teachers

    def _shuffle_roles(self, plans: list[EnvPlan]) -> list[EnvPlan]:
        """Deal each task's roles (teacher / student prompts, OPSD-M halves) over its envs in a fresh
        order every iteration, so no condition keeps a fixed set of layouts. The order is a function
        of (seed, iteration, task) only: every method sees the same one."""
        cfg, n = self.cfg, self.cfg.envs_per_task
        out = list(plans)
        for k in range(len(cfg.tasks)):
            perm = np.random.default_rng([cfg.seed, 29, self.iteration, k]).permutation(n)
            for j in range(n):
                out[k * n + j] = plans[k * n + perm[j]]
        return out

    # ------------------------------------------------------------------ rollouts
    @torch.no_grad()
    def rollout(self, plans: list[EnvPlan]) -> dict:
        """One fixed-budget episode per env with the hybrid sampler; returns the raw samples."""
        cfg, pol = self.cfg, self.policy
        obs = self.envs.reset([p.prompt for p in plans], episode=self.iteration)
        n_env, L = self.num_envs, cfg.episode_chunks
        active = np.ones(n_env, dtype=bool)
        rec: dict[str, list] = {k: [] for k in ("vision", "state", "x_t", "x_next", "t", "actions", "logp", "value", "env", "chunk")}
        rewards = np.zeros((L, n_env), np.float32)
        term = np.zeros((L, n_env), bool)
        trunc = np.zeros((L, n_env), bool)
        valid = np.zeros((L, n_env), bool)
        values = np.zeros((L, n_env), np.float32)
        final_value = np.zeros(n_env, np.float32)
        success = np.zeros(n_env, bool)
        dev = self.device
        for c in range(L):
            idx = np.nonzero(active)[0]
            images, state = to_device(*obs_to_torch(obs, pol.cfg.cameras, idx), device=dev)  # one transfer in per chunk
            prompts = [plans[i].prompt for i in idx]
            x1 = torch.randn((len(idx), self.H, self.D), generator=self.gen).to(dev)
            with autocast(dev):
                vision = pol.encode_vision(images)
                prefix = pol.encode_prefix(vision, state, prompts)
                v = pol.value(prefix).float() if cfg.uses_value else torch.zeros(len(idx), device=dev)
                hs = sample_actions_hybrid(pol, prefix, x1, cfg.num_denoise_steps, cfg.stochastic_window, cfg.noise_level, self.gen)
            if not torch.isfinite(hs.actions).all():
                raise NonFiniteLoss(f"the policy produced non-finite actions at iteration {self.iteration}")
            acts = np.zeros((n_env, self.H, self.D))
            acts[idx] = hs.actions.float().clamp(-1, 1).cpu().numpy()
            step = self.envs.step_chunk(np.ascontiguousarray(acts[:, : self.k_exec]))
            obs = step.obs
            for key, val in (("vision", vision), ("state", state), ("x_t", hs.x_t), ("x_next", hs.x_next), ("t", hs.t),
                             ("actions", hs.actions.float()), ("logp", hs.logp), ("value", v)):
                rec[key].append(val)
            rec["env"].append(torch.as_tensor(idx))
            rec["chunk"].append(torch.full((len(idx),), c))
            valid[c, idx] = True
            values[c, idx] = v.cpu().numpy()
            rewards[c, idx] = step.reward[idx]
            term[c, idx] = step.terminated[idx]
            trunc[c, idx] = step.truncated[idx] | (c == L - 1) & ~step.terminated[idx]
            success[idx] = step.success[idx]
            done_now = idx[term[c, idx] | trunc[c, idx]]
            boot = done_now[trunc[c, done_now]]
            if len(boot) and cfg.uses_value:  # value of the final observation after a time-limit truncation
                im, st = to_device(*obs_to_torch(obs, pol.cfg.cameras, boot), device=dev)
                with autocast(dev):
                    fv = pol.value(pol.encode_prefix(pol.encode_vision(im), st, [plans[i].prompt for i in boot]))
                final_value[boot] = fv.float().cpu().numpy()
            active[done_now] = False
            if not active.any():
                break
        data = {k: torch.cat(v) for k, v in rec.items()}
        return data | {"rewards": rewards, "term": term, "trunc": trunc, "valid": valid, "values": values,
                       "final_value": final_value, "success": success}

    def build_batch(self, raw: dict, plans: list[EnvPlan]) -> Batch:
        """GAE (or GRPO group advantages), batch normalisation and alpha_S scaling (App. B.3)."""
        cfg = self.cfg
        L = raw["valid"].shape[0]
        env, chunk = raw["env"].numpy(), raw["chunk"].numpy()
        if cfg.method == "grpo":
            ret_env = raw["success"].astype(np.float32)
            adv_env = grpo_advantages(torch.from_numpy(ret_env), cfg.grpo_group_size).numpy()
            adv = torch.from_numpy(adv_env[env])
            returns = torch.from_numpy(ret_env[env])
        else:
            values = raw["values"]
            next_values = np.zeros_like(values)
            next_values[:-1] = values[1:]
            trunc = raw["trunc"]
            next_values[trunc] = np.broadcast_to(raw["final_value"], values.shape)[trunc]
            a, r = gae(*(torch.from_numpy(x) for x in (raw["rewards"], values, next_values, raw["term"], trunc)), cfg.gamma, cfg.gae_lambda)
            adv = a[chunk, env]
            returns = r[chunk, env]
        is_student = torch.tensor([plans[e].is_student for e in env])
        # GRPO differs from PPO only in the advantage (App. A.5): its group-standardised returns are
        # used as they are; GAE advantages are normalised over B (Table A1)
        keep = torch.ones(len(env), dtype=torch.bool)
        if cfg.drop_uniform_groups:  # all-success / all-failure groups of k rollouts of one state: no actor signal
            keep = mixed_group_mask(torch.from_numpy(raw["success"]), self.group_size)[torch.from_numpy(env)]
        if cfg.method == "grpo":
            actor_adv = adv.to(torch.float32)
        else:
            actor_adv = torch.zeros(len(env), dtype=torch.float32)
            actor_adv[keep] = normalize_over_ranks(adv[keep])
        if cfg.advantage_control == "negate":  # controls: an update that should not help
            actor_adv = -actor_adv
        elif cfg.advantage_control == "random":
            actor_adv = torch.randn(actor_adv.shape, generator=self.gen) * keep
        if cfg.method == "mosar":
            actor_adv = scale_actor_advantages(actor_adv, is_student, cfg.alpha_s)
        dev = self.device
        return Batch(raw["vision"], raw["state"], [plans[e].prompt for e in env], torch.tensor([plans[e].task for e in env]),
                     is_student, raw["x_t"], raw["x_next"], raw["t"], raw["actions"], raw["logp"], raw["value"], returns.to(dev),
                     actor_adv.to(dev), raw["env"])

    # ------------------------------------------------------------------ gate
    def update_gate(self, raw: dict, plans: list[EnvPlan]) -> dict[int, float]:
        """Alg. 1 lines 5-7 once per iteration; returns the weights held during the update."""
        cfg = self.cfg
        succ = raw["success"]
        weights: dict[int, float] = {}
        self._rates = {}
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
            self._rates[k] = (r_t, r_s)
            if cfg.method == "mosar" and tn == 0:  # auto teacher still exploring: nothing to distil, the gate waits
                weights[k] = 0.0
            elif cfg.method == "mosar":
                w = self.gate.update(task, r_t, r_s)
                weights[k] = 1.0 if cfg.ablation == "no-task-weights" else w
            else:
                weights[k] = 1.0
        return weights

    def opsd_m_teachers(self, raw: dict, plans: list[EnvPlan]) -> dict[int, str]:
        """OPSD-M: the prompt of the pair with the higher rollout success teaches, the other learns."""
        teachers = {}
        for k in range(len(self.cfg.tasks)):
            by = {}
            for cond in ("opsd-a", "opsd-b"):
                ids = [i for i, p in enumerate(plans) if p.task == k and p.condition == cond]
                hits, n = all_reduce_sum(torch.tensor([float(raw["success"][ids].sum()), len(ids)])).tolist()
                by[cond] = (hits / n, plans[ids[0]].prompt, ids)
            if by["opsd-a"][0] == by["opsd-b"][0]:  # a tie: broken at random with the run's generator
                best = ("opsd-a", "opsd-b")[int(self.np_rng.integers(2))]
            else:
                best = "opsd-a" if by["opsd-a"][0] > by["opsd-b"][0] else "opsd-b"
            teachers[k] = by[best][1]
            for i in by[best][2]:
                plans[i] = EnvPlan(k, plans[i].prompt, False, "opsd-teacher")
        return teachers

    # ------------------------------------------------------------------ update steps
    def _velocity(self, policy, vision, state, prompts):
        prefix = policy.encode_prefix(vision, state, prompts)
        return prefix, (lambda x, t: policy.velocity(prefix, x, t))

    def rl_step(self, b: Batch, mb: Tensor, first: bool) -> dict:
        """U_R: PPO on Eq. 10 over the minibatch (dual clip A4, clipped value loss, alpha_S); with
        ``rl_anchor`` = beta > 0, plus beta times ``anchor_loss`` (not in the paper)."""
        cfg = self.cfg
        prompts = [b.prompts[i] for i in mb.tolist()]
        with autocast(self.device):  # bf16 on CUDA; the log-prob and the losses are fp32 (App. B.3)
            prefix, field_fn = self._velocity(self.policy, b.vision[mb], b.state[mb], prompts)
            logp = transition_logprob(field_fn, b.x_t[mb], b.x_next[mb], b.t[mb], cfg.num_denoise_steps, cfg.noise_level)
            vprefix = prefix.detach() if cfg.value_detach else prefix
            value = self.policy.value(vprefix).float() if cfg.uses_value else None
            anchor = self.anchor_loss(b, mb, prefix, prompts) if cfg.rl_anchor > 0 else None
        actor = dual_clip_actor_loss(logp, b.logp[mb], b.actor_adv[mb], cfg.clip_eps, cfg.dual_clip)
        warmup = self.iteration < cfg.value_warmup  # value warm-up: the critic learns before the actor moves
        loss = torch.zeros((), device=self.device) if warmup else actor.loss.mean()  # no actor gradient at all
        loss = loss if anchor is None or warmup else loss + cfg.rl_anchor * anchor
        logs = {} if anchor is None else {"anchor_loss": float(anchor.detach())}
        vloss = torch.zeros((), device=self.device)
        if cfg.uses_value:
            vloss = clipped_value_loss(value, b.value[mb], b.returns[mb], cfg.value_clip).mean()
            loss = loss + cfg.value_loss_coef * vloss
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"non-finite RL loss at iteration {self.iteration}")
        dev = float((actor.ratio.detach() - 1).abs().max())
        if first and dev > cfg.ratio_tolerance:
            raise RuntimeError(f"on-policy ratio check failed: max |rho - 1| = {dev:.2e} on the first minibatch "
                               f"(tolerance {cfg.ratio_tolerance}); the log-prob recomputation is off-policy")
        self.policy.zero_grad(set_to_none=True)  # also the rl_freeze groups, whose gradient U_R leaves unused
        loss.backward()
        average_gradients(self._params(self.opt_r))
        set_lr(self.opt_r, self.rates["eta_R"])  # one state may serve both steps (shared-optimizer ablation)
        clipped_step(self.opt_r, cfg.max_grad_norm)
        return {"actor_loss": float(actor.loss.detach().mean()), "value_loss": float(vloss.detach()), "clip_fraction": float(actor.clip_fraction),
                "approx_kl": float(actor.approx_kl), "ratio_dev": dev, **logs}

    def anchor_loss(self, b: Batch, mb: Tensor, prefix: Prefix, prompts: list[str]) -> Tensor:
        """The RL step's anchor: the per-step KL of the policy's denoising kernels to the frozen base's,
        ``velocity_distillation_loss`` at flow-path points of the sampled chunks, averaged over the
        minibatch; under each sample's own prompt (its ``prefix``, ``prompts``), or, with ``anchor_prompt``
        teacher, under the task's teacher prompt (the strong prompt's policy held at the base's). With
        ``anchor_scope`` expert the policy's prefix is cut from the graph, so the term's gradient reaches the
        action expert only and the language pathway (LoRA, prefix) is left to the other losses. The
        KL-to-reference term of GRPO / RLHF objectives, which the paper's RL step does not have."""
        actions = b.actions[mb]
        eps = torch.randn(actions.shape, generator=self.gen).to(self.device)
        t = sample_distill_time(len(mb), self.gen).to(self.device)
        expert_only = self.cfg.anchor_scope == "expert"
        if self.cfg.anchor_prompt == "teacher":
            prompts = [self.teacher_prompts[int(k)] for k in b.task[mb]]
            with torch.set_grad_enabled(not expert_only):  # no prefix graph that would only be cut below
                prefix = self.policy.encode_prefix(b.vision[mb], b.state[mb], prompts)
        if expert_only:
            prefix = prefix.detach()
        with torch.no_grad():
            _, ref_fn = self._velocity(self.reference, b.vision[mb], b.state[mb], prompts)
        field_fn = lambda x, s: self.policy.velocity(prefix, x, s)  # noqa: E731
        return velocity_distillation_loss(field_fn, ref_fn, actions, eps, t).mean()  # fp32

    @torch.no_grad()
    def teacher_targets(self, b: Batch, idx: Tensor, teachers: dict[int, str]) -> Tensor:
        """a_T = sg[pi(o, p_T; x_1)], fresh x_1, deterministic sampler, under the task's teacher
        prompt, at the current parameters (theta_{i+1/2}) for MOSAR, the frozen initial policy for OPSD
        (``teacher`` frozen / current overrides either)."""
        policy = self.frozen_teacher or self.policy
        prompts = [teachers[int(b.task[i])] for i in idx.tolist()]
        x1 = torch.randn((len(idx), self.H, self.D), generator=self.gen).to(self.device)
        with autocast(self.device):
            _, field_fn = self._velocity(policy, b.vision[idx], b.state[idx], prompts)
            return euler_sample(field_fn, x1, self.cfg.num_denoise_steps).float()

    def distill_objective(self, b: Batch, idx: Tensor, targets: Tensor, weights: dict[int, float],
                          teachers: dict[int, str] | None = None) -> tuple[Tensor, Tensor]:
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
            if self.cfg.distill_loss == "velocity":
                if teachers is None:
                    raise ValueError("distill_loss 'velocity' needs the teacher prompts")
                with torch.no_grad():  # the teacher's field at the same points: sg[v(x_t, t | o, p_T)]
                    _, teacher_fn = self._velocity(self.frozen_teacher or self.policy, b.vision[idx], b.state[idx],
                                                   [teachers[int(b.task[i])] for i in idx.tolist()])
                per = velocity_distillation_loss(field_fn, teacher_fn, targets, eps, t)  # fp32
            else:
                per = distillation_loss(field_fn, targets, eps, t)  # fp32
        keep = keep.to(dev)
        per_all = per.new_zeros(n_students).masked_scatter(keep, per)  # zero-weight samples: no forward, no gradient
        w_all = torch.zeros(n_students, device=dev).masked_scatter(keep, w.to(dev))
        return weighted_distillation_objective(per_all, w_all), per

    def distill_step(self, b: Batch, idx: Tensor, targets: Tensor, weights: dict[int, float],
                     teachers: dict[int, str] | None = None) -> dict:
        """U_D: Eq. 9 over the minibatch's student samples with its own AdamW state and eta_D."""
        loss, per = self.distill_objective(b, idx, targets, weights, teachers)
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"non-finite distillation loss at iteration {self.iteration}")
        self.opt_d.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients(self._params(self.opt_d))
        set_lr(self.opt_d, self.rates["eta_D"])  # in the shared-optimizer ablation: 0.55 eta_0 on the shared state
        clipped_step(self.opt_d, self.cfg.max_grad_norm)
        return {"distill_loss": float(per.detach().mean()), "distill_objective": float(loss.detach())}

    @staticmethod
    def _params(opt) -> list:
        return [p for g in opt.param_groups for p in g["params"]]

    def idle_distill_step(self) -> None:
        """Data-parallel only: this rank has no kept student sample in the minibatch but another has;
        it joins the step with a zero gradient, so the parameters stay the same on every rank."""
        self.opt_d.zero_grad(set_to_none=True)
        average_gradients(self._params(self.opt_d))
        set_lr(self.opt_d, self.rates["eta_D"])
        clipped_step(self.opt_d, self.cfg.max_grad_norm)

    # ------------------------------------------------------------------ one iteration
    def collect(self) -> tuple[list[EnvPlan], dict[int, str], dict, dict[int, float], Batch]:
        """Alg. 1 lines 1-9: prompt schedule, rollouts, gate update, the batch B."""
        plans, teachers = self.plan()
        plans = [plans[i] for i in self.own]  # this rank's envs
        raw = self.rollout(plans)
        if self.cfg.method == "opsd-m":
            teachers = self.opsd_m_teachers(raw, plans)
        weights = self.update_gate(raw, plans)
        if self.selector is not None:
            self.observe_teachers(raw, plans)
        return plans, teachers, raw, weights, self.build_batch(raw, plans)

    def observe_teachers(self, raw: dict, plans: list[EnvPlan]) -> None:
        """``teacher_selection auto``: this iteration's success of every candidate rolled out (over every
        rank's envs) to the selector, which may choose the next iteration's teacher."""
        sel = self.selector
        for k, task in enumerate(self.cfg.tasks):
            cands = sel.tasks[task].candidates
            counts = torch.zeros(len(cands), 2)
            for i, p in enumerate(plans):
                if p.task == k and p.prompt in cands:
                    counts[cands.index(p.prompt)] += torch.tensor([float(raw["success"][i]), 1.0])
            counts = all_reduce_sum(counts)
            sel.observe(task, self.iteration, {c: (float(h), int(n)) for c, (h, n) in zip(cands, counts.tolist()) if n})

    def iteration_step(self) -> dict:
        cfg = self.cfg
        times = {"rollout": 0.0, "rl": 0.0, "teacher_targets": 0.0, "distill": 0.0}
        t0 = time.perf_counter()
        rates = self._set_rates()
        plans, teachers, raw, weights, batch = self.collect()
        times["rollout"] = time.perf_counter() - t0
        if self.probe is None and cfg.probe_per_cell:
            self.probe = Probe.from_batch(batch, plans, cfg.tasks, cfg.probe_per_cell, self.H, self.D, cfg.seed + 101)
            self.probe.measure(self.policy, cfg.num_denoise_steps)
        groups = {k: v for k, v in self.policy.parameter_groups().items() if v and v[0].requires_grad}
        before = snapshot(groups)
        logs: dict[str, list] = {}
        mb_count, first = 0, True
        if self.world > 1 and all_reduce_min(float(len(batch))) < cfg.num_minibatches:  # every rank must step together
            raise ValueError(f"a rank collected fewer samples than num_minibatches={cfg.num_minibatches}; use more envs")
        for epoch in range(cfg.epochs):
            perm = torch.randperm(len(batch), generator=self.gen)
            for mb in torch.tensor_split(perm, cfg.num_minibatches):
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
        samples, hits, episodes = all_reduce_sum(torch.tensor([len(batch), float(raw["success"].sum()),
                                                               len(raw["success"])])).tolist()  # over every rank
        metrics = {"iteration": self.iteration, "samples": int(samples), "success": hits / episodes, "s": self.scale, **rates}
        metrics["eta_D_over_eta_R"] = rates["eta_D"] / rates["eta_R"] if rates["eta_R"] else float("nan")
        metrics.update(self._mean_logs(logs))
        if "ratio_dev" in logs:
            metrics["first_minibatch_ratio_dev"] = -all_reduce_min(-logs["ratio_dev"][0])  # the worst rank's
        metrics.update({f"update_norm/{k}": v for k, v in update_norms(before, groups).items()})
        if self.probe is not None:  # per-cell drift from this rank's probe; the totals averaged over ranks
            drift = self.probe.measure(self.policy, cfg.num_denoise_steps)
            drift.update(mean_over_ranks({k: drift[k] for k in ("drift", "drift_total")}))
            metrics.update(drift)
        metrics["rms_grad_R"] = rms_gradient(self.opt_r) if self.opt_r is not None else float("nan")
        metrics["rms_grad_D"] = rms_gradient(self.opt_d) if self.opt_d is not None else float("nan")
        for k, task in enumerate(cfg.tasks):
            r_t, r_s = self._rates[k]
            st = self.gate.states.get(task)
            metrics[f"{task}/r_T_raw"] = r_t
            metrics[f"{task}/r_S_raw"] = r_s
            if st is not None:
                metrics.update({f"{task}/r_T": st.r_teacher, f"{task}/r_S": st.r_student, f"{task}/delta": st.delta,
                                f"{task}/lambda": st.lam, f"{task}/brake": st.brake})
            metrics[f"{task}/w"] = weights[k]
        if self.selector is not None:  # the teacher each task will use next, its estimate and interval; the changes
            metrics["teacher"] = self.selector.log()
            metrics["teacher_changes"] = [h for h in self.selector.history if h["iteration"] == self.iteration]
        if cfg.uses_rl and cfg.method == "mosar" and cfg.ablation != "shared-optimizer":
            # App. A.3: s <- s sqrt(f*/f) on the clip fraction; or, as an option, on the measured drift
            # of the deterministic policy (the same rule with the drift and its target)
            if cfg.controller == "drift":
                f, target = metrics.get("drift", 0.0), cfg.drift_target
            else:
                f, target = metrics.get("clip_fraction", 0.0), cfg.clip_fraction_target
            self.scale = controller_update(self.scale, f, target, cfg.controller_max_factor, cfg.scale_min, cfg.scale_max)
        times["total"] = time.perf_counter() - t0
        metrics.update({f"time/{k}": v for k, v in times.items()})
        self.iteration += 1
        return metrics

    LOG_KEYS = ("actor_loss", "value_loss", "clip_fraction", "approx_kl", "ratio_dev", "anchor_loss", "distill_loss", "distill_objective")

    def _mean_logs(self, logs: dict[str, list]) -> dict[str, float]:
        """Per-minibatch logs averaged over minibatches (and ranks: a rank may have no entry of a key,
        e.g. no distillation step of its own)."""
        keys = [k for k in self.LOG_KEYS if k in logs or self.world > 1]
        if not keys:
            return {}
        sums = all_reduce_sum(torch.tensor([[float(np.sum(logs.get(k, []))), len(logs.get(k, []))] for k in keys]
                                           ))
        return {k: s / n for k, (s, n) in zip(keys, sums.tolist()) if n}

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path:
        """Atomic checkpoint of iteration ``self.iteration``: out/iter_XXXX/ then the 'latest' pointer."""
        from mosar.policy.checkpoint import save_policy, write_checksums

        d = self.out / f"iter_{self.iteration:04d}"
        tmp = self.out / f".tmp_iter_{self.iteration:04d}"
        if self.rank > 0:  # data-parallel: a rank's own sampler state goes beside rank 0's checkpoint
            part = self.out / f".rank{self.rank}_iter_{self.iteration:04d}.pt"
            torch.save({"gen": self.gen.get_state(), "probe": self.probe.state_dict() if self.probe is not None else None},
                       part.with_name(part.name + ".tmp"))
            os.replace(part.with_name(part.name + ".tmp"), part)
            barrier()
            barrier()
            return d
        barrier()
        if tmp.exists():
            shutil.rmtree(tmp)
        save_policy(tmp, self.policy, {"kind": "posttrained", "method": self.cfg.method, "ablation": self.cfg.ablation,
                                        "iteration": self.iteration, "seed": self.cfg.seed, "train_config": self.cfg.to_dict(),
                                        "base": self.cfg.checkpoint})
        state = {"iteration": self.iteration, "scale": self.scale, "gate": self.gate.state_dict(),
                 "opt_r": self.opt_r.state_dict() if self.opt_r is not None else None,
                 "opt_d": self.opt_d.state_dict() if self.opt_d is not None and self.opt_d is not self.opt_r else None,
                 "gen": self.gen.get_state(), "np_rng": self.np_rng.bit_generator.state, "config": self.cfg.to_dict(),
                 "probe": self.probe.state_dict() if self.probe is not None else None,
                 "selector": self.selector.state_dict() if self.selector is not None else None}
        torch.save(state, tmp / "trainer_state.pt")
        for r in range(1, self.world):
            os.replace(self.out / f".rank{r}_iter_{self.iteration:04d}.pt", tmp / f"rank{r}_state.pt")
        write_checksums(tmp)
        if d.exists():
            shutil.rmtree(d)
        os.replace(tmp, d)
        pointer = self.out / "latest"
        ptmp = self.out / "latest.tmp"
        ptmp.write_text(d.name)
        os.replace(ptmp, pointer)
        for old in sorted(self.out.glob("iter_*"))[:-2]:  # keep the last two
            shutil.rmtree(old, ignore_errors=True)
        barrier()
        return d

    def resume_candidates(self) -> list[Path]:
        """Kept iterations to resume from, best first: the one ``latest`` names (when it names one), then
        older ones."""
        name = read_pointer(self.out / "latest")
        named = [self.out / name] if name else []
        older = sorted((d for d in self.out.glob("iter_*") if d.is_dir() and d not in named), reverse=True)
        return named + older

    def load(self) -> bool:
        """Resume from out/latest if present; returns whether it did. A kept iteration whose files are
        missing, truncated or corrupted (checksums.json) is skipped, with a message, for the one before."""
        from rich.console import Console

        from mosar.policy.checkpoint import CorruptCheckpoint, read_weights, verify_checkpoint

        candidates = self.resume_candidates()
        if not candidates:
            return False
        problems = []
        for d in candidates:
            try:
                if not (d / "trainer_state.pt").exists():
                    raise CorruptCheckpoint(f"checkpoint {str(d)!r}: trainer_state.pt is missing")
                verify_checkpoint(d)
                state = torch.load(d / "trainer_state.pt", weights_only=False)
                weights = read_weights(d)  # unverified (no checksums.json) and truncated: refused here too
                break
            except (CorruptCheckpoint, RuntimeError, EOFError, OSError, pickle.UnpicklingError) as e:
                problems.append(str(e))
                Console(stderr=True).print(f"[yellow]cannot resume from {d.name}: {e}[/]")
        else:
            raise ValueError(f"cannot resume {self.out}: no kept iteration is intact ({'; '.join(problems)})")
        if problems:
            Console(stderr=True).print(f"[yellow]resuming from {d.name} instead[/]")
        free = {"resume": None, "workers": None, "threads": None, "iterations": None, "env_backend": None, "ray_address": None,
                "out": None}  # a run directory may be moved
        mine = self.cfg.to_dict() | free  # free: may change on resume
        theirs = TrainConfig().to_dict() | legacy_config(state["config"]) | free  # a field added later had its default then
        if mine != theirs:
            diff = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
            raise ValueError(f"cannot resume {self.out}: its checkpoint was written with another configuration (differs in {diff})")
        self.policy.load_state_dict(weights, strict=False)
        self._build_optimizers()
        if state["opt_r"] is not None:
            self.opt_r.load_state_dict(state["opt_r"])
        if state["opt_d"] is not None:
            self.opt_d.load_state_dict(state["opt_d"])
        self.gate.load_state_dict(state["gate"])
        self.scale = state["scale"]
        self.iteration = state["iteration"]
        self.gen.set_state(state["gen"])
        self.np_rng.bit_generator.state = state["np_rng"]
        self.probe = Probe.from_state(state["probe"]) if state.get("probe") else None
        if self.selector is not None and state.get("selector"):
            self.selector.load_state_dict(state["selector"])
        if self.rank > 0:
            mine = torch.load(d / f"rank{self.rank}_state.pt", weights_only=False)
            self.gen.set_state(mine["gen"])
            self.probe = Probe.from_state(mine["probe"]) if mine.get("probe") else None
        return True

    # ------------------------------------------------------------------ run
    def log(self, metrics: dict) -> None:
        if self.rank > 0:
            return
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(metrics) + "\n")
        if self.cfg.tensorboard:
            if self.writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(self.out / "tb"))
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(k, v, metrics["iteration"])
            self.writer.flush()

    def run(self) -> list[dict]:
        from rich.console import Console

        console = Console()
        self.out.mkdir(parents=True, exist_ok=True)
        if self.cfg.resume and self.load():
            console.print(f"resumed {self.out} at iteration {self.iteration}")
            # drop log lines of iterations after the checkpoint (an interrupted iteration), a torn last line too
            path = self.out / "metrics.jsonl"
            if path.exists() and self.rank == 0:
                lines, torn = read_metrics_lines(path)
                if torn:
                    console.print(f"[yellow]{path}: dropped a torn last line (the interrupted iteration's): {torn[:60]!r}[/]")
                lines = [l for l in lines if json.loads(l)["iteration"] < self.iteration]
                path.write_text("".join(l + "\n" for l in lines))
        elif (self.out / "latest").exists():
            raise ValueError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        elif self.rank == 0:
            (self.out / "metrics.jsonl").unlink(missing_ok=True)
            (self.out / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2))
        barrier()
        history = []
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn(f"{self.cfg.method} iterations"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                       console=console, disable=not self.progress, transient=True)
        task = bar.add_task("train", total=self.cfg.iterations, completed=self.iteration)
        bar.start()
        with self._guard:
            while self.iteration < self.cfg.iterations:
                try:
                    m = self.iteration_step()
                except BaseException:
                    bar.stop()
                    raise
                with self._guard.critical():  # a signal here waits until the checkpoint and its log line are written
                    self.save()
                    self.log(m)
                history.append(m)
                if self.rank == 0:
                    self._report(bar, task, m, console)
        bar.stop()
        return history

    def _report(self, bar, task, m: dict, console) -> None:
        bar.update(task, completed=self.iteration)
        tasks = "  ".join(f"{t[:10]} rT={m.get(f'{t}/r_T_raw', float('nan')):.2f} rS={m.get(f'{t}/r_S_raw', float('nan')):.2f} "
                          f"w={m[f'{t}/w']:.2f}" for t in self.cfg.tasks)
        console.print(f"[bold]iter {m['iteration']}[/] success {m['success']:.2f} clip {m.get('clip_fraction', float('nan')):.3f} "
                      f"s {m['s']:.2f} | {tasks} | {m['time/total']:.1f}s (rollout {m['time/rollout']:.1f})")

    def close(self) -> None:
        self.envs.close()
        if self.writer is not None:
            self.writer.close()


def train_to_end(cfg: TrainConfig, progress: bool = True) -> None:
    """Train ``cfg`` through its last iteration, resuming from ``cfg.out/latest`` when a run is there
    (a finished run only reloads), and release its envs whatever happens."""
    trainer = Trainer(replace(cfg, resume=(Path(cfg.out) / "latest").exists()), progress=progress)
    try:
        trainer.run()
    finally:
        trainer.close()
