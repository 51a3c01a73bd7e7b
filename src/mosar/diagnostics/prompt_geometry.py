"""Does the text encoder already tell the paper's paraphrases apart? Each prompt's nearest-instruction cosine
to its own task's pretraining instructions and to those of the scene's other tasks (the mirror task), their
margin, and the per-prompt language-failure and success shares of an evaluation. Sentence embedding = the
mean over tokens of the policy's own text-encoder features, L2-normalised. Driven by
``benchmarks/prompt_geometry.py``."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

from mosar.data import task_prompts
from mosar.envs.pretrain_instructions import pretrain_instructions
from mosar.envs.outcomes import LANGUAGE_FAILURES
from mosar.envs.scenes import TASKS
from mosar.eval.stats import per_prompt_rates as success_rates


@dataclass(frozen=True)
class PromptMargin:
    task: str
    protocol: str
    prompt: str
    own: float  # max cosine to the task's own pretraining instructions
    rival: float  # max cosine to the instructions of the scene's other tasks
    margin: float  # own - rival


def embed(text_encoder, prompts: list[str]) -> np.ndarray:
    """Mean-pooled, L2-normalised token features of each prompt, through the encoder's no-grad per-prompt cache
    (each prompt encoded alone, once)."""
    with torch.no_grad():
        feats, mask = text_encoder(prompts)
    m = mask.float().unsqueeze(-1)
    v = (feats * m).sum(1) / m.sum(1)
    return (v / v.norm(dim=-1, keepdim=True)).numpy()


def rivals(task: str) -> list[str]:
    """The other tasks of the task's scene (their objects and goals are the ones a language failure picks)."""
    return [t for t, spec in TASKS.items() if spec.scene == TASKS[task].scene and t != task]


def prompt_margins(text_encoder, task: str, protocol: str, prompts: list[str]) -> list[PromptMargin]:
    """Each prompt's nearest-instruction cosine to its own task's pretraining pool and to its scene's other tasks'."""
    rival_pool = [i for r in rivals(task) for i in pretrain_instructions(r)]
    if not rival_pool:
        raise ValueError(f"task {task!r} shares its scene with no other task; nothing to confuse it with")
    own_e, rival_e = embed(text_encoder, list(pretrain_instructions(task))), embed(text_encoder, rival_pool)
    e = embed(text_encoder, prompts)
    own, rival = (e @ own_e.T).max(1), (e @ rival_e.T).max(1)
    return [PromptMargin(task, protocol, p, float(o), float(r), float(o - r)) for p, o, r in zip(prompts, own, rival)]


def margins(text_encoder, tasks: list[str]) -> list[PromptMargin]:
    """The margins of every trained and unseen paper prompt of ``tasks``."""
    out = []
    for task in tasks:
        tp = task_prompts(task)
        out += prompt_margins(text_encoder, task, "trained", [p.text for p in tp.train])
        out += prompt_margins(text_encoder, task, "unseen", [p.text for p in tp.unseen])
    return out


def per_prompt_rates(rows: list[dict]) -> dict[tuple[str, str, str], tuple[float, float, int]]:
    """(task, protocol, prompt) -> (language-failure share, success share, episodes)."""
    key = ("task", "protocol", "prompt")
    success = success_rates(rows, key)
    language = success_rates([{**r, "success": int(r["outcome"] in LANGUAGE_FAILURES)} for r in rows], key)
    n = Counter(tuple(r[k] for k in key) for r in rows)
    return {k: (language[k], success[k], n[k]) for k in success}
