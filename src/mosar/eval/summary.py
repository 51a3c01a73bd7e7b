"""Summaries and Markdown tables of evaluation episodes, in the shape of the paper's Tables 1-4,
6 and A12."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

from mosar.data import INSTRUCTION_LEVELS, PERTURBATION_TYPES
from mosar.envs.outcomes import LANGUAGE_FAILURES, OUTCOMES
from mosar.envs.scenes import GOAL_SWAP
from mosar.eval.stats import coefficient_of_variation, per_prompt_rates

COLUMNS = [
    "task",
    "protocol",
    "prompt",
    "prompt_type",
    "seed",
    "layout",
    "distractors",
    "success",
    "steps",
    "other_scorer",
    "other_success",
    "outcome",
]


def write_episodes(path: Path, rows: list[dict]) -> None:
    import os

    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


#: the columns every consumer of an episodes.csv reads
REQUIRED_COLUMNS = ("task", "protocol", "success", "steps")


def read_episodes(path: str | Path) -> list[dict]:
    """The rows of an ``episodes.csv`` (success and steps as ints)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no episodes.csv at {str(path)!r}; run mosar eval first")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(
                    f"{str(path)!r} lacks the column(s) {', '.join(missing)}: not an episodes.csv of mosar eval"
                )
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"{str(path)!r} is not a readable episodes.csv ({type(e).__name__}: {str(e)[:120]})") from None
    for i, r in enumerate(rows):
        try:
            r["success"] = int(r["success"])
            r["steps"] = int(r["steps"])
        except (TypeError, ValueError):  # a torn last line (a killed write) or a hand edit
            raise ValueError(
                f"{str(path)!r}, row {i + 2}: success / steps must be integers, got "
                f"{str(r.get('success'))[:20]!r} / {str(r.get('steps'))[:20]!r} (a torn or edited file?)"
            ) from None
        r.setdefault("outcome", "")
    return rows


def outcome_shares(rows: list[dict]) -> dict[str, float]:
    """Share of episodes per outcome (episodes written before outcomes existed count as unknown)."""
    n = len(rows)
    out = {o: sum(1 for r in rows if r.get("outcome") == o) / n for o in OUTCOMES} if n else {}
    if n and sum(out.values()) < 1 - 1e-9:
        out["unknown"] = 1 - sum(out.values())
    return out


def language_share_of_failures(rows: list[dict]) -> float:
    """Of the failed episodes, the share that failed on language (wrong object or wrong goal)."""
    failed = [r for r in rows if not r["success"]]
    return sum(1 for r in failed if r.get("outcome") in LANGUAGE_FAILURES) / len(failed) if failed else float("nan")


def _rate(rows: list[dict]) -> float:
    return float(np.mean([r["success"] for r in rows])) if rows else float("nan")


def summarise(rows: list[dict]) -> dict:
    """Per protocol and task: episodes, success, per-prompt mean and CV (Eq. A5), per type."""
    out: dict = {}
    by_protocol: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_protocol[r["protocol"]].append(r)
    for proto, prows in by_protocol.items():
        tasks: dict = {}
        for task in dict.fromkeys(r["task"] for r in prows):
            trows = [r for r in prows if r["task"] == task]
            rates = per_prompt_rates(trows)
            types = {
                t: _rate([r for r in trows if r["prompt_type"] == t])
                for t in dict.fromkeys(r["prompt_type"] for r in trows)
            }
            entry = {
                "episodes": len(trows),
                "success": _rate(trows),
                "prompts": len(rates),
                "prompt_mean": float(np.mean(list(rates.values()))),
                "prompt_cv": coefficient_of_variation(list(rates.values())),
                "by_type": types,
            }
            if any(r.get("other_scorer") for r in trows):
                entry["both_scorers"] = int(
                    sum(1 for r in trows if r["success"] and str(r.get("other_success")) == "1")
                )
            tasks[task] = entry
        rates = per_prompt_rates(prows)
        types = {
            t: _rate([r for r in prows if r["prompt_type"] == t])
            for t in dict.fromkeys(r["prompt_type"] for r in prows)
        }
        out[proto] = {
            "tasks": tasks,
            "episodes": len(prows),
            "success": _rate(prows),
            "task_average": float(np.mean([v["success"] for v in tasks.values()])),
            "prompt_mean": float(np.mean(list(rates.values()))),
            "prompt_cv": coefficient_of_variation(list(rates.values())),
            "by_type": types,
            "outcomes": outcome_shares(prows),
            "language_share_of_failures": language_share_of_failures(prows),
            "outcomes_by_type": {t: outcome_shares([r for r in prows if r["prompt_type"] == t]) for t in types},
        }
    return out


def outcome_markdown(summary: dict) -> list[str]:
    """Outcome table: per protocol and prompt type, the share of episodes per outcome."""
    cols = list(OUTCOMES)
    lines = [
        "",
        "## Why episodes fail (outcome per episode, from privileged state)",
        "",
        "| Protocol | Prompts | " + " | ".join(c.replace("_", " ") for c in cols) + " | language share of failures |",
        "|---|---|" + "---|" * (len(cols) + 1),
    ]
    for proto, v in summary.items():
        if "outcomes" not in v:
            continue
        lines.append(
            f"| {proto} | all | "
            + " | ".join(_pct(v["outcomes"].get(c, 0.0)) for c in cols)
            + f" | {_pct(v['language_share_of_failures'])} |"
        )
        for t, sh in v.get("outcomes_by_type", {}).items():
            lines.append(f"| | {t} | " + " | ".join(_pct(sh.get(c, 0.0)) for c in cols) + " | |")
    lines += [
        "",
        "Language failures: wrong object, wrong goal. Motor failures: never grasped, dropped, timed out holding.",
    ]
    return lines


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.1f}"


def markdown(summary: dict, title: str) -> str:
    lines = [f"# {title}", ""]
    if "trained" in summary or "unseen" in summary:
        lines += ["## Trained and unseen prompts (Table 1 shape)", "", "| Task | Train | Unseen |", "|---|---|---|"]
        tasks = list(
            dict.fromkeys(
                list(summary.get("trained", {}).get("tasks", {})) + list(summary.get("unseen", {}).get("tasks", {}))
            )
        )
        for t in tasks:
            tr = summary.get("trained", {}).get("tasks", {}).get(t, {}).get("success", float("nan"))
            un = summary.get("unseen", {}).get("tasks", {}).get(t, {}).get("success", float("nan"))
            lines.append(f"| {t} | {_pct(tr)} | {_pct(un)} |")
        lines.append(
            f"| **Average** | {_pct(summary.get('trained', {}).get('task_average', float('nan')))} | "
            f"{_pct(summary.get('unseen', {}).get('task_average', float('nan')))} |"
        )
        lines += [
            "",
            "## Per perturbation type (Table 6 shape)",
            "",
            "| Prompts | " + " | ".join(PERTURBATION_TYPES) + " | Average |",
            "|---|" + "---|" * (len(PERTURBATION_TYPES) + 1),
        ]
        for proto in ("trained", "unseen"):
            if proto in summary:
                bt = summary[proto]["by_type"]
                vals = [bt.get(t, float("nan")) for t in PERTURBATION_TYPES]
                lines.append(
                    f"| {proto} | " + " | ".join(_pct(v) for v in vals) + f" | {_pct(summary[proto]['success'])} |"
                )
        lines += [
            "",
            "## Prompt-level variability (Table A12 shape)",
            "",
            "| Prompts | Mean success (%) | CV (%) |",
            "|---|---|---|",
        ]
        for proto in ("trained", "unseen"):
            if proto in summary:
                lines.append(
                    f"| {proto} | {_pct(summary[proto]['prompt_mean'])} | {_pct(summary[proto]['prompt_cv'])} |"
                )
    if "ood" in summary:
        lines += [
            "",
            "## Unseen tasks by instruction specificity (Table 2 shape)",
            "",
            "| Task | " + " | ".join(level.capitalize() for level in INSTRUCTION_LEVELS) + " |",
            "|---|" + "---|" * len(INSTRUCTION_LEVELS),
        ]
        for t, v in summary["ood"]["tasks"].items():
            lines.append(
                f"| {t} | "
                + " | ".join(_pct(v["by_type"].get(level, float("nan"))) for level in INSTRUCTION_LEVELS)
                + " |"
            )
        lines.append(
            f"| **Overall** | {_pct(summary['ood']['success'])} (all {summary['ood']['episodes']} trials) | | |"
        )
    if "goal-swap" in summary:
        inv = {v: k for k, v in GOAL_SWAP.items()}
        lines += [
            "",
            "## Goal swap, default instruction (Table 3 shape)",
            "",
            "| Original → swapped | Follow success | Both scorers |",
            "|---|---|---|",
        ]
        for t, v in summary["goal-swap"]["tasks"].items():
            lines.append(
                f"| {inv.get(t, '?')} → {t} | {_pct(v['success'])} | {v.get('both_scorers', '–')} of {v['episodes']} |"
            )
        lines.append(f"| **Average** | {_pct(summary['goal-swap']['task_average'])} | |")
    if "distractors" in summary:
        lines += [
            "",
            "## Visual distractors, default instruction (Table 4 shape)",
            "",
            "| Task | Success |",
            "|---|---|",
        ]
        for t, v in summary["distractors"]["tasks"].items():
            lines.append(f"| {t} | {_pct(v['success'])} |")
        lines.append(f"| **Average** | {_pct(summary['distractors']['task_average'])} |")
    for proto in summary:
        if proto not in ("trained", "unseen", "ood", "goal-swap", "distractors"):
            lines += [
                "",
                f"## Protocol {proto}",
                "",
                "| Task | Episodes | Success | Prompt mean | CV |",
                "|---|---|---|---|---|",
            ]
            for t, v in summary[proto]["tasks"].items():
                lines.append(
                    f"| {t} | {v['episodes']} | {_pct(v['success'])} | {_pct(v['prompt_mean'])} | {_pct(v['prompt_cv'])} |"
                )
    lines += outcome_markdown(summary)
    lines += [
        "",
        "Success rates in %, deterministic sampler; layouts by seed and env index (App. A.1) are the same for every policy.",
        "",
    ]
    return "\n".join(lines)
