"""Which prompt each env gets per iteration (Alg. 1 line 1): the method's plan of each task (mosar.method.methods),
with the roles dealt over the envs in a fresh order every iteration; the auto teacher's selector and the run's
prompt generator, whose states the checkpoint carries."""

from __future__ import annotations

import numpy as np
import torch

from mosar.eval.protocols import load_prompt_file
from mosar.method.batch import EnvPlan, Rollout
from mosar.method.dist import all_reduce_sum
from mosar.method.methods import deal
from mosar.method.teacher_select import TeacherSelector


def owned_envs(total: int, envs_per_task: int, unit: int, rank: int, world: int) -> list[int]:
    """Env ids of ``rank``: blocks of ``unit`` envs (a GRPO group stays on one rank) dealt round-robin over the
    ranks, so every rank holds every task."""
    if world == 1:
        return list(range(total))
    if (envs_per_task // unit) % world:
        raise ValueError(
            f"envs_per_task {envs_per_task} does not split over {world} ranks "
            f"(in blocks of {unit}); use a multiple of {unit * world}"
        )
    return [i for i in range(total) if (i // unit) % world == rank]


def prompt_tallies(raw: Rollout, plans: list[EnvPlan], task: int, prompts: list[str]) -> torch.Tensor:
    """``(len(prompts), 2)``: per prompt, the successes and episodes of task ``task``'s envs that rolled it out this
    iteration, summed over every rank (an env under another prompt is not counted)."""
    at = {text: i for i, text in enumerate(prompts)}
    counts = torch.zeros(len(prompts), 2)
    for i, p in enumerate(plans):
        if p.task == task and p.prompt in at:
            counts[at[p.prompt]] += torch.tensor([float(raw.success[i]), 1.0])
    return all_reduce_sum(counts)


class PromptSchedule:
    """The prompt plan of every iteration: per task its training prompt pool, its instructions, its teacher prompt
    p_T (the specific instruction), the auto teacher's ``selector`` (``teacher_selection`` auto) and the run's
    prompt generator ``np_rng``."""

    def __init__(self, cfg, suite) -> None:
        self.cfg, self.method = cfg, cfg.training_method
        self.prompt_sets = {t: suite.task(t).prompts for t in cfg.tasks}
        self.instructions = {t: suite.task(t).instructions for t in cfg.tasks}
        self.teacher_prompts = [self.instructions[t]["specific"] for t in cfg.tasks]  # p_T of each task
        self.selector = self._make_selector() if cfg.distill.teacher_selection == "auto" else None
        self.np_rng = np.random.default_rng([cfg.seed, 17])
        self._decks: dict[int, tuple[int, list[int]]] = {}  # rl_prompts dealt: per task (iteration, cards left)

    def iteration_deck(self, k: int, iteration: int, prompts: int, cards: int) -> list[int]:
        """``rl_prompts dealt``: task ``k``'s deal for ``iteration``, ``cards`` pool indices from fresh permutations
        of its ``prompts`` (so every prompt holds floor or ceil of cards / prompts), drawn at the iteration's first
        wave; each wave takes its groups' cards off it. Drawn from ``np_rng`` at a fixed point of the iteration, so
        a resumed run deals as the uninterrupted one."""
        if self._decks.get(k, (None, []))[0] != iteration:
            self._decks[k] = (iteration, deal(self.np_rng, prompts, cards))
        return self._decks[k][1]

    def _make_selector(self) -> TeacherSelector:
        """``teacher_selection auto``: candidates per task (training prompts; + Table A4's three; or a file)."""
        cfg = self.cfg
        if cfg.distill.teacher_candidates in ("training", "training+table-a4"):
            cands = {t: [p.text for p in self.prompt_sets[t].train] for t in cfg.tasks}
            if cfg.distill.teacher_candidates == "training+table-a4":
                for t in cfg.tasks:
                    cands[t] += [self.instructions[t][k] for k in ("vague", "default", "specific")]
        else:
            data = load_prompt_file(cfg.distill.teacher_candidates)
            cands = {t: [text for text, _ in data[t]] for t in cfg.tasks}
        return TeacherSelector(
            {t: list(dict.fromkeys(c)) for t, c in cands.items()},
            cfg.distill.teacher_explore_iterations,
            cfg.gate.tau_hi,
            cfg.gate.alpha_ema,
        )

    def plan(self, iteration: int) -> tuple[list[EnvPlan], dict[int, str]]:
        """Per env its prompt and role for this iteration; per task its teacher prompt (where it has one)."""
        plans: list[EnvPlan] = []
        teachers: dict[int, str] = {}
        for k, task in enumerate(self.cfg.tasks):
            task_plans, teacher = self.method.plan_task(self, k, task, iteration)
            plans += task_plans
            if teacher is not None:
                teachers[k] = teacher
        return self.shuffle_roles(plans, iteration), teachers

    def shuffle_roles(self, plans: list[EnvPlan], iteration: int) -> list[EnvPlan]:
        """Deal each task's roles (teacher / student prompts, OPSD-M halves) over its envs in a fresh
        order every iteration, so no condition keeps a fixed set of layouts. The order is a function
        of (seed, iteration, task) only: every method sees the same one. With group advantages the roles move
        in blocks of a group (the rollouts of one initial state), so a group holds one condition: MOSAR's
        teacher prompt, or its students'."""
        cfg, n = self.cfg, self.cfg.rollout.envs_per_task
        block = cfg.group_size if cfg.group_advantages or self.method.mixes_prompts else 1
        out = list(plans)
        for k in range(len(cfg.tasks)):
            perm = np.random.default_rng([cfg.seed, 29, iteration, k]).permutation(n // block)
            for j in range(n):
                out[k * n + j] = plans[k * n + perm[j // block] * block + j % block]
        return out

    def choose_teachers(self, raw: Rollout, plans: list[EnvPlan], teachers: dict[int, str]) -> dict[int, str]:
        """The distillation step's teacher prompts once the rollouts are in (OPSD-M picks them from its pair)."""
        return self.method.choose_teachers(self, raw, plans, teachers)

    def observe_teachers(self, raw: Rollout, plans: list[EnvPlan], iteration: int) -> None:
        """``teacher_selection auto``: this iteration's success of every candidate rolled out (over every
        rank's envs) to the selector, which may choose the next iteration's teacher."""
        sel = self.selector
        for k, task in enumerate(self.cfg.tasks):
            cands = sel.tasks[task].candidates
            counts = prompt_tallies(raw, plans, k, cands)
            sel.observe(task, iteration, {c: (float(h), int(n)) for c, (h, n) in zip(cands, counts.tolist()) if n})

    def prompt_success(self, raw: Rollout, plans: list[EnvPlan]) -> dict[str, dict[str, list[int]]]:
        """Per task and training prompt rolled out, ``[successes, episodes]`` of this iteration over every rank
        (``rl_prompts mixed``'s log)."""
        out: dict[str, dict[str, list[int]]] = {}
        for k, task in enumerate(self.cfg.tasks):
            pool = [p.text for p in self.prompt_sets[task].train]
            for text, (hits, n) in zip(pool, prompt_tallies(raw, plans, k, pool).tolist()):
                if n:
                    out.setdefault(task, {})[text] = [int(hits), int(n)]
        return out

    def state_dict(self) -> dict:
        return {
            "np_rng": self.np_rng.bit_generator.state,
            "selector": self.selector.state_dict() if self.selector is not None else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.np_rng.bit_generator.state = state["np_rng"]
        if self.selector is not None and state.get("selector"):
            self.selector.load_state_dict(state["selector"])
