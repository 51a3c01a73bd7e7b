"""The RL-alone milestone's bookkeeping (issue 43): what a run's training log says, per-episode pairing pooled over
seeds, the verdict with each condition's measured value and the ``summary.json`` it writes.
``benchmarks/ppo_milestone.py`` drives it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mosar.eval.stats import PairedComparison
from mosar.eval.summary import read_episodes
from mosar.io import read_metrics


def rollout_success(eval_dir: Path) -> list[float]:
    """Rollout success per iteration, from the training log that travels with the evaluation."""
    return [
        float(r["success"]) for r in read_metrics(eval_dir / "train_metrics.jsonl")
    ]  # rollout success of the iteration (every env rolls out that iteration's prompt)


def drift_ratios(records: list[dict]) -> list[float]:
    """Per iteration with an actor update, drift / |update|^2, both before the drift cap (the capped update norm is
    the uncapped one times the cap's factor)."""
    out = []
    for r in records:
        norm = r.get("update_norm/expert", 0.0) / r.get("drift_cap_factor", 1.0)
        drift = r.get("drift_uncapped", r.get("drift", 0.0))
        if norm > 0 and drift > 0:
            out.append(drift / norm**2)
    return out


def update_totals(records: list[dict]) -> tuple[float, float]:
    """How far a run's actor moved in parameter space: the sum of its updates' norms ``sum_i |u_i|`` (the path
    length, which a consistent signal adds up along) and the root of their squares ``sqrt(sum_i |u_i|^2)`` (the
    distance independent noise random-walks), both of the action expert's update as applied (after any cap)."""
    norms = np.array([r.get("update_norm/expert", 0.0) for r in records], dtype=np.float64)
    return float(norms.sum()), float(np.sqrt((norms**2).sum()))


def evaluated_run(eval_dir: Path, iterations: int) -> bool:
    """Whether a run was trained to its end and evaluated: its training log is copied beside the evaluation
    only after the evaluation is complete."""
    log = eval_dir / "train_metrics.jsonl"
    return (eval_dir / "summary.json").exists() and log.exists() and len(read_metrics(log)) >= iterations


def prompt_trend(eval_dir: Path) -> list[float]:
    """Per training prompt drawn at two iterations or more, its rollout success at the last draw minus the first:
    the within-prompt change, which the iteration curve mixes with which prompt each iteration drew (prompts
    differ by up to 55 points at one policy on the raisin box). Empty where the log names no prompt (``--prompts teacher``, old logs)."""
    draws: dict[str, list[float]] = {}
    for r in read_metrics(eval_dir / "train_metrics.jsonl"):
        for task, prompt in (r.get("rl_prompt") or {}).items():
            draws.setdefault(f"{task}: {prompt}", []).append(float(r["success"]))
        for key, (hits, n) in prompt_counts(r).items():  # --rl-prompts mixed: every prompt, every iteration
            draws.setdefault(key, []).append(hits / n)
    return [d[-1] - d[0] for d in draws.values() if len(d) >= 2]


def prompt_counts(record: dict) -> dict[str, tuple[int, int]]:
    """``"task: prompt" -> (successes, episodes)`` of one iteration's log under ``--rl-prompts mixed``, else {}."""
    return {
        f"{task}: {prompt}": (hits, n)
        for task, per in (record.get("rl_prompt_success") or {}).items()
        for prompt, (hits, n) in per.items()
    }


def base_on_iteration_prompts(eval_dir: Path, base_rows: list[dict]) -> list[float]:
    """Per iteration of a run, the base's evaluation success on the prompts that iteration rolled out (the mean over
    its waves' prompts; under ``--rl-prompts mixed`` weighted by their episodes): a reference line for the rollout curve, whose level moves with the prompt drawn more than
    with the policy (the rollouts' layouts are not the evaluation's, so it is a guide, not a pairing). NaN where
    the log names no prompt or the base was not evaluated on it."""
    rate: dict[str, list[float]] = {}
    for r in base_rows:
        rate.setdefault(f"{r['task']}: {r['prompt']}", []).append(float(r["success"]))
    mean = {k: float(np.mean(v)) for k, v in rate.items()}
    out = []
    for r in read_metrics(eval_dir / "train_metrics.jsonl"):
        waves = r.get("rl_prompt_waves") or ([r["rl_prompt"]] if r.get("rl_prompt") else [])
        weights = {f"{task}: {prompt}": 1.0 for w in waves for task, prompt in w.items()}  # one wave each
        weights |= {k: float(n) for k, (_, n) in prompt_counts(r).items()}  # mixed: by its episodes
        known = weights and all(k in mean for k in weights)
        out.append(
            float(np.average([mean[k] for k in weights], weights=list(weights.values()))) if known else float("nan")
        )
    return out


def episode_rates(rows: list[dict]) -> dict[tuple, float]:
    """Success per episode (task, prompt, seed, layout)."""
    return {(r["task"], r["prompt"], r["seed"], r["layout"]): float(r["success"]) for r in rows}


def protocol_rates(eval_dir: Path, protocol: str) -> dict[tuple, float]:
    """Success per episode of one protocol's rows in ``eval_dir/episodes.csv``; a file without any is an error
    naming the protocols it has."""
    rows = read_episodes(eval_dir / "episodes.csv")
    chosen = [r for r in rows if r["protocol"] == protocol]
    if not chosen:
        raise ValueError(f"{eval_dir} has no {protocol!r} episodes (it has {sorted({r['protocol'] for r in rows})})")
    return episode_rates(chosen)


def pooled(rates_by_seed: list[dict[tuple, float]]) -> dict[tuple, float]:
    """Per episode, the mean over the seeds (the episodes every seed has)."""
    common = sorted(set.intersection(*(set(r) for r in rates_by_seed)))
    return {k: float(np.mean([r[k] for r in rates_by_seed])) for k in common}


RANDOM_CONTROLS = (
    "random",
    "shuffle",
)  # shuffle: GRPO's group advantages permuted at random among the group's episodes


def milestone_verdict(
    vs_base: PairedComparison, vs_controls: dict[str, PairedComparison], seeds: int, iterations: int
) -> tuple[bool, list[str]]:
    """The milestone's conditions, each with its measured value: the true run >= 15 points over the base and >= 10
    over every control (one of them random: ``random``, or GRPO's matched ``shuffle``), each at t >= 3, from >= 2
    distinct seeds pooled, within <= 30 iterations (as the runs' training logs count them)."""
    tol = 1e-9  # +15.0 computed as 0.1499999... still meets it
    checks = [
        (
            f"true - base {100 * vs_base.mean_difference:+.1f} points, t {vs_base.t_statistic:.2f} (need >= +15, t >= 3)",
            vs_base.mean_difference >= 0.15 - tol and vs_base.t_statistic >= 3,
        )
    ]
    checks += [
        (
            f"true - {c} {100 * d.mean_difference:+.1f} points, t {d.t_statistic:.2f} (need >= +10, t >= 3)",
            d.mean_difference >= 0.10 - tol and d.t_statistic >= 3,
        )
        for c, d in vs_controls.items()
    ]
    if not set(vs_controls) & set(RANDOM_CONTROLS):
        checks.append((f"no random-advantage control (need one of {', '.join(RANDOM_CONTROLS)})", False))
    checks += [
        (f"{seeds} seed(s) pooled (need >= 2)", seeds >= 2),
        (f"{iterations} iterations (need <= 30)", iterations <= 30),
    ]
    return all(ok for _, ok in checks), [f"  {'met ' if ok else 'MISS'} {text}" for text, ok in checks]


def milestone_summary(
    vs_base: PairedComparison,
    vs_controls: dict[str, PairedComparison],
    seeds: list[int],
    iterations: int,
    met: bool,
    settings: dict,
    control_seeds: dict[str, list[int]] | None = None,
) -> dict:
    """The attempt's numbers in points (the true run against the base and against each control, paired per
    episode, seeds pooled; ``control_seeds``: the seeds of each control's comparison, default ``seeds``) with the
    settings that made them: what ``summary.json`` beside its README holds."""
    return {
        "gain": 100 * vs_base.mean_difference,
        "t": vs_base.t_statistic,
        "gain_vs_control": {c: 100 * d.mean_difference for c, d in vs_controls.items()},
        "t_vs_control": {c: d.t_statistic for c, d in vs_controls.items()},
        "pairs": vs_base.prompts,
        "seeds": list(seeds),
        "seeds_vs_control": {c: list((control_seeds or {}).get(c, seeds)) for c in vs_controls},
        "iterations": iterations,
        "met": met,
        "settings": settings,
    }
