"""The trainer's infrastructure: the run loop, signals (SIGTERM / SIGINT drop the iteration in progress, never a
checkpoint or its log line), atomic checkpoints of every iteration, resume with fallback to the previous
kept iteration and config migration, and the metrics log. A mixin of ``Trainer``."""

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
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mosar.io import exclusive_dir, metrics_line, read_metrics_lines, write_text_atomic
from mosar.method.config import TrainConfig, legacy_config
from mosar.method.dist import barrier
from mosar.method.drift import Probe
from mosar.policy.checkpoint import (
    CorruptCheckpoint,
    load_matching_state,
    read_pointer,
    read_weights,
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


class Checkpointing:
    """save / resume_candidates / load / log and the run loop (resume, progress, signals) of ``Trainer``,
    which provides the state they write and ``iteration_step``."""

    def save(self, metrics: dict | None = None) -> Path:
        """Atomic checkpoint of iteration ``self.iteration``: out/iter_XXXX/ then the 'latest' pointer. ``metrics``:
        the record of the iteration just finished, kept in the checkpoint so that resume can restore its log line."""
        d = self.out / f"iter_{self.iteration:04d}"
        tmp = self.out / f".tmp_iter_{self.iteration:04d}"
        if self.rank > 0:  # data-parallel: a rank's own sampler state goes beside rank 0's checkpoint
            part = self.out / f".rank{self.rank}_iter_{self.iteration:04d}.pt"
            torch.save(
                {"gen": self.gen.get_state(), "probe": self.probe.state_dict() if self.probe is not None else None},
                part.with_name(part.name + ".tmp"),
            )
            os.replace(part.with_name(part.name + ".tmp"), part)
            barrier()
            barrier()
            return d
        barrier()
        if tmp.exists():
            shutil.rmtree(tmp)
        save_policy(
            tmp,
            self.policy,
            {
                "kind": "posttrained",
                "method": self.cfg.method,
                "ablation": self.cfg.ablation,
                "iteration": self.iteration,
                "seed": self.cfg.seed,
                "train_config": self.cfg.to_dict(),
                "base": self.cfg.checkpoint,
            },
        )
        state = {
            "iteration": self.iteration,
            "scale": self.scale,
            "gate": self.gate.state_dict(),
            "opt_r": self.opt_r.state_dict() if self.opt_r is not None else None,
            "opt_d": self.opt_d.state_dict() if self.opt_d is not None and self.opt_d is not self.opt_r else None,
            "gen": self.gen.get_state(),
            "np_rng": self.np_rng.bit_generator.state,
            "config": self.cfg.to_dict(),
            "probe": self.probe.state_dict() if self.probe is not None else None,
            "selector": self.selector.state_dict() if self.selector is not None else None,
            "metrics": metrics,
            "held_teacher": self.held_teacher.state_dict() if self.held_teacher is not None else None,
        }
        torch.save(state, tmp / "trainer_state.pt")
        for r in range(1, self.world):
            os.replace(self.out / f".rank{r}_iter_{self.iteration:04d}.pt", tmp / f"rank{r}_state.pt")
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

    def load(self) -> bool:
        """Resume from out/latest if present; returns whether it did. A kept iteration whose files are
        missing, truncated or corrupted (checksums.json) is skipped, with a message, for the one before."""
        from rich.console import Console

        candidates = self.resume_candidates()
        if not candidates:
            return False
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
                Console(stderr=True).print(f"[yellow]cannot resume from {d.name}: {e}[/]")
        else:
            raise ValueError(f"cannot resume {self.out}: no kept iteration is intact ({'; '.join(problems)})")
        if problems:
            Console(stderr=True).print(f"[yellow]resuming from {d.name} instead[/]")
        free = {
            "resume": None,
            "workers": None,
            "threads": None,
            "iterations": None,
            "env_backend": None,
            "ray_address": None,
            "out": None,
        }  # a run directory may be moved
        mine = self.cfg.to_dict() | free  # free: may change on resume
        theirs = (
            TrainConfig().to_dict() | legacy_config(state["config"]) | free
        )  # a field added later had its default then
        if mine != theirs:
            diff = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
            raise ValueError(
                f"cannot resume {self.out}: its checkpoint was written with another configuration (differs in {diff})"
            )
        load_matching_state(self.policy, weights, d)  # a renamed or missing tensor is refused, not skipped
        self._build_optimizers()
        if state["opt_r"] is not None:
            self.opt_r.load_state_dict(state["opt_r"])
        if state["opt_d"] is not None:
            self.opt_d.load_state_dict(state["opt_d"])
        self.gate.load_state_dict(state["gate"])
        self.scale = state["scale"]
        self.iteration = state["iteration"]
        self.checkpointed_metrics = state.get(
            "metrics"
        )  # the last finished iteration's record (None: older checkpoints)
        self.gen.set_state(state["gen"])
        self.np_rng.bit_generator.state = state["np_rng"]
        self.probe = Probe.from_state(state["probe"]) if state.get("probe") else None
        if self.selector is not None and state.get("selector"):
            self.selector.load_state_dict(state["selector"])
        if self.held_teacher is not None:  # the ratchet's snapshot / the EMA, as the interrupted run held it
            self.held_teacher.load_state_dict(state["held_teacher"])
        if self.rank > 0:
            mine = torch.load(d / f"rank{self.rank}_state.pt", weights_only=False)
            self.gen.set_state(mine["gen"])
            self.probe = Probe.from_state(mine["probe"]) if mine.get("probe") else None
        return True

    def log(self, metrics: dict) -> None:
        if self.rank > 0:
            return
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(metrics_line(metrics) + "\n")
        if self.cfg.tensorboard:
            if self.writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(self.out / "tb"))
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(k, v, metrics["iteration"])
            self.writer.flush()

    def _repair_log(self, console) -> None:
        """The log as the checkpoint left it: lines of iterations after it (an interrupted iteration) dropped, a torn
        last line dropped, and the checkpointed iteration's record restored from the checkpoint when it is missing
        (the log line is written after the checkpoint, so a torn last line can be that finished iteration's)."""
        path = self.out / "metrics.jsonl"
        records, torn = read_metrics_lines(path) if path.exists() else ([], "")
        if torn:
            console.print(f"[yellow]{path}: dropped a torn last line: {torn[:60]!r}[/]")
        lines = [line for line, record in records if record["iteration"] < self.iteration]
        last = self.checkpointed_metrics
        if (
            last is not None
            and last.get("iteration") == self.iteration - 1
            and not any(record["iteration"] == self.iteration - 1 for _, record in records)
        ):
            lines.append(metrics_line(last))
            console.print(f"[yellow]{path}: restored iteration {self.iteration - 1}'s record from its checkpoint[/]")
        write_text_atomic(path, "".join(line + "\n" for line in lines))

    def run(self) -> list[dict]:
        from rich.console import Console

        console = Console()
        self.out.mkdir(parents=True, exist_ok=True)
        with exclusive_dir(self.out, "training run") if self.rank == 0 else contextlib.nullcontext():
            return self._run(console)

    def _run(self, console) -> list[dict]:
        if self.cfg.resume and self.load():
            console.print(f"resumed {self.out} at iteration {self.iteration}")
            if self.rank == 0:
                self._repair_log(console)
        elif (self.out / "latest").exists():
            raise ValueError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        elif self.rank == 0:
            (self.out / "metrics.jsonl").unlink(missing_ok=True)
            (self.out / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2))
        barrier()
        history = []
        bar = Progress(
            TextColumn(f"{self.cfg.method} iterations"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            disable=not self.progress,
            transient=True,
        )
        task = bar.add_task("train", total=self.cfg.iterations, completed=self.iteration)
        bar.start()
        with self._guard:
            while self.iteration < self.cfg.iterations:
                try:
                    m = self.iteration_step()
                except BaseException:
                    bar.stop()
                    raise
                with self._guard.critical():  # a signal here waits until the checkpoint and its log line are written
                    self.save(m)
                    self.log(m)
                history.append(m)
                if self.rank == 0:
                    self._report(bar, task, m, console)
        bar.stop()
        return history

    def _report(self, bar, task, m: dict, console) -> None:
        bar.update(task, completed=self.iteration)
        tasks = "  ".join(
            f"{t[:10]} rT={m.get(f'{t}/r_T_raw', float('nan')):.2f} rS={m.get(f'{t}/r_S_raw', float('nan')):.2f} "
            f"w={m[f'{t}/w']:.2f}"
            for t in self.cfg.tasks
        )
        console.print(
            f"[bold]iter {m['iteration']}[/] success {m['success']:.2f} clip {m.get('clip_fraction', float('nan')):.3f} "
            f"s {m['s']:.2f} | {tasks} | {m['time/total']:.1f}s (rollout {m['time/rollout']:.1f})"
        )

    def close(self) -> None:
        self.envs.close()
        if self.writer is not None:
            self.writer.close()
