"""Packaged data: the paper's prompt sets (Tables A2-A11) and its reported results.

Copied from the project's shared data so that nothing outside the installed package is read at run time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

PERTURBATION_TYPES = ("S-PROP", "S-LANG", "S-MO", "S-AFF", "S-INT")
INSTRUCTION_LEVELS = ("vague", "default", "specific")


@dataclass(frozen=True)
class Prompt:
    text: str
    type: str  # a perturbation type (S-PROP ...), an instruction level, or "teacher"


@dataclass(frozen=True)
class TaskPrompts:
    """The prompt pool of one training task (App. A.7)."""

    task: str
    teacher: str  # the task's specific instruction (App. A.2)
    opsd_s_student: str  # the fixed OPSD-S student (its vague instruction)
    train: tuple[Prompt, ...]  # 10 training prompts, 2 per perturbation type
    unseen: tuple[Prompt, ...]  # 25 held-out prompts, 5 per type
    instructions: dict[str, str]  # vague / default / specific


def _read(name: str) -> dict:
    return json.loads(resources.files("mosar.data").joinpath(name).read_text(encoding="utf-8"))


@lru_cache(maxsize=1)
def prompt_sets() -> dict:
    return _read("mosar_prompt_sets.json")


@lru_cache(maxsize=1)
def paper_results() -> dict:
    return _read("mosar_paper_results.json")


def task_prompts(task: str) -> TaskPrompts:
    """The RoboLab prompt pool of a training task; an unknown task raises with the known ones."""
    tasks = prompt_sets()["robolab"]["training_tasks"]
    if task not in tasks:
        raise ValueError(f"no prompt set for task {task!r}; training tasks with prompt sets: {', '.join(tasks)}")
    t = tasks[task]
    return TaskPrompts(
        task=task,
        teacher=t["teacher"],
        opsd_s_student=t["opsd_s_student"],
        train=tuple(Prompt(p["text"], p["type"]) for p in t["train"]),
        unseen=tuple(Prompt(p["text"], p["type"]) for p in t["unseen"]),
        instructions=dict(t["instructions"]),
    )


def all_paper_prompts() -> set[str]:
    """Every training and unseen prompt of the paper's RoboLab tasks (normalised), for leak checks."""
    out = set()
    for task in prompt_sets()["robolab"]["training_tasks"]:
        tp = task_prompts(task)
        out |= {normalise(p.text) for p in tp.train + tp.unseen}
    return out


def normalise(text: str) -> str:
    return " ".join(text.lower().replace(".", " ").replace(",", " ").replace(";", " ").split())
