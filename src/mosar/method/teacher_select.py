"""``--teacher-selection auto``: each task's teacher prompt chosen from what the rollouts measure, not
written by hand.

Rule (per task, over its candidate prompts), on the episodes MOSAR draws anyway (no extra episodes):

1. *Exploration* (the first ``explore_iterations`` iterations): every env of the task rolls out a
   candidate, dealt round-robin so each gets the same share; all are students, there is no teacher yet,
   so the task distils nothing (its gate weight is 0) while the RL step runs as usual.
2. *Choice*: the teacher is the candidate with the highest **lower confidence bound** on its success,
   the Wilson score interval's lower end at ``z`` (Wilson 1927) — the recommendation rule of LCB
   best-arm identification (Audibert, Bubeck & Munos 2010): a prompt that looks good on few episodes
   does not beat one that is good on many.
3. *Re-choice*: afterwards the students are drawn from the other candidates; each candidate keeps an
   exponentially smoothed success (the gate's ``alpha_ema``) updated whenever it is rolled out. When a
   student's smoothed success exceeds the teacher's by more than ``tau_hi`` at two consecutive
   iterations, it becomes the teacher (a student that overtakes teaches).

Every choice is kept in ``history`` (iteration, task, prompt, estimate, interval) and the selector's
state travels with the checkpoint, so a resumed run chooses what the uninterrupted one chose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


def wilson_interval(successes: float, n: float, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion: ``(c - h, c + h)`` with
    ``c = (p + z^2 / 2n) / (1 + z^2 / n)`` and ``h = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n)``;
    ``(0, 1)`` for no trials."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class CandidateStats:
    successes: float = 0.0
    trials: float = 0.0
    smoothed: float = float("nan")  # EMA of the per-iteration success rate, updated when rolled out


@dataclass
class TaskSelection:
    candidates: list[str]
    stats: dict[str, CandidateStats] = field(default_factory=dict)
    teacher: str | None = None
    streak: dict[str, int] = field(default_factory=dict)  # consecutive iterations a student led by > tau_hi

    def __post_init__(self) -> None:
        for c in self.candidates:
            self.stats.setdefault(c, CandidateStats())
            self.streak.setdefault(c, 0)


class TeacherSelector:
    """Per-task teacher choice over candidate prompts (see the module docstring)."""

    def __init__(
        self,
        candidates: dict[str, list[str]],
        explore_iterations: int,
        tau_hi: float,
        alpha_ema: float,
        z: float = 1.96,
    ) -> None:
        for task, cands in candidates.items():
            if len(cands) < 2 or len(set(cands)) != len(cands):
                raise ValueError(
                    f"teacher selection for {task!r} needs at least two distinct candidate prompts, got {cands!r}"
                )
        if explore_iterations < 1:
            raise ValueError(f"explore_iterations must be >= 1, got {explore_iterations}")
        self.tasks = {t: TaskSelection(list(c)) for t, c in candidates.items()}
        self.explore_iterations, self.tau_hi, self.alpha_ema, self.z = explore_iterations, tau_hi, alpha_ema, z
        self.history: list[dict] = []

    def exploring(self, iteration: int) -> bool:
        return iteration < self.explore_iterations

    def teacher(self, task: str) -> str | None:
        return self.tasks[task].teacher

    def exploration_prompts(self, task: str, iteration: int, n_envs: int) -> list[str]:
        """The prompt of each of the task's ``n_envs`` envs in an exploration iteration: the candidates
        round-robin, continuing where the last iteration stopped (equal shares over the phase)."""
        cands = self.tasks[task].candidates
        start = iteration * n_envs
        return [cands[(start + j) % len(cands)] for j in range(n_envs)]

    def students(self, task: str) -> list[str]:
        """The candidates a student prompt is drawn from once a teacher is chosen."""
        sel = self.tasks[task]
        return [c for c in sel.candidates if c != sel.teacher]

    def interval(self, task: str, prompt: str) -> tuple[float, float]:
        s = self.tasks[task].stats[prompt]
        return wilson_interval(s.successes, s.trials, self.z)

    def observe(self, task: str, iteration: int, outcomes: dict[str, tuple[float, int]]) -> str | None:
        """Record one iteration's rollouts of the task (prompt -> (successes, episodes)) and choose or
        re-choose its teacher; returns the new teacher when it changed, else None."""
        sel = self.tasks[task]
        for prompt, (hits, n) in outcomes.items():
            if prompt not in sel.stats or n <= 0:
                continue
            s = sel.stats[prompt]
            s.successes += hits
            s.trials += n
            rate = hits / n
            s.smoothed = rate if math.isnan(s.smoothed) else self.alpha_ema * s.smoothed + (1 - self.alpha_ema) * rate
        if self.exploring(iteration + 1):
            return None
        if sel.teacher is None:  # the exploration phase is over: the best lower confidence bound teaches
            best = max(
                sel.candidates, key=lambda c: (self.interval(task, c)[0], sel.stats[c].trials, -sel.candidates.index(c))
            )
            return self._choose(task, iteration, best, "lcb")
        t = sel.stats[sel.teacher].smoothed
        leader = None
        for c in self.students(task):
            s = sel.stats[c].smoothed
            lead = (not math.isnan(s)) and (not math.isnan(t)) and s - t > self.tau_hi
            sel.streak[c] = sel.streak[c] + 1 if lead else 0
            if sel.streak[c] >= 2 and (leader is None or s > sel.stats[leader].smoothed):
                leader = c
        return self._choose(task, iteration, leader, "overtook") if leader is not None else None

    def _choose(self, task: str, iteration: int, prompt: str, why: str) -> str:
        sel = self.tasks[task]
        sel.teacher = prompt
        sel.streak = dict.fromkeys(sel.candidates, 0)
        lo, hi = self.interval(task, prompt)
        s = sel.stats[prompt]
        self.history.append(
            {
                "iteration": iteration,
                "task": task,
                "prompt": prompt,
                "why": why,
                "success": s.successes / s.trials if s.trials else float("nan"),
                "lcb": lo,
                "ucb": hi,
                "episodes": s.trials,
            }
        )
        return prompt

    def log(self) -> dict[str, dict]:
        """Per task: the current teacher, its success estimate and interval (metrics.jsonl key ``teacher``)."""
        out = {}
        for task, sel in self.tasks.items():
            if sel.teacher is None:
                out[task] = {"prompt": None}
                continue
            s = sel.stats[sel.teacher]
            lo, hi = self.interval(task, sel.teacher)
            out[task] = {
                "prompt": sel.teacher,
                "success": s.successes / s.trials if s.trials else None,
                "lcb": lo,
                "ucb": hi,
                "smoothed": s.smoothed,
                "episodes": s.trials,
            }
        return out

    def state_dict(self) -> dict:
        return {
            "tasks": {
                t: {
                    "candidates": sel.candidates,
                    "teacher": sel.teacher,
                    "streak": dict(sel.streak),
                    "stats": {c: [s.successes, s.trials, s.smoothed] for c, s in sel.stats.items()},
                }
                for t, sel in self.tasks.items()
            },
            "history": list(self.history),
        }

    def load_state_dict(self, state: dict) -> None:
        for t, d in state["tasks"].items():
            sel = TaskSelection(list(d["candidates"]))
            sel.teacher, sel.streak = d["teacher"], dict(d["streak"])
            sel.stats = {c: CandidateStats(*v) for c, v in d["stats"].items()}
            self.tasks[t] = sel
        self.history = list(state["history"])
