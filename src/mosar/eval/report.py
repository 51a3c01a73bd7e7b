"""``mosar report RUN_A RUN_B ...``: prompt-level comparison of evaluations (paired differences,
paired t, prompts won / lost, bootstrap CI), PNG plots, and the paper's numbers side by side."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from mosar.data import paper_results
from mosar.eval.stats import compare, per_prompt_rates
from mosar.envs.outcomes import OUTCOMES
from mosar.eval.summary import markdown, outcome_shares, read_episodes, summarise
from mosar.io import read_metrics, write_json_atomic

TASK_SHORT = {
    "SauceBottlesCrate": "Sauce",
    "MustardInRightBin": "Mustard",
    "LargerObjectRaisinBoxInBin": "RaisinBox",
    "BowlStackingLeftOnRight": "BowlStacking",
}


def _label(run: Path) -> str:
    return run.name or str(run)


def run_labels(runs: Sequence[str]) -> list[str]:
    """Each run's name in a report: its directory's name, or as many trailing path parts as tell it from the
    others (``a/eval``, ``b/eval``), so that no two runs share a column."""
    parts = [Path(r).resolve().parts for r in runs]
    if len(set(parts)) < len(parts):
        dup = sorted({str(Path(r)) for r, p in zip(runs, parts) if parts.count(p) > 1})
        raise ValueError(f"the same evaluation directory is given twice: {', '.join(dup)}")
    depth = [1] * len(runs)
    while True:
        names = ["/".join(p[-d:]) or str(r) for p, d, r in zip(parts, depth, runs)]
        clash = [i for i, n in enumerate(names) if names.count(n) > 1]
        if not clash:
            return names
        for i in clash:
            depth[i] += 1


#: evaluation settings two runs must share to be compared (from each one's identity.json)
SETTINGS = ("sampler", "num_steps", "open_loop_steps", "suite", "time_limit", "prompts")


def settings_warnings(runs: Sequence[str], names: Sequence[str]) -> list[str]:
    """One line per run evaluated under settings other than the first run's (its identity.json: sampler, N,
    open-loop horizon, suite, time limit, prompt file); runs without an identity are not checked."""

    def settings(run: str) -> dict | None:
        path = Path(run) / "identity.json"
        try:
            kept = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        return {k: kept.get(k) for k in SETTINGS} if isinstance(kept, dict) else None

    ref = settings(runs[0])
    out = []
    for run, name in zip(runs[1:], names[1:]):
        mine = settings(run)
        if ref is None or mine is None:
            continue
        diff = [f"{k} {ref[k]!r} vs {mine[k]!r}" for k in SETTINGS if ref[k] != mine[k]]
        if diff:
            out.append(f"`{name}` was evaluated under other settings than `{names[0]}`: {'; '.join(diff)}")
    return out


def _plot_prompt_distribution(rows_by_run: dict[str, list[dict]], protocol: str, path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {
        k: list(per_prompt_rates([r for r in v if r["protocol"] == protocol]).values()) for k, v in rows_by_run.items()
    }
    data = {k: v for k, v in data.items() if v}
    if not data:
        return False
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(0, 1, 6)
    width = (bins[1] - bins[0]) / (len(data) + 1)
    for i, (k, v) in enumerate(data.items()):
        counts, _ = np.histogram(v, bins=bins)
        ax.bar(bins[:-1] + (i + 0.5) * width, counts / len(v), width=width, label=f"{k} (mean {100 * np.mean(v):.0f}%)")
    ax.set_xlabel(f"per-prompt success rate ({protocol} prompts)")
    ax.set_ylabel("share of prompts")
    ax.set_xticks(bins)
    ax.legend(fontsize=8)
    ax.set_title("Per-prompt success distribution (cf. paper Fig. 1(c))", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def plot_outcomes(rows_by_run: dict[str, list[dict]], path: Path) -> bool:
    """Stacked bars: per protocol and run, the share of episodes per outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = []
    for proto in dict.fromkeys(r["protocol"] for rows in rows_by_run.values() for r in rows):
        for name, rows in rows_by_run.items():
            pr = [r for r in rows if r["protocol"] == proto]
            if pr and any(r.get("outcome") for r in pr):
                bars.append((f"{proto}\n{name}", outcome_shares(pr)))
    if not bars:
        return False
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(bars) + 2), 3.8))
    bottom = np.zeros(len(bars))
    colors = {
        "success": "#2ca02c",
        "wrong_object": "#d62728",
        "wrong_goal": "#ff7f0e",
        "never_grasped": "#7f7f7f",
        "dropped": "#9467bd",
        "timeout_holding": "#8c564b",
        "unknown": "#dddddd",
    }
    for o in (*OUTCOMES, "unknown"):
        vals = np.array([sh.get(o, 0.0) for _, sh in bars])
        if vals.any():
            ax.bar(range(len(bars)), vals, bottom=bottom, color=colors[o], label=o.replace("_", " "))
            bottom += vals
    ax.set_xticks(range(len(bars)), [b for b, _ in bars], fontsize=7)
    ax.set_ylabel("share of episodes")
    ax.set_title("Outcomes per episode (language: wrong object / goal; motor: the rest)", fontsize=9)
    ax.legend(fontsize=7, bbox_to_anchor=(1.01, 1), loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _plot_drift(lines: list[dict], path: Path) -> bool:
    """Per iteration: the deterministic policy's action drift on the probe set and the update norm per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not any("drift" in m for m in lines):
        return False
    it = [m["iteration"] for m in lines]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for key, style in (("drift", "-o"), ("drift_total", "--")):
        axes[0].semilogy(it, [max(m.get(key, np.nan), 1e-12) for m in lines], style, ms=3, label=key)
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("mean squared change of the Euler chunk")
    axes[0].legend(fontsize=8)
    groups = sorted({k.split("/", 1)[1] for m in lines for k in m if k.startswith("update_norm/")})
    for g in groups:
        axes[1].semilogy(it, [max(m.get(f"update_norm/{g}", np.nan), 1e-12) for m in lines], "-", label=g)
    axes[1].set_xlabel("iteration")
    axes[1].set_ylabel("||delta theta||_2 per iteration")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _plot_teachers(lines: list[dict], path: Path) -> bool:
    """``teacher_selection auto``: per task, the chosen teacher's success estimate with its Wilson interval
    over the iterations, a marker and the prompt's first words at every change."""
    import matplotlib.pyplot as plt

    tasks = sorted({t for m in lines for t in m.get("teacher", {})})
    if not tasks:
        return False
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        it = [m["iteration"] for m in lines if (m.get("teacher", {}).get(task) or {}).get("prompt")]
        rows = [m["teacher"][task] for m in lines if (m.get("teacher", {}).get(task) or {}).get("prompt")]
        if rows:
            ax.plot(it, [r["success"] for r in rows], "k-o", ms=3, label="teacher success")
            ax.fill_between(it, [r["lcb"] for r in rows], [r["ucb"] for r in rows], alpha=0.25, label="Wilson 95 %")
        for m in lines:
            for ch in m.get("teacher_changes", []):
                if ch["task"] == task:
                    ax.axvline(ch["iteration"], color="tab:red", lw=0.8)
                    ax.text(
                        ch["iteration"],
                        0.02,
                        " " + " ".join(ch["prompt"].split()[:4]) + " …",
                        rotation=90,
                        fontsize=6,
                        va="bottom",
                        color="tab:red",
                    )
        ax.set_ylim(0, 1)
        ax.set_xlabel("iteration")
        ax.set_title(TASK_SHORT.get(task, task), fontsize=9)
    axes[0][0].set_ylabel("teacher prompt success")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _plot_training(metrics_path: Path, out: Path, prefix: str = "") -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = read_metrics(metrics_path)
    if not lines:
        return []
    it = [m["iteration"] for m in lines]
    tasks = sorted({k.split("/")[0] for m in lines for k in m if k.endswith("/w")})
    written = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].plot(it, [m["success"] for m in lines], "k-", lw=2, label="all envs")
    for t in tasks:
        axes[0].plot(it, [m.get(f"{t}/r_T_raw", np.nan) for m in lines], "-", label=f"{TASK_SHORT.get(t, t)} teacher")
        axes[0].plot(it, [m.get(f"{t}/r_S_raw", np.nan) for m in lines], "--", label=f"{TASK_SHORT.get(t, t)} students")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("rollout success")
    axes[0].legend(fontsize=6, ncol=2)
    for key, style in (("clip_fraction", "-"), ("s", "--")):
        if key in lines[0]:
            axes[1].plot(it, [m.get(key, np.nan) for m in lines], style, label=key)
    axes[1].set_xlabel("iteration")
    axes[1].legend(fontsize=8)
    axes[1].set_title("clip fraction and step-size scale s", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / f"{prefix}training_curves.png", dpi=120)
    plt.close(fig)
    written.append(f"{prefix}training_curves.png")
    if _plot_drift(lines, out / f"{prefix}drift.png"):
        written.append(f"{prefix}drift.png")
    if any("teacher" in m for m in lines) and _plot_teachers(lines, out / f"{prefix}teacher_selection.png"):
        written.append(f"{prefix}teacher_selection.png")
    if any(f"{t}/lambda" in lines[0] for t in tasks):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for t in tasks:
            ax.plot(it, [m.get(f"{t}/lambda", np.nan) for m in lines], "-o", ms=3, label=TASK_SHORT.get(t, t))
        ax.set_xlabel("iteration")
        ax.set_ylabel("lambda_k (Eq. 8)")
        ax.set_title("Task gate", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"{prefix}gate_lambda.png", dpi=120)
        plt.close(fig)
        written.append(f"{prefix}gate_lambda.png")
    return written


def _paper_table() -> list[str]:
    p = paper_results()["table1_trained_unseen"]
    cols = p["columns"]
    lines = [
        "## The paper's RoboLab numbers (another benchmark: pi0.5 on Isaac Sim, not this suite)",
        "",
        "| Model | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for name, vals in p["rows"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    a12 = paper_results()["tableA12_prompt_variability"]
    lines += [
        "",
        "| Model (paper, Table A12) | " + " | ".join(a12["columns"]) + " |",
        "|---|" + "---|" * len(a12["columns"]),
    ]
    for name, vals in a12["rows"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    return lines


def training_log(path: str) -> Path:
    """A training log: a ``.jsonl`` file, a training run (``metrics.jsonl``) or a study's evaluation directory,
    which carries its run's log as ``train_metrics.jsonl``."""
    p = Path(path)
    for cand in (p, p / "metrics.jsonl", p / "train_metrics.jsonl"):
        if cand.is_file():
            return cand
    raise FileNotFoundError(
        f"no training log at {path!r} (a .jsonl file, a run with metrics.jsonl, or a study "
        "evaluation with train_metrics.jsonl)"
    )


def report(runs: Sequence[str], out: str, train_logs: Sequence[str] = (), labels: Sequence[str] = ()) -> Path:
    """Compare evaluation directories (each with episodes.csv); the first is the reference."""
    if len(runs) < 1:
        raise ValueError("mosar report needs at least one evaluation directory")
    if labels and len(labels) != len(runs):
        raise ValueError(f"got {len(labels)} labels for {len(runs)} runs")
    if labels and len(set(labels)) < len(labels):
        raise ValueError(
            f"labels must differ, got {', '.join(sorted({x for x in labels if list(labels).count(x) > 1}))} twice"
        )
    logs = [training_log(t) for t in train_logs]  # a missing log fails before any work
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(labels) or run_labels(runs)
    rows_by_run = {n: read_episodes(Path(r) / "episodes.csv") for n, r in zip(names, runs)}
    lines = ["# MOSAR report", "", "Runs: " + ", ".join(f"`{n}` ({r})" for n, r in zip(names, runs)), ""]
    warnings = settings_warnings(runs, names)
    for w in warnings:
        print(f"mosar report: warning: {w.replace('`', '')}", file=sys.stderr)
    lines += [f"**Warning**: {w}; their differences mix the setting with the policy." for w in warnings] + (
        [""] if warnings else []
    )
    summaries = {n: summarise(rows) for n, rows in rows_by_run.items()}
    protocols = [p for p in dict.fromkeys(p for s in summaries.values() for p in s)]
    lines += [
        "## Success by protocol (%)",
        "",
        "| Protocol | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for p in protocols:
        lines.append(
            f"| {p} | "
            + " | ".join(f"{100 * summaries[n][p]['success']:.1f}" if p in summaries[n] else "–" for n in names)
            + " |"
        )
    lines += [
        "",
        "## Prompt-level comparison against the first run (App. A.6 statistics)",
        "",
        "| Protocol | Run | Prompts | Mean diff (pts) | Paired t | Won / lost / tied | 95% bootstrap CI (pts) |",
        "|---|---|---|---|---|---|---|",
    ]
    ref = names[0]
    comparisons = {}
    for p in protocols:
        ra = per_prompt_rates([r for r in rows_by_run[ref] if r["protocol"] == p])
        for n in names[1:]:
            rb = per_prompt_rates([r for r in rows_by_run[n] if r["protocol"] == p])
            if not ra or not rb or not set(ra) & set(rb):
                continue
            c = compare(ra, rb)
            comparisons[f"{p}/{n}"] = c.__dict__
            lines.append(
                f"| {p} | {n} | {c.prompts} | {100 * c.mean_difference:+.1f} | {c.t_statistic:.2f} | {c.won} / {c.lost} / {c.tied} | "
                f"[{100 * c.ci_low:+.1f}, {100 * c.ci_high:+.1f}] |"
            )
    plots = []
    for p in ("unseen", "trained"):
        if _plot_prompt_distribution(rows_by_run, p, out_dir / f"prompt_distribution_{p}.png"):
            plots.append(f"prompt_distribution_{p}.png")
    if plot_outcomes(rows_by_run, out_dir / "outcomes.png"):
        plots.append("outcomes.png")
    for log in logs:  # prefixed by the directory holding each log
        plots += _plot_training(log, out_dir, prefix="" if len(logs) == 1 else f"{log.parent.name}_")
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    for n in names:
        lines += ["", markdown(summaries[n], f"Run `{n}`").replace("# Run", "## Run", 1)]
    lines += [""] + _paper_table() + [""]
    (out_dir / "report.md").write_text("\n".join(lines))
    write_json_atomic(out_dir / "comparisons.json", comparisons)
    return out_dir / "report.md"
