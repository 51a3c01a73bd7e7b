"""A study's report: study.json, study.md and its plots, re-derived from the episode files under
``ROOT/eval`` alone (``mosar study --report-only``). Methods pool their training seeds (per-prompt, or
per-episode, success averaged over seeds) and are paired with the base and with MOSAR."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from mosar.data import INSTRUCTION_LEVELS
from mosar.envs.outcomes import OUTCOMES
from mosar.envs.scenes import GOAL_SWAP, OOD_TASKS
from mosar.eval.report import plot_outcomes
from mosar.eval.stats import coefficient_of_variation, compare, per_prompt_rates
from mosar.eval.summary import language_share_of_failures, outcome_shares, read_episodes
from mosar.io import write_json_atomic

PROTOCOLS = ("unseen", "trained", "ood", "goal-swap", "distractors")
PROMPT_LEVEL = ("trained", "unseen", "prompts")  # paired over prompts; the others over episodes


def _evals(root: Path, labels: Sequence[str]) -> dict[str, dict[int | None, list[dict]]]:
    """method -> seed -> episode rows, from out/eval/* alone (directories named LABEL_sSEED of ``labels``)."""
    out: dict[str, dict] = {}
    ev = root / "eval"
    if not ev.exists():
        raise FileNotFoundError(f"no evaluations under {str(ev)!r}; run mosar study without --report-only first")
    for d in sorted(ev.iterdir()):
        if not (d / "episodes.csv").exists():
            continue
        if d.name == "base":
            out.setdefault("base", {})[None] = read_episodes(d / "episodes.csv")
            continue
        m, _, s = d.name.rpartition("_s")
        if m in labels and s.isdigit():
            out.setdefault(m, {})[int(s)] = read_episodes(d / "episodes.csv")
    return out


def pairing_key(protocol: str) -> tuple[str, ...]:
    """The columns an episode is paired on: (task, prompt) for the prompt-level protocols, else the episode."""
    return ("task", "prompt") if protocol in PROMPT_LEVEL else ("task", "prompt", "seed", "layout")


def pooled_rates(rows_by_seed: dict, protocol: str) -> dict[tuple, float]:
    """Per prompt (or episode) success averaged over the training seeds."""
    per_seed = [
        per_prompt_rates([r for r in rows if r["protocol"] == protocol], pairing_key(protocol))
        for rows in rows_by_seed.values()
    ]
    per_seed = [p for p in per_seed if p]
    if not per_seed:
        return {}
    common = set.intersection(*(set(p) for p in per_seed))
    # in key order: a set's order follows the string hash seed, and sums over it (a CV) would change in the last bit
    return {k: float(np.mean([p[k] for p in per_seed])) for k in sorted(common)}


def _train_seconds(root: Path, label: str) -> float | None:
    p = root / "eval" / label / "train_metrics.jsonl"
    if not p.exists():
        p = root / "runs" / label / "metrics.jsonl"
    if not p.exists():
        return None
    return float(sum(json.loads(line).get("time/total", 0.0) for line in p.read_text().splitlines() if line.strip()))


def build_report(
    root: Path,
    labels: Sequence[str],
    ablations: Sequence[str],
    names: Sequence[str] | None = None,
    protocols: Sequence[str] = PROTOCOLS,
) -> dict:
    """study.json, study.md and plots from the episode files under ``root/eval``: the methods of ``labels``
    (in that order; ``names`` a subset), Table 7's ``ablations`` against full MOSAR."""
    evals = _evals(root, labels)
    if "base" not in evals:
        raise FileNotFoundError(f"no base evaluation under {str(root / 'eval' / 'base')!r}")
    names = [n for n in (names or labels) if n in evals]
    protocols = [p for p in protocols if any(r["protocol"] == p for rows in evals["base"].values() for r in rows)]
    rates = {m: {p: pooled_rates(evals[m], p) for p in protocols} for m in names}
    result: dict = {}
    for m in names:
        result[m] = {}
        labels = [f"{m}_s{s}" for s in sorted(x for x in evals[m] if x is not None)]
        secs = [x for x in (_train_seconds(root, lb) for lb in labels) if x is not None]
        train_seconds = float(np.mean(secs)) if secs else None
        for p in protocols:
            r = rates[m][p]
            entry = {
                "success": float(np.mean(list(r.values()))) if r else float("nan"),
                "seeds": sorted(s for s in evals[m] if s is not None),
            }
            for ref, tag in (("base", "base"), ("mosar", "mosar")):
                if ref in rates and m != ref and rates[ref][p] and r:
                    c = compare(rates[ref][p], r)
                    entry |= {
                        f"diff_vs_{tag}": c.mean_difference,
                        f"t_vs_{tag}": c.t_statistic,
                        f"won_lost_vs_{tag}": [c.won, c.lost],
                        f"ci_vs_{tag}": [c.ci_low, c.ci_high],
                        f"pairs_vs_{tag}": c.prompts,
                    }
                    if c.prompts < len(rates[ref][p]):  # e.g. a half-evaluated run: say so, do not pair silently
                        print(
                            f"mosar study: warning: {m} pairs {c.prompts} of {ref}'s {len(rates[ref][p])} {p} "
                            f"{'prompts' if p in PROMPT_LEVEL else 'episodes'} (an incomplete evaluation?)",
                            file=sys.stderr,
                        )
                        entry[f"incomplete_vs_{tag}"] = [c.prompts, len(rates[ref][p])]
            rows = [row for rs in evals[m].values() for row in rs if row["protocol"] == p]
            entry["outcomes"] = outcome_shares(rows)
            entry["language_share_of_failures"] = language_share_of_failures(rows)
            if p in ("trained", "unseen"):
                entry["prompt_cv"] = coefficient_of_variation(list(r.values()))
            entry["per_seed"] = {
                str(s): float(np.mean([row["success"] for row in rs if row["protocol"] == p]))
                for s, rs in evals[m].items()
                if any(row["protocol"] == p for row in rs)
            }
            entry["train_seconds_per_run"] = train_seconds  # wall time of one training run (method level)
            result[m][p] = entry
    write_json_atomic(root / "study.json", result)
    (root / "study.md").write_text(study_markdown(result, evals, names, protocols, root, ablations))
    _plots(root, result, evals, names, protocols)
    return result


def _pct(x) -> str:
    return "–" if x is None or x != x else f"{100 * x:.1f}"


def _signed(x) -> str:
    return "–" if x is None or x != x else f"{100 * x:+.1f}"


def _t(x) -> str:
    return "–" if x is None or x != x else f"{x:.2f}"


def _task_rate(evals, m, p, task, level=None) -> float:
    rows = [
        r
        for rs in evals[m].values()
        for r in rs
        if r["protocol"] == p and r["task"] == task and (level is None or r["prompt_type"] == level)
    ]
    return float(np.mean([r["success"] for r in rows])) if rows else float("nan")


def study_markdown(
    result: dict, evals: dict, names: Sequence[str], protocols: Sequence[str], root: Path, ablations: Sequence[str] = ()
) -> str:
    seeds = {m: result[m][protocols[0]]["seeds"] for m in names}
    L = [
        "# MOSAR study",
        "",
        f"Evaluations under `{root}/eval`; every number below is re-derived by "
        f"`mosar study --out {root} --report-only`. Methods pool their training seeds (per-prompt success "
        "averaged over seeds, then paired with the reference).",
        "",
    ]
    L += [
        "## Headline: success by protocol (%), pooled over seeds",
        "",
        "| Method | seeds | " + " | ".join(protocols) + " | train time / run (s) |",
        "|---|---|" + "---|" * (len(protocols) + 1),
    ]
    for m in names:
        ts = result[m][protocols[0]].get("train_seconds_per_run")
        L.append(
            f"| {m} | {len(seeds[m]) or '–'} | "
            + " | ".join(_pct(result[m][p]["success"]) for p in protocols)
            + f" | {'–' if ts is None else f'{ts:.0f}'} |"
        )
    for ref in ("base", "mosar"):
        L += [
            "",
            f"## Paired differences against {ref} (points; paired t; prompts won / lost; 95 % bootstrap CI)",
            "",
            "| Method | " + " | ".join(protocols) + " |",
            "|---|" + "---|" * len(protocols),
        ]
        for m in names:
            if m == ref:
                continue
            cells = []
            for p in protocols:
                e = result[m][p]
                if f"diff_vs_{ref}" not in e:
                    cells.append("–")
                    continue
                w, lo = e[f"won_lost_vs_{ref}"]
                ci = e[f"ci_vs_{ref}"]
                cells.append(
                    f"{_signed(e[f'diff_vs_{ref}'])} (t {_t(e[f't_vs_{ref}'])}, {w}/{lo}, [{_signed(ci[0])}, {_signed(ci[1])}])"
                )
            L.append(f"| {m} | " + " | ".join(cells) + " |")
    L += [
        "",
        "Trained / unseen prompts pair over prompts; OOD, goal swap and distractors over episodes (same layout and instruction).",
        "A difference with |t| < 2 is noise.",
    ]
    if "trained" in protocols and "unseen" in protocols:
        tasks = list(dict.fromkeys(r["task"] for rs in evals["base"].values() for r in rs if r["protocol"] == "unseen"))
        L += [
            "",
            "## Table 1 shape: trained and unseen prompts per task (%)",
            "",
            "| Method | "
            + " | ".join(f"{t} train | {t} unseen" for t in tasks)
            + " | Avg train | Avg unseen | CV unseen |",
            "|---|" + "---|" * (2 * len(tasks) + 3),
        ]
        for m in names:
            cells = [
                f"{_pct(_task_rate(evals, m, 'trained', t))} | {_pct(_task_rate(evals, m, 'unseen', t))}" for t in tasks
            ]
            L.append(
                f"| {m} | "
                + " | ".join(cells)
                + f" | {_pct(result[m]['trained']['success'])} | {_pct(result[m]['unseen']['success'])} | "
                f"{_pct(result[m]['unseen'].get('prompt_cv'))} |"
            )
    if "ood" in protocols:
        L += [
            "",
            "## Table 2 shape: unseen tasks by instruction specificity (%)",
            "",
            "| Method | " + " | ".join(f"{t} {lv}" for t in OOD_TASKS for lv in INSTRUCTION_LEVELS) + " | Overall |",
            "|---|" + "---|" * (len(OOD_TASKS) * len(INSTRUCTION_LEVELS) + 1),
        ]
        for m in names:
            L.append(
                f"| {m} | "
                + " | ".join(_pct(_task_rate(evals, m, "ood", t, lv)) for t in OOD_TASKS for lv in INSTRUCTION_LEVELS)
                + f" | {_pct(result[m]['ood']['success'])} |"
            )
    for p, title in (
        ("goal-swap", "Table 3 shape: goal swap, default instruction of the mirror task (%)"),
        ("distractors", "Table 4 shape: visual distractors, default instruction (%)"),
    ):
        if p in protocols:
            tasks = list(dict.fromkeys(r["task"] for rs in evals["base"].values() for r in rs if r["protocol"] == p))
            inv = {v: k for k, v in GOAL_SWAP.items()}
            heads = [f"{inv.get(t, t)} → {t}" if p == "goal-swap" else t for t in tasks]
            L += [
                "",
                f"## {title}",
                "",
                "| Method | " + " | ".join(heads) + " | Avg |",
                "|---|" + "---|" * (len(tasks) + 1),
            ]
            for m in names:
                L.append(
                    f"| {m} | "
                    + " | ".join(_pct(_task_rate(evals, m, p, t)) for t in tasks)
                    + f" | {_pct(result[m][p]['success'])} |"
                )
    abl = [m for m in names if m in ablations]
    if abl and "unseen" in protocols:
        tasks = list(dict.fromkeys(r["task"] for rs in evals["base"].values() for r in rs if r["protocol"] == "unseen"))
        L += [
            "",
            "## Table 7 shape: ablations on unseen prompts and OOD instructions (%)",
            "",
            "| Method | " + " | ".join(tasks) + " | Avg unseen | OOD |",
            "|---|" + "---|" * (len(tasks) + 2),
        ]
        for m in ["mosar", *abl, "base"]:
            L.append(
                f"| {m} | "
                + " | ".join(_pct(_task_rate(evals, m, "unseen", t)) for t in tasks)
                + f" | {_pct(result[m]['unseen']['success'])} | {_pct(result[m].get('ood', {}).get('success'))} |"
            )
    L += [
        "",
        "## Why episodes fail: outcome shares (%)",
        "",
        "| Method | Protocol | "
        + " | ".join(o.replace("_", " ") for o in OUTCOMES)
        + " | language share of failures |",
        "|---|---|" + "---|" * (len(OUTCOMES) + 1),
    ]
    for m in names:
        for p in protocols:
            e = result[m][p]
            L.append(
                f"| {m} | {p} | "
                + " | ".join(_pct(e["outcomes"].get(o, 0.0)) for o in OUTCOMES)
                + f" | {_pct(e['language_share_of_failures'])} |"
            )
    L += [
        "",
        "## Per-seed success (%)",
        "",
        "| Method | seed | " + " | ".join(protocols) + " |",
        "|---|---|" + "---|" * len(protocols),
    ]
    for m in names:
        for s in sorted({s for p in protocols for s in result[m][p]["per_seed"]}):
            L.append(
                f"| {m} | {s if s != 'None' else '–'} | "
                + " | ".join(_pct(result[m][p]["per_seed"].get(s)) for p in protocols)
                + " |"
            )
    L += ["", "![success](study_success.png)", "", "![outcomes](study_outcomes.png)", ""]
    return "\n".join(L)


def _plots(root: Path, result: dict, evals: dict, names: Sequence[str], protocols: Sequence[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(protocols) * len(names) / 3), 3.8))
    width = 0.8 / len(names)
    for i, m in enumerate(names):
        vals = [result[m][p]["success"] for p in protocols]
        err = []
        for p in protocols:
            ci = result[m][p].get("ci_vs_base")
            err.append(0.0 if ci is None else (ci[1] - ci[0]) / 2)
        ax.bar(
            np.arange(len(protocols)) + i * width, vals, width, yerr=err if m != "base" else None, capsize=2, label=m
        )
    ax.set_xticks(np.arange(len(protocols)) + 0.4 - width / 2, protocols)
    ax.set_ylabel("success (pooled over seeds)")
    ax.set_title(
        "Success per protocol; error bars: half-width of the 95 % CI of the paired difference to base", fontsize=8
    )
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(root / "study_success.png", dpi=120)
    plt.close(fig)
    pooled = {m: [r for rs in evals[m].values() for r in rs if r["protocol"] in ("unseen", "trained")] for m in names}
    plot_outcomes(pooled, root / "study_outcomes.png")
