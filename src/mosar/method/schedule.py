"""Which prompt each env gets per iteration, per method (Alg. 1 line 1): MOSAR's teacher and student
prompts (fixed, or chosen from the rollouts by ``TeacherSelector``), PPO / GRPO's prompt, OPSD-S's vague
instruction and OPSD-M's pair, with the roles dealt over the envs in a fresh order every iteration.
A mixin of ``Trainer``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mosar.data import PERTURBATION_TYPES
from mosar.eval.protocols import load_prompt_file
from mosar.method.batch import Rollout
from mosar.method.dist import all_reduce_sum
from mosar.method.teacher_select import TeacherSelector


@dataclass
class EnvPlan:
    """What one env does this iteration."""

    task: int  # index into cfg.tasks
    prompt: str
    is_student: bool  # its samples are distilled (and alpha_S-scaled in the actor term)
    condition: str  # teacher | student | ppo | opsd-a | opsd-b ...


class Schedule:
    """plan / _shuffle_roles / opsd_m_teachers, the auto teacher's selector and which envs each rank owns,
    of ``Trainer``."""

    def _owned_envs(self, total: int) -> list[int]:
        """Env ids of this rank: blocks of ``unit`` envs (a GRPO group stays on one rank) dealt
        round-robin over the ranks, so every rank holds every task."""
        cfg = self.cfg
        if self.world == 1:
            return list(range(total))
        unit = self.group_size
        if (cfg.envs_per_task // unit) % self.world:
            raise ValueError(
                f"envs_per_task {cfg.envs_per_task} does not split over {self.world} ranks "
                f"(in blocks of {unit}); use a multiple of {unit * self.world}"
            )
        return [i for i in range(total) if (i // unit) % self.world == self.rank]

    def _make_selector(self) -> TeacherSelector:
        """``teacher_selection auto``: candidates per task (training prompts; + Table A4's three; or a file)."""
        cfg = self.cfg
        if cfg.teacher_candidates in ("training", "training+table-a4"):
            cands = {t: [p.text for p in self.prompt_sets[t].train] for t in cfg.tasks}
            if cfg.teacher_candidates == "training+table-a4":
                for t in cfg.tasks:
                    cands[t] += [self.suite.task(t).instructions[k] for k in ("vague", "default", "specific")]
        else:
            data = load_prompt_file(cfg.teacher_candidates)
            cands = {t: [text for text, _ in data[t]] for t in cfg.tasks}
        return TeacherSelector(
            {t: list(dict.fromkeys(c)) for t, c in cands.items()},
            cfg.teacher_explore_iterations,
            cfg.gate.tau_hi,
            cfg.gate.alpha_ema,
        )

    def plan(self) -> tuple[list[EnvPlan], dict[int, str]]:
        """Per env its prompt and role for this iteration; per task its teacher prompt."""
        cfg, rng = self.cfg, self.np_rng
        plans: list[EnvPlan] = []
        teachers: dict[int, str] = {}
        for k, task in enumerate(cfg.tasks):
            spec = self.suite.task(task)
            if cfg.method == "mosar" and self.selector is not None and self.selector.exploring(self.iteration):
                # auto teacher, exploration: every env rolls out a candidate, all students, no teacher yet
                plans += [
                    EnvPlan(k, p, True, "explore")
                    for p in self.selector.exploration_prompts(task, self.iteration, cfg.envs_per_task)
                ]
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
        of (seed, iteration, task) only: every method sees the same one. With group advantages the roles move
        in blocks of a group (the rollouts of one initial state), so a group holds one condition: MOSAR's
        teacher prompt, or its students'."""
        cfg, n = self.cfg, self.cfg.envs_per_task
        block = self.group_size if cfg.group_advantages else 1
        out = list(plans)
        for k in range(len(cfg.tasks)):
            perm = np.random.default_rng([cfg.seed, 29, self.iteration, k]).permutation(n // block)
            for j in range(n):
                out[k * n + j] = plans[k * n + perm[j // block] * block + j % block]
        return out

    def opsd_m_teachers(self, raw: Rollout, plans: list[EnvPlan]) -> dict[int, str]:
        """OPSD-M: the prompt of the pair with the higher rollout success teaches, the other learns."""
        teachers = {}
        for k in range(len(self.cfg.tasks)):
            by = {}
            for cond in ("opsd-a", "opsd-b"):
                ids = [i for i, p in enumerate(plans) if p.task == k and p.condition == cond]
                hits, n = all_reduce_sum(torch.tensor([float(raw.success[ids].sum()), len(ids)])).tolist()
                by[cond] = (hits / n, plans[ids[0]].prompt, ids)
            if by["opsd-a"][0] == by["opsd-b"][0]:  # a tie: broken at random with the run's generator
                best = ("opsd-a", "opsd-b")[int(self.np_rng.integers(2))]
            else:
                best = "opsd-a" if by["opsd-a"][0] > by["opsd-b"][0] else "opsd-b"
            teachers[k] = by[best][1]
            for i in by[best][2]:
                plans[i] = EnvPlan(k, plans[i].prompt, False, "opsd-teacher")
        return teachers

    def observe_teachers(self, raw: Rollout, plans: list[EnvPlan]) -> None:
        """``teacher_selection auto``: this iteration's success of every candidate rolled out (over every
        rank's envs) to the selector, which may choose the next iteration's teacher."""
        sel = self.selector
        for k, task in enumerate(self.cfg.tasks):
            cands = sel.tasks[task].candidates
            counts = torch.zeros(len(cands), 2)
            for i, p in enumerate(plans):
                if p.task == k and p.prompt in cands:
                    counts[cands.index(p.prompt)] += torch.tensor([float(raw.success[i]), 1.0])
            counts = all_reduce_sum(counts)
            sel.observe(task, self.iteration, {c: (float(h), int(n)) for c, (h, n) in zip(cands, counts.tolist()) if n})
