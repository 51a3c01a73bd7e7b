"""The methods as registered objects: what MOSAR, PPO, GRPO, OPSD-S and OPSD-M (and MOSAR's ablations) supply to the
one iteration of Alg. 1 that ``Trainer`` runs: which steps run (U_R, U_D), the prompt plan of a task, the teacher
of the distillation step, the task weight, the actor's advantage scaling, the AdamW states and their step sizes,
and the checks of the options a method takes. Nothing outside this module branches on the method's name.

A new method is a subclass registered in ``METHODS`` (and a value of ``TrainConfig.method``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import Tensor

from mosar.constants import check_env_split
from mosar.data import PERTURBATION_TYPES
from mosar.method.batch import EnvPlan, Rollout
from mosar.method.dist import all_reduce_sum
from mosar.method.gate import TaskGate
from mosar.method.optim import make_adamw
from mosar.rl.advantages import scale_actor_advantages
from mosar.rl.schedule import cosine_factor

if TYPE_CHECKING:  # annotations only: the config's properties ask the method, the schedule asks it for its plan
    from mosar.method.config import TrainConfig  # cycle
    from mosar.method.schedule import PromptSchedule  # cycle


def deal(rng: np.random.Generator, prompts: int, cards: int) -> list[int]:
    """``cards`` indices of ``prompts`` from fresh random permutations laid end to end, so every index holds
    ``floor`` or ``ceil`` of cards / prompts (``rl_prompts`` mixed and dealt)."""
    order = np.concatenate([rng.permutation(prompts) for _ in range(-(-cards // prompts))])[:cards]
    return [int(i) for i in order]


def mixed_prompts(pool: list[str], envs: int, group: int, rng: np.random.Generator) -> list[str]:
    """``rl_prompts mixed``: a prompt per env, one per group of ``group`` envs (an initial state's rollouts), the
    pool dealt over the groups in fresh random orders, so that every prompt holds ``floor`` or ``ceil`` of
    (groups / prompts) of them."""
    return dealt_prompts(pool, deal(rng, len(pool), -(-envs // group)), envs, group)


def dealt_prompts(pool: list[str], deck: list[int], envs: int, group: int) -> list[str]:
    """``rl_prompts dealt``: a prompt per env, one per group of ``group`` envs, the next groups' cards taken off
    ``deck`` (the iteration's deal of pool indices, ``PromptSchedule.iteration_deck``), which it shortens."""
    groups = -(-envs // group)
    if len(deck) < groups:
        raise ValueError(f"the iteration's deck holds {len(deck)} cards, a wave needs {groups}")
    cards, deck[:] = deck[:groups], deck[groups:]
    return [pool[cards[j // group]] for j in range(envs)]


def _ratchet_refusal(cfg: TrainConfig) -> str:
    return (
        "teacher 'ratchet' judges the policy by its rollouts under one fixed teacher prompt: MOSAR with "
        f"teacher_selection fixed only (got method {cfg.method!r}, teacher_selection {cfg.distill.teacher_selection!r})"
    )


def _climb_critic(group: int) -> dict:
    """The milestone's critic (issue 43): warmed up one iteration on the base's rollouts, fitted 1000 steps on each
    batch by the value loss only, cross-fitted within groups of ``group`` rollouts of one initial state."""
    return dict(value_warmup=1, value_fit_steps=1000, value_crossfit=True, value_detach=True, rollouts_per_state=group)


#: the milestone's baseline step: AdamW s x 6e-6 with s from the drift controller, the prompts dealt over the groups
_CLIMB_BASELINE = dict(baseline_lr=6e-6, baseline_controller=True, rl_prompts="dealt")


class TrainingMethod:
    """The defaults: a method with neither step. Subclasses say what they run and supply its pieces."""

    name: ClassVar[str]
    distills: ClassVar[bool] = False  # U_D with teacher targets
    rl: ClassVar[bool] = False  # U_R (PPO over the denoising chain)
    auto_teacher_frozen: ClassVar[bool] = True  # what teacher 'auto' means: the frozen base (OPSD) or the policy
    reports_rl_prompt: ClassVar[bool] = False  # log the prompt each task rolled out

    @property
    def mixes_prompts(self) -> bool:
        """Whether a task's envs roll out several prompts in one wave, one per group of an initial state (the roles
        are then dealt in blocks of a group)."""
        return False

    takes_baseline_controller: ClassVar[bool] = False  # the drift controller on the baseline's rate
    group_advantage_note: ClassVar[str] = "does not take it (use method grpo)"  # why rl_advantage group is refused
    shuffle_hint: ClassVar[str] = ""  # what to use instead of advantage_control shuffle

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg

    @classmethod
    def climb_fields(cls, preset: TrainConfig, group: int) -> dict | None:
        """What this method adds to the PPO milestone's climbing RL setting (``config.climb_overrides``), given the
        preset and its groups of ``group`` rollouts of one initial state; None: the method has no RL step to climb."""
        return None

    @property
    def label(self) -> str:
        """The method as messages name it."""
        return repr(self.cfg.method)

    # ---------------------------------------------------------------- which steps run
    @property
    def uses_rl(self) -> bool:
        return self.rl

    @property
    def uses_distillation(self) -> bool:
        return self.distills

    @property
    def group_advantages(self) -> bool:
        """Whether the RL step's advantage is GRPO's group-standardised episode score (App. A.5) rather than GAE."""
        return False

    @property
    def uses_controller(self) -> bool:
        """Whether the step-size controller sets s each iteration."""
        return False

    @property
    def needs_prompt_pool(self) -> bool:
        """Whether a task's training prompts are drawn (a task without a pool is refused)."""
        return self.distills

    @property
    def rl_rate(self) -> float:
        """The RL step's base rate (the value head's rate is a multiple of it)."""
        return self.cfg.step.baseline_lr

    # ---------------------------------------------------------------- checks
    def validate(self) -> None:
        """Refuse the options this method does not take (the generic checks are ``TrainConfig``'s)."""
        cfg = self.cfg
        if cfg.rl.rl_advantage == "group":
            raise ValueError(
                f"rl_advantage 'group' gives MOSAR's RL step GRPO's advantages; method {cfg.method!r} "
                f"{self.group_advantage_note}"
            )
        if cfg.ablation != "none":
            raise ValueError(f"ablation {cfg.ablation!r} applies to method 'mosar', not {cfg.method!r}")
        if cfg.distill.teacher == "ratchet":
            raise ValueError(_ratchet_refusal(cfg))
        if cfg.distill.teacher_selection == "auto":
            raise ValueError(f"teacher_selection 'auto' chooses MOSAR's teacher prompt; method {cfg.method!r} has none")
        if cfg.step.baseline_controller and not self.takes_baseline_controller:
            raise ValueError(
                f"baseline_controller scales PPO's / GRPO's step size; method {cfg.method!r} takes no RL step"
            )

    # ---------------------------------------------------------------- one iteration's pieces
    def plan_task(self, sched: PromptSchedule, k: int, task: str, iteration: int) -> tuple[list[EnvPlan], str | None]:
        """Alg. 1 line 1 for task ``k``: every env's prompt and role, and the task's teacher prompt (None: none)."""
        raise NotImplementedError

    def choose_teachers(
        self, sched: PromptSchedule, raw: Rollout, plans: list[EnvPlan], teachers: dict[int, str]
    ) -> dict[int, str]:
        """The teacher prompts of the distillation step once the rollouts are in (default: the plan's)."""
        return teachers

    def task_weight(self, gate: TaskGate, task: str, r_t: float, r_s: float, teacher_episodes: float) -> float:
        """w_k held during the update (Alg. 1 lines 5-7): 1 unless the method gates its tasks."""
        return 1.0

    def actor_advantages(self, adv: Tensor, is_student: Tensor) -> Tensor:
        """The actor's advantages as the RL loss takes them (default: unchanged)."""
        return adv

    def optimizers(
        self, rl_groups: list[dict], distill_params: list, adam
    ) -> tuple[torch.optim.AdamW | None, torch.optim.AdamW | None]:
        """``(psi_R, psi_D)``: the AdamW states of the steps that run (None where a step does not)."""
        opt_r = make_adamw(rl_groups, self.cfg.step.baseline_lr, adam) if self.uses_rl else None
        opt_d = (
            make_adamw([{"params": distill_params}], self.cfg.step.baseline_lr, adam)
            if self.uses_distillation
            else None
        )
        return opt_r, opt_d

    def rates(self, iteration: int, scale: float) -> tuple[float, float, float]:
        """``(eta_R, eta_D, c)`` of this iteration. Baselines: one rate, a cosine from ``baseline_lr`` over the run's
        own ``iterations`` (App. A.5: "a cosine learning rate starting from 5e-6" for the 20 iterations they train)."""
        cfg = self.cfg
        c = cosine_factor(iteration, cfg.iterations, cfg.step.cosine_floor)
        return cfg.step.baseline_lr * c, cfg.step.baseline_lr * c, c


class PPO(TrainingMethod):
    """PPO over the denoising chain (App. A.5): every env of a task under one prompt (a training prompt drawn per
    iteration, or the teacher prompt), GAE advantages from the value head."""

    name = "ppo"
    rl = True
    reports_rl_prompt = True
    takes_baseline_controller = True

    @property
    def uses_controller(self) -> bool:
        return self.cfg.step.baseline_controller  # a trust region on the measured drift (not in the paper)

    @property
    def needs_prompt_pool(self) -> bool:
        return self.cfg.rollout.rl_prompts in ("train", "mixed", "dealt")

    @property
    def mixes_prompts(self) -> bool:
        return self.cfg.rollout.rl_prompts in ("mixed", "dealt")

    def plan_task(self, sched, k, task, iteration):
        cfg = self.cfg
        n = cfg.rollout.envs_per_task
        if cfg.rollout.rl_prompts == "teacher":
            return [EnvPlan(k, sched.teacher_prompts[k], False, "rl")] * n, None
        pool = [p.text for p in sched.prompt_sets[task].train]
        if cfg.rollout.rl_prompts == "mixed":
            return [EnvPlan(k, p, False, "rl") for p in mixed_prompts(pool, n, cfg.group_size, sched.np_rng)], None
        if cfg.rollout.rl_prompts == "dealt":
            groups = -(-n // cfg.group_size) * cfg.rollout.rollout_waves
            deck = sched.iteration_deck(k, iteration, len(pool), groups)
            return [EnvPlan(k, p, False, "rl") for p in dealt_prompts(pool, deck, n, cfg.group_size)], None
        prompt = pool[int(sched.np_rng.integers(len(pool)))]
        return [EnvPlan(k, prompt, False, "rl")] * n, None

    @classmethod
    def climb_fields(cls, preset, group):
        return _climb_critic(group) | _CLIMB_BASELINE

    def rates(self, iteration, scale):
        if self.uses_controller:  # s baseline_lr: the controller in place of the cosine (as MOSAR's eta_R)
            return self.cfg.step.baseline_lr * scale, self.cfg.step.baseline_lr * scale, 1.0
        return super().rates(iteration, scale)


class GRPO(PPO):
    """PPO's step on GRPO's group advantages: k rollouts of one initial state, standardised (App. A.5)."""

    name = "grpo"
    group_advantage_note = "has them already"

    @classmethod
    def climb_fields(cls, preset, group):
        return _CLIMB_BASELINE | dict(grpo_group_size=group)  # no critic

    @property
    def group_advantages(self) -> bool:
        return True


class OPSDS(TrainingMethod):
    """OPSD-S (App. A.5): every env under the task's vague instruction, relabelled by the frozen base under the
    specific one."""

    name = "opsd-s"
    distills = True

    def plan_task(self, sched, k, task, iteration):
        teacher = sched.teacher_prompts[k]
        return [
            EnvPlan(k, sched.instructions[task]["vague"], True, "student")
        ] * self.cfg.rollout.envs_per_task, teacher


class OPSDM(OPSDS):
    """OPSD-M (App. A.5): one perturbation type per iteration, its two training prompts on half the envs each; the
    one with the higher rollout success teaches, the other learns."""

    name = "opsd-m"

    def validate(self) -> None:
        super().validate()
        if self.cfg.rollout.envs_per_task % 2:
            raise ValueError(
                f"opsd-m splits a task's envs in halves; envs_per_task {self.cfg.rollout.envs_per_task} must be even"
            )

    def plan_task(self, sched, k, task, iteration):
        ptype = PERTURBATION_TYPES[int(sched.np_rng.integers(len(PERTURBATION_TYPES)))]
        a, b = [p.text for p in sched.prompt_sets[task].train if p.type == ptype][:2]
        half = self.cfg.rollout.envs_per_task // 2
        return [EnvPlan(k, a, True, "opsd-a")] * half + [EnvPlan(k, b, True, "opsd-b")] * half, None

    def choose_teachers(self, sched, raw, plans, teachers):
        teachers = {}
        for k in range(len(self.cfg.tasks)):
            by = {}
            for cond in ("opsd-a", "opsd-b"):
                ids = [i for i, p in enumerate(plans) if p.task == k and p.condition == cond]
                hits, n = all_reduce_sum(torch.tensor([float(raw.success[ids].sum()), len(ids)])).tolist()
                by[cond] = (hits / n, plans[ids[0]].prompt, ids)
            if by["opsd-a"][0] == by["opsd-b"][0]:  # a tie: broken at random with the run's generator
                best = ("opsd-a", "opsd-b")[int(sched.np_rng.integers(2))]
            else:
                best = "opsd-a" if by["opsd-a"][0] > by["opsd-b"][0] else "opsd-b"
            teachers[k] = by[best][1]
            for i in by[best][2]:
                plans[i] = EnvPlan(k, plans[i].prompt, False, "opsd-teacher")
        return teachers


class MOSAR(TrainingMethod):
    """MOSAR (Alg. 1): per task a teacher prompt on ``teacher_envs_per_task`` envs and M student prompts on the rest,
    the RL step on all of them (alpha_S on the students' advantages), the distillation step on the students' with the
    gate's task weights, separate AdamW states, eta_R set by the controller and eta_D by a cosine. Its ablations
    (Table 7) are options of this method: ``shared-optimizer``, ``no-task-weights``, ``no-rl``."""

    name = "mosar"
    distills = True
    rl = True
    auto_teacher_frozen = False  # the current policy teaches (sg[pi_theta], Eq. 1)
    shuffle_hint = ", or rl_advantage group"

    @classmethod
    def climb_fields(cls, preset, group):  # eta_R = 6e-6 s; eta_D as in the preset
        scale = preset.distill.distill_lr_scale * preset.step.eta_0 / 6e-6
        return _climb_critic(group) | dict(eta_0=6e-6, distill_lr_scale=scale)

    @property
    def label(self) -> str:
        return repr(self.name) + ("" if self.cfg.ablation == "none" else f" ({self.cfg.ablation})")

    @property
    def uses_rl(self) -> bool:
        return self.cfg.ablation != "no-rl"

    @property
    def group_advantages(self) -> bool:
        return self.uses_rl and self.cfg.rl.rl_advantage == "group"

    @property
    def uses_controller(self) -> bool:
        return self.uses_rl and self.cfg.ablation != "shared-optimizer"  # App. A.3; not in App. C.1's ablation

    @property
    def rl_rate(self) -> float:
        return self.cfg.step.eta_0

    def validate(self) -> None:
        cfg = self.cfg
        if cfg.ablation == "shared-optimizer" and cfg.rl.rl_freeze:
            raise ValueError("the shared-optimizer ablation feeds one AdamW from both steps; it cannot take rl_freeze")
        if cfg.rl.rl_advantage == "group" and cfg.ablation == "no-rl":
            raise ValueError("rl_advantage 'group' shapes the RL step, which the no-rl ablation does not take")
        if cfg.distill.teacher == "ratchet" and cfg.distill.teacher_selection == "auto":
            raise ValueError(_ratchet_refusal(cfg))
        check_env_split(
            cfg.rollout.teacher_envs_per_task,
            cfg.rollout.student_env_split,
            cfg.rollout.envs_per_task,
            cfg.rollout.num_student_prompts,
        )
        if min(cfg.rollout.student_env_split) < 1 or cfg.rollout.teacher_envs_per_task < 1:
            raise ValueError("every prompt condition needs at least one env")
        if (
            self.group_advantages
            and cfg.rl.grpo_group_size >= 1
            and cfg.rollout.teacher_envs_per_task % cfg.rl.grpo_group_size
        ):
            raise ValueError(
                f"grpo groups of {cfg.rl.grpo_group_size} must divide teacher_envs_per_task {cfg.rollout.teacher_envs_per_task}:"
                " a group holds one prompt condition (the teacher's, or the students')"
            )
        if cfg.step.baseline_controller:
            raise ValueError(
                f"baseline_controller scales PPO's / GRPO's step size; method {cfg.method!r} has its controller already"
            )

    def plan_task(self, sched, k, task, iteration):
        cfg, sel = self.cfg, sched.selector
        if sel is not None and sel.exploring(iteration):
            # auto teacher, exploration: every env rolls out a candidate, all students, no teacher yet
            return [
                EnvPlan(k, p, True, "explore")
                for p in sel.exploration_prompts(task, iteration, cfg.rollout.envs_per_task)
            ], None
        pool = sel.students(task) if sel is not None else [p.text for p in sched.prompt_sets[task].train]
        students = [pool[i] for i in sched.np_rng.choice(len(pool), cfg.rollout.num_student_prompts, replace=False)]
        teacher = sel.teacher(task) if sel is not None else sched.teacher_prompts[k]
        plans = [EnvPlan(k, teacher, False, "teacher")] * cfg.rollout.teacher_envs_per_task
        for s, n in zip(students, cfg.rollout.student_env_split):
            plans += [EnvPlan(k, s, True, "student")] * n
        return plans, teacher

    def task_weight(self, gate, task, r_t, r_s, teacher_episodes):
        if teacher_episodes == 0:  # auto teacher still exploring: nothing to distil, the gate waits
            return 0.0
        w = gate.update(task, r_t, r_s)
        return 1.0 if self.cfg.ablation == "no-task-weights" else w

    def actor_advantages(self, adv, is_student):
        return scale_actor_advantages(adv, is_student, self.cfg.rl.alpha_s)

    def optimizers(self, rl_groups, distill_params, adam):
        opt_r = make_adamw(rl_groups, self.cfg.step.eta_0, adam) if self.uses_rl else None
        if self.cfg.ablation == "shared-optimizer":
            return opt_r, opt_r  # one AdamW state fed by both steps (App. C.1)
        return opt_r, make_adamw([{"params": distill_params}], self.cfg.step.eta_0, adam)

    def rates(self, iteration, scale):
        """eta_R = s eta_0 (controller), eta_D = 0.55 c_i eta_0 with c_i a cosine over ``cosine_iterations``
        scheduled iterations (App. A.3); the shared-optimizer ablation: eta_0 and 0.55 eta_0, no controller
        (App. C.1)."""
        cfg = self.cfg
        c = cosine_factor(iteration, cfg.step.cosine_iterations, cfg.step.cosine_floor)
        if cfg.ablation == "shared-optimizer":
            return cfg.step.eta_0, cfg.distill.distill_lr_scale * cfg.step.eta_0, c
        return scale * cfg.step.eta_0, cfg.distill.distill_lr_scale * c * cfg.step.eta_0, c


#: every method by ``TrainConfig.method``
METHODS: dict[str, type[TrainingMethod]] = {m.name: m for m in (MOSAR, PPO, GRPO, OPSDS, OPSDM)}


def method_of(cfg: TrainConfig) -> TrainingMethod:
    """The method object of a configuration."""
    return METHODS[cfg.method](cfg)
