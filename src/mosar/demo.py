"""``mosar demo``: the whole method end to end on the embedded default (the README's main job).

base checkpoint (packaged with mosar, or pretrained here) -> MOSAR post-training with the ``cpu``
preset -> evaluation of base and MOSAR on the unseen and trained prompt protocols -> report.
Every stage resumes: run the same command again after an interruption.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mosar.eval.report import report
from mosar.eval.run import evaluate
from mosar.io import check_writable_dir
from mosar.method.config import CPU_TRAIN
from mosar.method.trainer import train_to_end
from mosar.policy.checkpoint import load_policy, packaged_base
from mosar.pretrain import PretrainConfig, pretrain


def demo(
    out: str = "runs/demo",
    base: str | None = None,
    iterations: int | None = None,
    workers: int | None = None,
    fresh_base: bool = False,
) -> Path:
    from rich.console import Console

    console = Console()
    root = check_writable_dir(out)  # a read-only --out fails here, before any episode
    t0 = time.perf_counter()
    stamps: dict[str, float] = {}
    if base is None:
        shipped = None if fresh_base else packaged_base()
        if shipped is not None:
            base = str(shipped)
            console.print(
                f"[bold]1/4 base[/]: the packaged base checkpoint ({shipped}); --fresh-base pretrains one here"
            )
        else:
            console.print("[bold]1/4 base[/]: pretraining the built-in VLA on scripted-expert demonstrations")
            base = str(pretrain(PretrainConfig().override(out=str(root / "pretrain"), workers=workers or 0)))
    load_policy(base)  # a bad base fails here, before any long work
    stamps["base"] = time.perf_counter() - t0
    cfg = CPU_TRAIN.override(
        checkpoint=base,
        out=str(root / "mosar"),
        iterations=iterations or CPU_TRAIN.iterations,
        workers=workers or 0,
    )
    console.print(f"[bold]2/4 train[/]: MOSAR, cpu preset, {cfg.iterations} iterations -> {cfg.out}")
    train_to_end(cfg)
    stamps["train"] = time.perf_counter() - t0
    trained = str(root / "mosar" / (root / "mosar" / "latest").read_text().strip())
    console.print(
        "[bold]3/4 eval[/]: base and MOSAR on the unseen and trained prompts (deterministic sampler, seeds 7-10)"
    )
    evaluate(base, ("unseen", "trained"), str(root / "eval_base"), workers=workers)
    stamps["eval_base"] = time.perf_counter() - t0
    evaluate(trained, ("unseen", "trained"), str(root / "eval_mosar"), workers=workers)
    stamps["eval_mosar"] = time.perf_counter() - t0
    path = report(
        [str(root / "eval_base"), str(root / "eval_mosar")],
        str(root / "report"),
        train_logs=[cfg.out],
        labels=["base", "mosar"],
    )
    stamps["total"] = time.perf_counter() - t0
    (root / "timing.json").write_text(json.dumps(stamps, indent=2))
    b = json.loads((root / "eval_base" / "summary.json").read_text())["protocols"]
    m = json.loads((root / "eval_mosar" / "summary.json").read_text())["protocols"]
    console.print(f"[bold]4/4 report[/]: {path}")
    for proto in ("unseen", "trained"):
        console.print(
            f"  {proto:8s} base {100 * b[proto]['success']:.1f}% -> MOSAR {100 * m[proto]['success']:.1f}%  "
            f"(per-prompt CV {100 * b[proto]['prompt_cv']:.0f}% -> {100 * m[proto]['prompt_cv']:.0f}%)"
        )
    console.print(f"  total {stamps['total'] / 60:.1f} min")
    return path
