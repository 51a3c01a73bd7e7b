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
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from mosar.diagnostics.prompt_geometry import margins, per_prompt_rates
from mosar.envs.scenes import TASKS
from mosar.eval.summary import read_episodes
from mosar.policy.checkpoint import load_policy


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
