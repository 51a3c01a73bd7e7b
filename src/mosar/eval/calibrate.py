"""``mosar calibrate``: does a base checkpoint show the paper's premise?

Cells, all with the deterministic sampler and the layout rule: per training task the teacher prompt
(40 episodes), its 10 training prompts (4 each = 40) and its 25 unseen prompts (4 each = 100), and
each mirror and OOD task with its default instruction (40). Bands: teacher >= 40 %; training-prompt
mean >= 10 points below the teacher; CV of per-prompt success over the unseen prompts >= 30 %;
mirror / OOD tasks above 0. Then the premise MOSAR needs, over all training tasks: the teacher
>= 85 % on every task (the base has the motor skill); the training prompts' mean >= 20 points below the
teacher averaged over tasks and >= 10 on each (a prompt-dependent gap for distillation to close);
every mirror and OOD task >= 20 %. The language share of the unseen-prompt failures (wrong object /
goal) is reported beside it: distillation copies the teacher's actions at the students' states, so
it can close a gap of either kind.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mosar.normalize import normalized
from mosar.envs.suite import Suite, TabletopSuite, check_policy_fits, get_suite
from mosar.envs.tabletop import env_config_for
from mosar.eval import protocols as P
from mosar.eval.stats import coefficient_of_variation, per_prompt_rates
from mosar.eval.summary import language_share_of_failures, write_episodes
from mosar.eval.rollout import run_episodes
from mosar.io import check_writable_dir, write_json_atomic
from mosar.policy.act import executed_steps
from mosar.policy.checkpoint import load_policy


def calibration_requests(trials: int = 40, suite: Suite | None = None) -> list:
    suite = suite or TabletopSuite()
    kw = {"suite": suite}
    reqs = P.teacher(trials=trials, **kw) + P.trained(reps=1, **kw) + P.unseen(reps=1, **kw)
    training = suite.tasks("train")
    others = [t for t in suite.tasks() if t not in training]
    per_seed = -(-trials // len(P.EVAL_SEEDS))
    for t in others:
        reqs += [
            r
            for r in P._prompt_cells(
                "default", t, [(suite.task(t).instructions["default"], "default")], P.EVAL_SEEDS, per_seed
            )
        ][:trials]
    return reqs


def summarise(rows: list[dict], suite: Suite | None = None) -> dict:
    suite = suite or TabletopSuite()
    training = suite.tasks("train")
    out: dict = {"tasks": {}, "other_tasks": {}}
    for task in training:
        trows = [r for r in rows if r["task"] == task]
        teacher = [r["success"] for r in trows if r["protocol"] == "teacher"]
        train_rates = per_prompt_rates([r for r in trows if r["protocol"] == "trained"])
        unseen_rates = per_prompt_rates([r for r in trows if r["protocol"] == "unseen"])
        t_rate = float(np.mean(teacher))
        train_mean = float(np.mean(list(train_rates.values())))
        cv = coefficient_of_variation(list(unseen_rates.values()))
        out["tasks"][task] = {
            "teacher": t_rate,
            "teacher_episodes": len(teacher),
            "train_mean": train_mean,
            "unseen_mean": float(np.mean(list(unseen_rates.values()))),
            "unseen_cv": cv,
            "bands": {
                "teacher>=0.40": t_rate >= 0.40,
                "train<=teacher-0.10": train_mean <= t_rate - 0.10,
                "unseen_cv>=0.30": bool(cv >= 0.30) if cv == cv else False,
            },
        }
    for task in suite.tasks():
        if task in training:
            continue
        s = [r["success"] for r in rows if r["task"] == task]
        out["other_tasks"][task] = {"default": float(np.mean(s)), "episodes": len(s), "band>0": float(np.mean(s)) > 0}
    out["premise"] = premise(out, rows, training)
    return out


def premise(summary: dict, rows: list[dict], training: tuple[str, ...] | None = None) -> dict:
    """The premise from a calibration: its five numbers and whether each target holds (the language
    share is reported, not a target)."""
    tasks = summary["tasks"].values()
    gaps = [s["teacher"] - s["train_mean"] for s in tasks]
    numbers = {
        "teacher_min": min(s["teacher"] for s in tasks),
        "gap_mean": float(np.mean(gaps)),
        "gap_min": min(gaps),
        "unseen_language_share": language_share_of_failures(
            [r for r in rows if r["protocol"] == "unseen" and r["task"] in (training or TabletopSuite().tasks("train"))]
        ),
        "other_min": min((s["default"] for s in summary["other_tasks"].values()), default=float("nan")),
    }
    checks = {
        "teacher>=0.85 on every task": numbers["teacher_min"] >= 0.85 - 1e-9,
        "gap>=0.20 on average": numbers["gap_mean"] >= 0.20 - 1e-9,
        "gap>=0.10 on every task": numbers["gap_min"] >= 0.10 - 1e-9,
        "mirror/OOD>=0.20": bool(numbers["other_min"] >= 0.20 - 1e-9),
    }
    return {**numbers, "checks": checks, "holds": all(checks.values())}


def calibrate(
    checkpoint: str,
    trials: int = 40,
    workers: int | None = None,
    out: str | None = None,
    open_loop_steps: int | None = None,
    suite: str = "",
    env_suite: str = "tabletop",
) -> dict:
    """Run the calibration episodes (teacher, training and unseen prompts, the other tasks' default
    instruction) on the checkpoint's suite version, or ``suite`` when given, of the benchmark ``env_suite``
    (``mosar.envs.suite.get_suite``); print and write the premise checks."""
    from rich.console import Console
    from rich.table import Table

    if out:
        check_writable_dir(out)  # before the episodes, not after them
    policy = load_policy(checkpoint)
    k_exec = executed_steps(policy, open_loop_steps)  # a bad value fails here, before any episode
    env_config = env_config_for(policy, suite=suite)  # an unknown suite fails here
    bench = normalized(get_suite(env_suite, env_config), getattr(policy, "normalization", None))
    check_policy_fits(bench, policy)
    reqs = calibration_requests(trials, bench)
    t0 = time.perf_counter()
    results = run_episodes(policy, reqs, bench, workers=workers, open_loop_steps=k_exec)
    rows = [r.row() for r in results]
    summary = summarise(rows, bench) | {
        "checkpoint": checkpoint,
        "episodes": len(rows),
        "seconds": time.perf_counter() - t0,
        "open_loop_steps": k_exec,
        "suite": env_config.suite,
        "policy_suite": getattr(policy.cfg, "suite", env_config.suite),
    }
    table = Table(title=f"calibration of {checkpoint} ({len(rows)} episodes, {summary['seconds']:.0f} s)")
    for c in ("task", "teacher", "train mean", "unseen mean", "unseen CV", "bands"):
        table.add_column(c)
    for task, s in summary["tasks"].items():
        table.add_row(
            task,
            f"{100 * s['teacher']:.0f}%",
            f"{100 * s['train_mean']:.0f}%",
            f"{100 * s['unseen_mean']:.0f}%",
            f"{100 * s['unseen_cv']:.0f}%",
            " ".join(("ok" if v else "MISS") + ":" + k for k, v in s["bands"].items()),
        )
    for task, s in summary["other_tasks"].items():
        table.add_row(task, "", "", "", "", f"default {100 * s['default']:.0f}% ({'ok' if s['band>0'] else 'MISS'})")
    console = Console()
    console.print(table)
    pr = summary["premise"]
    console.print(
        f"premise: teacher min {100 * pr['teacher_min']:.0f} %, teacher - training prompts "
        f"{100 * pr['gap_mean']:+.1f} points on average (min {100 * pr['gap_min']:+.1f}), language failures "
        f"{100 * pr['unseen_language_share']:.0f} % of unseen-prompt failures -> "
        + ("holds" if pr["holds"] else "MISS: " + "; ".join(k for k, v in pr["checks"].items() if not v))
    )
    if out:
        write_json_atomic(Path(out) / "calibration.json", summary)
        write_episodes(Path(out) / "calibration_episodes.csv", rows)
    return summary
