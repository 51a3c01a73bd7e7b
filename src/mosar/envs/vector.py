"""Batched environments behind one small interface, so the trainer never sees how envs run.

``EnvBackend`` is the env-worker interface: ``reset`` and ``step_chunk`` over N envs with stacked
numpy observations. ``SerialEnvs`` runs them in this process; ``SubprocEnvs`` spreads them over
worker processes (one per core by default) so both cores work. A Ray backend or an external
benchmark (LIBERO-PRO) implements the same four members.

A finished env (success or time limit) stays finished until it is reset: ``step_chunk`` skips it
and reports ``executed = 0``, which is what fixed-length rollouts with one episode per env need.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np


@dataclass(frozen=True)
class EnvSpec:
    """One env of a batch: which task, which layout index, distractors or not."""

    task: str
    env_index: int
    distractors: bool = False
    seed: int | None = None  # layout seed of this env; None: the backend's seed
    also_score: tuple[str, ...] = ()  # other tasks' scorers evaluated when the episode ends (goal swap)


@dataclass
class BatchStep:
    """Result of one batched chunk step (all arrays have leading dimension N)."""

    obs: dict  # "external", "wrist": uint8 (N, S, S, 3); "state": float32 (N, 6); "instruction": list[str]
    reward: np.ndarray  # float32 (N,)
    terminated: np.ndarray  # bool (N,) success
    truncated: np.ndarray  # bool (N,) time limit
    success: np.ndarray  # bool (N,) the episode has succeeded (at this chunk or before)
    executed: np.ndarray  # int32 (N,) control steps run in this chunk
    steps: np.ndarray  # int32 (N,) control steps since the reset
    also: list = field(default_factory=list)  # per env {task: success} of the extra scorers at the episode's end
    outcome: list = field(default_factory=list)  # per env its outcome (mosar.envs.outcomes) once it ended, else ""


class EnvBackend(Protocol):
    num_envs: int

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict: ...

    def step_chunk(self, actions: np.ndarray) -> BatchStep: ...

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None: ...

    def close(self) -> None: ...


def stack_obs(items: list[dict]) -> dict:
    out: dict = {"instruction": [o["instruction"] for o in items]}
    for key in items[0]:
        if key != "instruction":
            out[key] = np.stack([o[key] for o in items])
    return out


class _EnvGroup:
    """The envs one worker owns; also the serial backend's engine."""

    def __init__(self, specs: Sequence[EnvSpec], config, seed: int, render: bool) -> None:
        from mosar.envs.tabletop import TabletopEnv

        self.envs = [TabletopEnv(s.task, config, seed=seed if s.seed is None else s.seed, env_index=s.env_index,
                                 distractors=s.distractors, render=render, also_score=s.also_score) for s in specs]
        self.last_obs: list[dict | None] = [None] * len(self.envs)
        self.done = [False] * len(self.envs)

    def reset(self, instructions: Sequence[str | None], episode: int | None = None) -> list[dict]:
        for i, env in enumerate(self.envs):
            self.last_obs[i] = env.reset(instructions[i], episode)
            self.done[i] = False
        return list(self.last_obs)  # type: ignore[arg-type]

    def step_chunk(self, actions: np.ndarray) -> list[tuple]:
        out = []
        for i, env in enumerate(self.envs):
            if self.done[i]:
                out.append((self.last_obs[i], 0.0, env.succeeded, not env.succeeded, env.succeeded, 0, env.steps, env.also_result,
                            env.outcome))
                continue
            obs, r, term, trunc, info = env.step_chunk(actions[i])
            self.last_obs[i] = obs
            self.done[i] = term or trunc
            out.append((obs, r, term, trunc, info["success"], info["executed"], info["steps"], env.also_result, env.outcome))
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _collate(results: list[tuple]) -> BatchStep:
    obs, r, term, trunc, succ, execd, steps, also, outcome = zip(*results)
    return BatchStep(
        obs=stack_obs(list(obs)),
        reward=np.asarray(r, dtype=np.float32),
        terminated=np.asarray(term, dtype=bool),
        truncated=np.asarray(trunc, dtype=bool),
        success=np.asarray(succ, dtype=bool),
        executed=np.asarray(execd, dtype=np.int32),
        steps=np.asarray(steps, dtype=np.int32),
        also=list(also),
        outcome=list(outcome),
    )


def _check_actions(actions: np.ndarray, n: int) -> np.ndarray:
    from mosar.envs.tabletop import ACTION_DIM

    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[0] != n or a.shape[2] != ACTION_DIM:
        raise ValueError(f"actions must have shape (N={n}, H, {ACTION_DIM}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(a))[:, 0]})
        raise ValueError(f"actions of envs {bad} contain non-finite values")
    return a


def _instructions(instructions: Sequence[str] | None, n: int) -> list[str | None]:
    if instructions is None:
        return [None] * n
    if len(instructions) != n:
        raise ValueError(f"need one instruction per env ({n}), got {len(instructions)}")
    return list(instructions)


class SerialEnvs:
    """All envs in this process (tests, debugging, one-core machines)."""

    def __init__(self, specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True) -> None:
        self._args = (config, seed, render)
        self.reconfigure(specs)

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        if getattr(self, "_group", None) is not None:
            self._group.close()
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._group = _EnvGroup(self.specs, *self._args)

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        return stack_obs(self._group.reset(_instructions(instructions, self.num_envs), episode))

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        return _collate(self._group.step_chunk(_check_actions(actions, self.num_envs)))

    @property
    def envs(self):
        return self._group.envs

    def close(self) -> None:
        self._group.close()


def _worker(conn, specs, config, seed, render) -> None:  # pragma: no cover - runs in a child process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        group = _EnvGroup(specs, config, seed, render)
        conn.send(("ok", None))
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    while True:
        cmd, payload = conn.recv()
        try:
            if cmd == "reset":
                conn.send(("ok", group.reset(*payload)))
            elif cmd == "step":
                conn.send(("ok", group.step_chunk(payload)))
            elif cmd == "build":
                group.close()
                group = _EnvGroup(payload, config, seed, render)
                conn.send(("ok", None))
            elif cmd == "close":
                group.close()
                conn.send(("ok", None))
                return
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}"))


class SubprocEnvs:
    """Envs spread round-robin-free (contiguous blocks) over ``num_workers`` processes."""

    def __init__(self, specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True, num_workers: int | None = None) -> None:
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        workers = max(1, min(num_workers or os.cpu_count() or 1, self.num_envs))
        bounds = np.linspace(0, self.num_envs, workers + 1).astype(int)
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        # spawn, not fork: a forked child inherits the parent's GL (EGL) state, which hangs it when
        # the parent has rendered. Scripts that build SubprocEnvs need the usual __main__ guard.
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for sl in self._slices:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.specs[sl], config, seed, render), daemon=True)
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        for conn in self._conns:
            self._recv(conn)

    @staticmethod
    def _recv(conn):
        try:
            status, payload = conn.recv()
        except EOFError:
            raise RuntimeError("an env worker process exited unexpectedly (see its traceback above)") from None
        if status != "ok":
            raise RuntimeError(f"env worker failed: {payload}")
        return payload

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        """Replace the envs by ``specs`` in the running workers (no process start-up)."""
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        bounds = np.linspace(0, self.num_envs, len(self._conns) + 1).astype(int)
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        for conn, sl in zip(self._conns, self._slices):
            conn.send(("build", self.specs[sl]))
        for conn in self._conns:
            self._recv(conn)

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        instr = _instructions(instructions, self.num_envs)
        for conn, sl in zip(self._conns, self._slices):
            conn.send(("reset", (instr[sl], episode)))
        items = [o for conn in self._conns for o in self._recv(conn)]
        return stack_obs(items)

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        a = _check_actions(actions, self.num_envs)
        for conn, sl in zip(self._conns, self._slices):
            conn.send(("step", a[sl]))
        return _collate([r for conn in self._conns for r in self._recv(conn)])

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
                conn.recv()
            except (EOFError, BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()

    def __del__(self):  # best effort
        try:
            if any(p.is_alive() for p in self._procs):
                self.close()
        except Exception:
            pass


def make_envs(specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True, num_workers: int | None = None) -> EnvBackend:
    """Serial envs for ``num_workers == 0``, worker processes otherwise (default: one per core)."""
    from mosar.envs.scenes import get_task

    for s in specs:
        get_task(s.task)  # refuse an unknown task before starting any process
    if num_workers == 0:
        return SerialEnvs(specs, config, seed, render)
    return SubprocEnvs(specs, config, seed, render, num_workers)
