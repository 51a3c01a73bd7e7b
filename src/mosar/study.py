"""``mosar study``: every method at one budget, several training seeds, one set of tables.

base -> PPO, GRPO, OPSD-S, OPSD-M, MOSAR and the three Table 7 ablations, each trained with the same
preset (iterations, envs, episodes and optimizer steps per iteration, layouts) for each training
seed, each evaluated on the same episode requests (trained, unseen, OOD, goal swap, distractors and
optionally a user's prompt file). Outputs under ``out/``:

- ``runs/<method>_s<seed>/``: training runs (checkpoints are not meant to be committed);
- ``eval/<label>/``: ``episodes.csv``, ``summary.json`` and the training log ``train_metrics.jsonl``;
- ``study.json``, ``study.md`` and plots, rebuilt from the episode files alone by ``--report-only``.

Statistics (App. A.6): a method's per-prompt success is averaged over its seeds, then paired with the
base (and with MOSAR) over prompts: mean difference, paired t, prompts won / lost, bootstrap CI. The
trained / unseen protocols pair at the prompt level as the paper does; OOD, goal swap and distractors
have a handful of instructions each, so they pair at the episode level (same layout, same prompt).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence


from mosar.method.config import PAPER_LABELS, RUN_LABELS, VARIANT_LABELS, TrainConfig, train_preset
from mosar.policy.device import resolve_device
from mosar.envs.scenes import TRAINING_TASKS
from mosar.eval.summary import read_episodes
from mosar.eval.protocols import load_prompt_file
from mosar.eval import study_report
from mosar.eval.study_report import PROTOCOLS
from mosar.eval.run import evaluate
from mosar.method.trainer import train_to_end
from mosar.policy.checkpoint import load_policy, packaged_base

#: the study's rows: "base" (the untrained checkpoint), then every runnable configuration of
#: mosar.method.config.RUN_LABELS (the paper's methods and ablations, then the variants)
METHODS = {"base": (None, None), **{k: (m, a) for k, (m, a, _) in PAPER_LABELS.items()}}
VARIANTS = VARIANT_LABELS
LABELS = {"base": (None, None, {}), **RUN_LABELS}
CORE = ("base", "ppo", "opsd-s", "mosar")
ABLATIONS = ("mosar-shared-optimizer", "mosar-no-task-weights", "mosar-no-rl")


@dataclass(frozen=True)
class StudySize:
    """What one ``--size`` runs."""

    preset: str  # TrainConfig preset of every trained method
    seeds: tuple[int, ...]  # training seeds of the core methods
    extra_seeds: tuple[int, ...]  # training seeds of the other methods (--methods all)
    iterations: int | None = None  # override of the preset's iterations
    trials: int | None = None  # OOD / goal-swap / distractors trials (None: the protocol's own)
    reps: int | None = None  # trained / unseen repetitions per seed (None: the protocol's own)
    eval_seeds: tuple[int, ...] | None = None  # layout seeds of the evaluation (None: 7-10)
    time_limit: int | None = None  # evaluation control steps (None: the suite's default)
    tasks: tuple[str, ...] | None = None  # training tasks (None: the preset's)


SIZES = {
    "quick": StudySize(
        "smoke", (0,), (0,), iterations=1, trials=1, reps=1, eval_seeds=(7,), time_limit=8, tasks=("SauceBottlesCrate",)
    ),
    "cpu": StudySize("cpu", (0, 1), (0,)),
    "paper": StudySize("paper-robolab", (0, 1, 2), (0, 1, 2)),
}


def plan_runs(size: StudySize, methods: Sequence[str]) -> list[tuple[str, int]]:
    """(method, seed) of every training run, core methods first."""
    runs = []
    for m in methods:
        if m == "base":
            continue
        for s in size.seeds if m in CORE else size.extra_seeds:
            runs.append((m, s))
    return runs


def resolve_methods(methods: str | Sequence[str]) -> list[str]:
    if isinstance(methods, str):
        methods = (methods,)
    out: list[str] = []
    for m in methods:
        if m == "core":
            out += CORE
        elif m == "all":
            out += list(METHODS)
        elif m in LABELS:
            out.append(m)
        else:
            raise ValueError(f"unknown study method {m!r}; methods: core, all, {', '.join(LABELS)}")
    out = list(dict.fromkeys(["base", *out]))
    if "mosar" not in out:
        out.append("mosar")  # every method is compared against MOSAR
    return out


def study(
    out: str = "results/study",
    size: str = "cpu",
    methods: str | Sequence[str] = "core",
    base: str | None = None,
    prompts: str | None = None,
    workers: int | None = None,
    report_only: bool = False,
    progress: bool = True,
    device: str = "cpu",
    extra_seeds: Sequence[int] | None = None,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
) -> dict:
    """Run (or, with ``report_only``, only re-report) a study; returns ``study.json``'s content.
    ``device`` (auto | cpu | cuda[:i]) runs every training and evaluation's policy there; ``extra_seeds``
    replaces the size's training seeds of the non-core methods, ``seeds`` those of the core ones; ``tasks``
    the training tasks (trained and unseen prompts are evaluated on these)."""
    from rich.console import Console

    if size not in SIZES:
        raise ValueError(f"unknown study size {size!r}; sizes: {', '.join(SIZES)}")
    sz = SIZES[size]
    if extra_seeds is not None:
        sz = replace(sz, extra_seeds=tuple(int(x) for x in extra_seeds))
    if seeds is not None:
        sz = replace(sz, seeds=tuple(int(x) for x in seeds))
    if tasks is not None:
        for t in tasks:
            if t not in TRAINING_TASKS:
                raise ValueError(f"unknown training task {t!r}; training tasks: {', '.join(TRAINING_TASKS)}")
        sz = replace(sz, tasks=tuple(tasks))
    names = resolve_methods(methods)
    root = Path(out)
    protocols = PROTOCOLS + (("prompts",) if prompts else ())
    if prompts:
        load_prompt_file(prompts)  # a bad prompt file fails before any training
    console = Console()
    if not report_only:
        resolve_device(device)  # an unusable device fails before any training
        _run(root, sz, names, protocols, base, prompts, workers, progress, console, device)
    result = build_report(root, None, protocols)  # every method evaluated under out/, whichever run made it
    console.print(f"study -> {root}/study.md, study.json")
    return result


def run_configs(
    sz: StudySize,
    runs: Sequence[tuple[str, int]],
    base: str,
    root: Path,
    workers: int | None = None,
    device: str = "cpu",
) -> dict[tuple[str, int], TrainConfig]:
    """The TrainConfig of each (method, seed): the size's preset with the method, its ablation (and a variant's
    overrides) and the seed."""
    configs = {}
    for m, s in runs:
        preset = train_preset(f"{sz.preset}:{m}")  # the one registry: the same name gives the same run everywhere
        kw = {"iterations": sz.iterations} if sz.iterations else {}
        configs[(m, s)] = preset.override(
            seed=s,
            checkpoint=base,
            tasks=sz.tasks or preset.tasks,
            out=str(root / "runs" / f"{m}_s{s}"),
            workers=workers or 0,
            tensorboard=False,
            device=device,
            **kw,
        )
    return configs


def evaluated(eval_dir: Path, protocols: Sequence[str], tasks: Sequence[str] | None = None) -> bool:
    """Whether a run's evaluation is complete: its training log is there and its episodes cover every protocol
    (and, given ``tasks``, were made on those training tasks: ``check_study_tasks``)."""
    path = eval_dir / "episodes.csv"
    if not (path.exists() and (eval_dir / "train_metrics.jsonl").exists()):
        return False
    if tasks is not None:
        check_study_tasks(eval_dir, tasks)
    return set(protocols) <= {r["protocol"] for r in read_episodes(path)}


def check_study_tasks(eval_dir: Path, tasks: Sequence[str]) -> None:
    """Refuse an evaluation directory whose trained / unseen episodes are on other training tasks than ``tasks``:
    a study on other tasks lives there, and its runs would be reported as this one's."""
    path = eval_dir / "episodes.csv"
    if not path.exists():
        return
    there = sorted({r["task"] for r in read_episodes(path) if r["protocol"] in ("trained", "unseen")})
    if there and set(there) != set(tasks):
        raise ValueError(
            f"{str(eval_dir)!r} holds a study on tasks {', '.join(there)}, not {', '.join(sorted(tasks))}: "
            f"choose another --out"
        )


def _run(
    root: Path,
    sz: StudySize,
    names: list[str],
    protocols: tuple[str, ...],
    base: str | None,
    prompts: str | None,
    workers: int | None,
    progress: bool,
    console,
    device: str = "cpu",
) -> None:
    if base is None:
        shipped = packaged_base()
        if shipped is None:
            raise FileNotFoundError("no packaged base checkpoint; pass --base DIR (mosar pretrain makes one)")
        base = str(shipped)
    load_policy(base)  # a bad base fails before any long work
    preset = train_preset(sz.preset)
    tasks = sz.tasks or preset.tasks
    runs = plan_runs(sz, names)
    configs = run_configs(sz, runs, base, root, workers, device)  # every configuration validated before training any
    for d in [root / "eval" / "base", *(root / "eval" / f"{m}_s{s}" for m, s in runs)]:
        check_study_tasks(d, tasks)  # another study's runs are never reported as this one's
    eval_kw = dict(
        trials=sz.trials,
        reps=sz.reps,
        prompts=prompts,
        workers=workers,
        tasks=tasks,
        progress=progress,
        time_limit=sz.time_limit,
        seeds=sz.eval_seeds,
        device=device,
    )
    t0 = time.perf_counter()
    console.print(
        f"[bold]study[/]: {len(runs)} training runs ({', '.join(f'{m} s{s}' for m, s in runs)}) + evaluations"
    )
    evaluate(base, protocols, str(root / "eval" / "base"), num_steps=preset.rollout.num_denoise_steps, **eval_kw)
    for (m, s), cfg in configs.items():
        run_dir, eval_dir = Path(cfg.out), root / "eval" / f"{m}_s{s}"
        if evaluated(eval_dir, protocols, tasks):  # e.g. a fresh clone of committed results: runs/ is not in git
            console.print(f"[bold]skip[/] {m} seed {s}: {eval_dir} already holds its training log and every protocol")
            continue
        console.print(f"[bold]train[/] {m} seed {s} -> {run_dir}")
        train_to_end(cfg, progress)
        evaluate(str(run_dir), protocols, str(eval_dir), **eval_kw)
        # the training log travels with the evaluation (runs/ holds checkpoints and stays out of git)
        shutil.copyfile(run_dir / "metrics.jsonl", eval_dir / "train_metrics.jsonl")
        console.print(f"  done {m} seed {s} ({(time.perf_counter() - t0) / 60:.1f} min so far)")
    manifest = {
        "size": sz.__dict__,
        "methods": names,
        "protocols": list(protocols),
        "base": base,
        "preset": sz.preset,
        "runs": [f"{m}_s{s}" for m, s in runs],
        "seconds": time.perf_counter() - t0,
    }
    root.mkdir(parents=True, exist_ok=True)
    path = root / "manifest.json"
    if path.exists():  # a later call (more methods or seeds) adds to what the earlier ones ran
        before = json.loads(path.read_text())
        for k in ("methods", "runs"):
            manifest[k] = list(dict.fromkeys([*before.get(k, []), *manifest[k]]))
        manifest["seconds"] += float(before.get("seconds", 0.0))
    path.write_text(json.dumps(manifest, indent=2, default=list))


def build_report(root: Path, names: Sequence[str] | None = None, protocols: Sequence[str] = PROTOCOLS) -> dict:
    """study.json, study.md and plots from the episode files under ``root/eval`` (``mosar.eval.study_report``)."""
    return study_report.build_report(root, list(LABELS), ABLATIONS, names, protocols)
