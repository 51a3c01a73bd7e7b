"""Does the text encoder already tell the paper's paraphrases apart? For every trained / unseen prompt of a
training task: the cosine similarity of its sentence embedding to the nearest pretraining instruction of its
own task and to the nearest one of the other tasks of the same scene (the mirror task: the wrong object or
the wrong goal), their margin, and how the margin relates to the base's per-prompt language failures and
success in an evaluation (Spearman's rho, p-value).

A margin > 0 means the nearest pretraining instruction belongs to the right task: a policy that had learned
"nearest instruction" would ground that prompt. Sentence embedding = the mean over tokens of the policy's
own text-encoder features (LoRA included, as the policy encodes the prompt), L2-normalised. The packaged
base never trained its LoRA (its B matrices are zero), so for it this is MiniLM as shipped. The policy's
prefix transformer reads every token, not the mean, so this is a proxy for what the policy can tell apart.

    python benchmarks/prompt_geometry.py --checkpoint src/mosar/data/base --eval results/study/eval/base
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from mosar.data import task_prompts
from mosar.data.pretrain_instructions import pretrain_instructions
from mosar.envs.outcomes import LANGUAGE_FAILURES
from mosar.envs.scenes import TASKS
from mosar.eval.stats import per_prompt_rates as success_rates
from mosar.eval.summary import read_episodes
from mosar.policy.checkpoint import load_policy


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="src/mosar/data/base")
    ap.add_argument(
        "--eval", default="results/study/eval/base", help="evaluation directory (or episodes.csv) of that policy"
    )
    ap.add_argument("--tasks", nargs="+", default=None, help="training tasks (default: those in the evaluation)")
    a = ap.parse_args()
    path = Path(a.eval) if a.eval.endswith(".csv") else Path(a.eval) / "episodes.csv"
    rows = [r for r in read_episodes(path) if r["protocol"] in ("trained", "unseen")]
    tasks = a.tasks or sorted({r["task"] for r in rows}, key=list(TASKS).index)
    rates = per_prompt_rates(rows)
    policy = load_policy(a.checkpoint)
    if not hasattr(policy, "text"):
        raise SystemExit(f"{a.checkpoint!r} is not a built-in VLA checkpoint (no MiniLM text encoder to measure)")
    ms = margins(policy.text, tasks)
    print(f"# prompt geometry: the policy's text encoder, {a.checkpoint}; rates from {path}")
    print(
        "| task | protocol | prompts | own cos | rival cos | margin > 0 | language failures | success | rho(margin, language) | rho(margin, success) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    groups = [(t, p) for t in tasks for p in ("trained", "unseen")] + [("all", "trained"), ("all", "unseen")]
    for task, protocol in groups:
        sel = [
            m
            for m in ms
            if m.protocol == protocol and task in ("all", m.task) and (m.task, protocol, m.prompt) in rates
        ]
        if not sel:
            continue
        mg = np.array([m.margin for m in sel])
        lang = np.array([rates[(m.task, protocol, m.prompt)][0] for m in sel])
        succ = np.array([rates[(m.task, protocol, m.prompt)][1] for m in sel])
        rho = lambda y: "n/a" if np.ptp(y) == 0 else "{:+.2f} (p {:.2f})".format(*spearmanr(mg, y))  # noqa: E731
        print(
            f"| {task} | {protocol} | {len(sel)} | {np.mean([m.own for m in sel]):.3f} | {np.mean([m.rival for m in sel]):.3f} | "
            f"{(mg > 0).mean():.0%} | {lang.mean():.1%} | {succ.mean():.1%} | {rho(lang)} | {rho(succ)} |"
        )


if __name__ == "__main__":
    main()
