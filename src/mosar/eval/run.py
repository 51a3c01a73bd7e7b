"""``mosar eval``: run protocols on a checkpoint and write episodes.csv, summary.json, report.md."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

from mosar.eval import protocols as P
from mosar.eval.summary import markdown, read_episodes, summarise, write_episodes


def build_requests(protocols: Sequence[str], trials: int | None = None, reps: int | None = None, prompts: str | None = None,
                   tasks: Sequence[str] | None = None) -> list:
    reqs = []
    for proto in protocols:
        kw: dict = {}
        if proto in ("trained", "unseen", "prompts") and reps is not None:
            kw["reps"] = reps
        if proto in ("ood", "goal-swap", "distractors", "teacher") and trials is not None:
            kw["trials"] = trials
        if proto == "prompts":
            kw["path"] = prompts
        if tasks and proto in ("trained", "unseen", "goal-swap", "distractors", "teacher"):
            kw["tasks"] = tuple(tasks)
        reqs += P.build(proto, **kw)
    return reqs


def evaluate(checkpoint: str, protocols: Sequence[str], out: str, trials: int | None = None, reps: int | None = None,
             prompts: str | None = None, workers: int | None = None, tasks: Sequence[str] | None = None,
             progress: bool = True) -> dict:
    """Evaluate ``checkpoint`` on ``protocols``; everything is validated before any episode runs.
    Results already in ``out/episodes.csv`` for the same checkpoint and protocol are kept (resume)."""
    from rich.console import Console

    from mosar.envs.tools import write_json_atomic
    from mosar.eval.rollout import run_episodes
    from mosar.policy.checkpoint import load_policy

    for p in protocols:
        if p not in P.PROTOCOLS:
            raise ValueError(f"unknown protocol {p!r}; protocols: {', '.join(P.PROTOCOLS)}")
    reqs = build_requests(protocols, trials, reps, prompts, tasks)
    policy = load_policy(checkpoint)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "episodes.csv"
    rows = []
    done_protocols = set()
    if path.exists():
        rows = [r for r in read_episodes(path) if r["protocol"] in protocols]
        done_protocols = {r["protocol"] for r in rows}
    todo = [r for r in reqs if r.protocol not in done_protocols]
    t0 = time.perf_counter()
    for proto in dict.fromkeys(r.protocol for r in todo):
        results = run_episodes(policy, [r for r in todo if r.protocol == proto], workers=workers, progress=progress)
        rows += [r.row() for r in results]
        write_episodes(path, rows)  # after each protocol: an interrupted evaluation resumes there
    summary = {"checkpoint": checkpoint, "protocols": summarise(rows), "episodes": len(rows), "seconds": time.perf_counter() - t0}
    write_json_atomic(out_dir / "summary.json", summary)
    (out_dir / "report.md").write_text(markdown(summary["protocols"], f"Evaluation of {checkpoint}"))
    Console().print(f"{len(rows)} episodes -> {out_dir}/episodes.csv, summary.json, report.md ({summary['seconds']:.0f} s)")
    return summary
