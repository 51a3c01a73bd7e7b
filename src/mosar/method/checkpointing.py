"""A run's directory: signals (SIGTERM / SIGINT drop the iteration in progress, never a checkpoint or its log line),
atomic checkpoints of every iteration, resume with fallback to the previous kept iteration and config migration, the
metrics log (and TensorBoard) and its repair after an interruption. What a checkpoint holds is the trainer's
``state_dict``; this module only writes, finds, verifies and reads it."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import shutil
import signal
import threading
from pathlib import Path

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mosar.io import metrics_line, read_metrics_lines, write_text_atomic
from mosar.method.config import TrainConfig, flat_config
from mosar.method.dist import barrier
from mosar.policy.checkpoint import (
    CorruptCheckpoint,
    policy_fingerprint,
    read_pointer,
    read_weights,
    resolve_checkpoint,
    save_policy,
    verify_checkpoint,
    write_checksums,
)


class TrainingInterrupted(Exception):
    """SIGTERM or SIGINT during training: the unfinished iteration was dropped, the last checkpoint kept."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_code = 128 + signum


class SignalGuard:
    """While entered (in the main thread), SIGTERM and SIGINT raise ``TrainingInterrupted``, which drops
    the iteration in progress; inside ``critical()`` they are held until the section ends."""

    def __init__(self) -> None:
        self._in_critical = False
        self._pending: int | None = None
        self._old: dict = {}

    def _handler(self, signum, frame) -> None:
        if self._in_critical:
            self._pending = signum
        else:
            raise TrainingInterrupted(signum)

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGTERM, signal.SIGINT)}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    @contextlib.contextmanager
    def critical(self):
        self._in_critical = True
        try:
            yield
        finally:
            self._in_critical = False
        if self._pending is not None:
            signum, self._pending = self._pending, None
            raise TrainingInterrupted(signum)


FREE_ON_RESUME = ("resume", "workers", "threads", "iterations", "env_backend", "ray_address", "out")
"""Config fields a resumed run may change (a run directory may be moved, a run extended)."""


def same_checkpoint(a: str | Path, b: str | Path) -> bool:
    """Whether two checkpoints as given (paths, run directories or packaged names) hold the same policy today: the
    same policy fingerprint (weights and config), as one packaged base has in two checkouts. For runs saved before
    the starting policy's fingerprint was recorded; one that cannot be read counts as different."""
    try:
        return policy_fingerprint(resolve_checkpoint(str(a))) == policy_fingerprint(resolve_checkpoint(str(b)))
    except (OSError, CorruptCheckpoint):
        return False


def check_same_config(
    out: Path, cfg: TrainConfig, saved: dict, fingerprint: str | None = None, saved_fingerprint: str | None = None
) -> None:
    """Refuse to resume a run written with another configuration (a field added later had its default then). The
    starting checkpoint is compared by what it holds, not by its path, so a run resumes from another checkout: by the
    policy fingerprint the run recorded when it started (``saved_fingerprint``, against today's ``fingerprint``), or,
    for a run that recorded none, by the two paths' contents today (``same_checkpoint``)."""
    free = dict.fromkeys(FREE_ON_RESUME)
    mine = flat_config(cfg.to_dict()) | free
    theirs = flat_config(TrainConfig().to_dict()) | flat_config(saved) | free
    start, mine_start = theirs.pop("checkpoint"), mine.pop("checkpoint")  # compared by content, below
    if saved_fingerprint is not None and fingerprint is not None:
        same = saved_fingerprint == fingerprint
    else:
        same = same_checkpoint(mine_start, start)
    differ = {k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k)}
    diff = sorted(differ if same else differ | {"checkpoint"})
    if diff:
        raise ValueError(
            f"cannot resume {out}: its checkpoint was written with another configuration (differs in {diff})"
        )


class RunDir:
    """The files of one training run under ``out``: ``iter_XXXX/`` checkpoints (the last two kept), the ``latest``
    pointer, ``metrics.jsonl``, ``config.json`` and TensorBoard's ``tb/``. Data-parallel: rank 0 writes; another
    rank's own state (its sampler) goes beside rank 0's checkpoint."""

    def __init__(self, out: Path, rank: int = 0, world: int = 1, tensorboard: bool = False) -> None:
        self.out, self.rank, self.world, self.tensorboard = out, rank, world, tensorboard
        self.writer = None

    def save(self, iteration: int, policy, meta: dict, state: dict, rank_state: dict) -> Path:
        """Atomic checkpoint of iteration ``iteration``: out/iter_XXXX/ (the policy with ``meta``, ``state`` as
        trainer_state.pt, each other rank's ``rank_state``) then the 'latest' pointer."""
        d = self.out / f"iter_{iteration:04d}"
        tmp = self.out / f".tmp_iter_{iteration:04d}"
        if self.rank > 0:  # data-parallel: a rank's own sampler state goes beside rank 0's checkpoint
            part = self.out / f".rank{self.rank}_iter_{iteration:04d}.pt"
            torch.save(rank_state, part.with_name(part.name + ".tmp"))
            os.replace(part.with_name(part.name + ".tmp"), part)
            barrier()
            barrier()
            return d
        barrier()
        if tmp.exists():
            shutil.rmtree(tmp)
        save_policy(tmp, policy, meta)
        torch.save(state, tmp / "trainer_state.pt")
        for r in range(1, self.world):
            os.replace(self.out / f".rank{r}_iter_{iteration:04d}.pt", tmp / f"rank{r}_state.pt")
        write_checksums(tmp)
        if d.exists():
            shutil.rmtree(d)
        os.replace(tmp, d)
        pointer = self.out / "latest"
        ptmp = self.out / "latest.tmp"
        ptmp.write_text(d.name)
        os.replace(ptmp, pointer)
        for old in sorted(self.out.glob("iter_*"))[:-2]:  # keep the last two
            shutil.rmtree(old, ignore_errors=True)
        barrier()
        return d

    def resume_candidates(self) -> list[Path]:
        """Kept iterations to resume from, best first: the one ``latest`` names (when it names one), then
        older ones."""
        name = read_pointer(self.out / "latest")
        named = [self.out / name] if name else []
        older = sorted((d for d in self.out.glob("iter_*") if d.is_dir() and d not in named), reverse=True)
        return named + older

    def load(self) -> tuple[Path, dict, dict] | None:
        """The newest intact kept iteration: its directory, trainer state and policy weights; None when there is none
        to resume. A kept iteration whose files are missing, truncated or
        corrupted (checksums.json) is skipped, with a message, for the one before."""
        candidates = self.resume_candidates()
        if not candidates:
            return None
        console = Console(stderr=True)
        problems = []
        for d in candidates:
            try:
                if not (d / "trainer_state.pt").exists():
                    raise CorruptCheckpoint(f"checkpoint {str(d)!r}: trainer_state.pt is missing")
                verify_checkpoint(d)
                state = torch.load(d / "trainer_state.pt", weights_only=False)
                weights = read_weights(d)  # unverified (no checksums.json) and truncated: refused here too
                break
            except (CorruptCheckpoint, RuntimeError, EOFError, OSError, pickle.UnpicklingError) as e:
                problems.append(str(e))
                console.print(f"[yellow]cannot resume from {d.name}: {e}[/]")
        else:
            raise ValueError(f"cannot resume {self.out}: no kept iteration is intact ({'; '.join(problems)})")
        if problems:
            console.print(f"[yellow]resuming from {d.name} instead[/]")
        return d, state, weights

    def rank_state(self, d: Path) -> dict | None:
        """This rank's own state kept beside checkpoint ``d`` (its sampler and probe); None on rank 0."""
        return torch.load(d / f"rank{self.rank}_state.pt", weights_only=False) if self.rank > 0 else None

    def start(self, cfg: TrainConfig) -> None:
        """A new run: no log, the configuration written beside it."""
        if self.rank == 0:
            (self.out / "metrics.jsonl").unlink(missing_ok=True)
            (self.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    def log(self, metrics: dict) -> None:
        if self.rank > 0:
            return
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(metrics_line(metrics) + "\n")
        if self.tensorboard:
            if self.writer is None:
                from torch.utils.tensorboard import SummaryWriter  # lazy: TensorBoard only when asked

                self.writer = SummaryWriter(str(self.out / "tb"))
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(k, v, metrics["iteration"])
            self.writer.flush()

    def repair_log(self, iteration: int, checkpointed: dict | None, console) -> None:
        """The log as the checkpoint of ``iteration`` left it: lines of iterations after it (an interrupted
        iteration) dropped, a torn last line dropped, and the checkpointed iteration's record (``checkpointed``)
        restored when it is missing (the log line is written after the checkpoint, so a torn last line can be that
        finished iteration's)."""
        path = self.out / "metrics.jsonl"
        records, torn = read_metrics_lines(path) if path.exists() else ([], "")
        if torn:
            console.print(f"[yellow]{path}: dropped a torn last line: {torn[:60]!r}[/]")
        lines = [line for line, record in records if record["iteration"] < iteration]
        if (
            checkpointed is not None
            and checkpointed.get("iteration") == iteration - 1
            and not any(record["iteration"] == iteration - 1 for _, record in records)
        ):
            lines.append(metrics_line(checkpointed))
            console.print(f"[yellow]{path}: restored iteration {iteration - 1}'s record from its checkpoint[/]")
        write_text_atomic(path, "".join(line + "\n" for line in lines))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def progress_bar(label: str, console, enabled: bool) -> Progress:
    return Progress(
        TextColumn(f"{label} iterations"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not enabled,
        transient=True,
    )


def report_line(m: dict, tasks) -> str:
    """One finished iteration as the console shows it."""
    per_task = "  ".join(
        f"{t[:10]} rT={m.get(f'{t}/r_T_raw', float('nan')):.2f} rS={m.get(f'{t}/r_S_raw', float('nan')):.2f} "
        f"w={m[f'{t}/w']:.2f}"
        for t in tasks
    )
    return (
        f"[bold]iter {m['iteration']}[/] success {m['success']:.2f} clip {m.get('clip_fraction', float('nan')):.3f} "
        f"s {m['s']:.2f} | {per_task} | {m['time/total']:.1f}s (rollout {m['time/rollout']:.1f})"
    )
