"""Batched environments behind one small interface, so the trainer never sees how envs run.

``EnvBackend`` is the env-worker interface: ``reset`` and ``step_chunk`` over N envs with stacked
numpy observations. ``SerialEnvs`` runs them in this process; ``SubprocEnvs`` spreads them over
worker processes (one per core by default) so both cores work. A Ray backend or an external
benchmark (LIBERO-PRO) implements the same four members.

A finished env (success or time limit) stays finished until it is reset: ``step_chunk`` skips it
and reports ``executed = 0``, which is what fixed-length rollouts with one episode per env need.

``SubprocEnvs`` survives its workers: one that dies (killed, crashed) or stays silent past
``timeout`` seconds is restarted, its envs rebuilt, reset to the same episodes and replayed through
the action chunks they have executed since that reset (MuJoCo is deterministic), so the rollout goes
on exactly as it would have. Workers ignore SIGINT: Ctrl-C reaches the parent, which stops cleanly.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from mosar.envs.foreign import ForeignWorker
from mosar.envs.suite import as_suite, check_tasks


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


class EnvGroup:
    """The envs one worker owns; also the serial backend's engine."""

    def __init__(self, specs: Sequence[EnvSpec], suite, seed: int, render: bool) -> None:
        suite = as_suite(suite)
        self.envs = [suite.make_env(s, seed, render) for s in specs]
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
                out.append(
                    (
                        self.last_obs[i],
                        0.0,
                        env.succeeded,
                        not env.succeeded,
                        env.succeeded,
                        0,
                        env.steps,
                        env.also_result,
                        env.outcome,
                    )
                )
                continue
            obs, r, term, trunc, info = env.step_chunk(actions[i])
            self.last_obs[i] = obs
            self.done[i] = term or trunc
            out.append(
                (obs, r, term, trunc, info["success"], info["executed"], info["steps"], env.also_result, env.outcome)
            )
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


def collate(results: list[tuple]) -> BatchStep:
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


def check_actions(actions: np.ndarray, n: int, dim: int) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[0] != n or a.shape[2] != dim:
        raise ValueError(f"actions must have shape (N={n}, H, {dim}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(a))[:, 0]})
        raise ValueError(f"actions of envs {bad} contain non-finite values")
    return a


def next_episodes(last: Sequence[int | None], episode: int | None) -> list[int]:
    """The episode number each worker's envs start at a reset: ``episode`` when given, else one past
    the last (0 at first), so a replacement worker reproduces the same episode."""
    return [episode if episode is not None else (0 if e is None else e + 1) for e in last]


def batch_instructions(instructions: Sequence[str] | None, n: int) -> list[str | None]:
    if instructions is None:
        return [None] * n
    if len(instructions) != n:
        raise ValueError(f"need one instruction per env ({n}), got {len(instructions)}")
    return list(instructions)


class SerialEnvs:
    """All envs in this process (tests, debugging, one-core machines)."""

    def __init__(self, specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True) -> None:
        self.suite = as_suite(config)
        if getattr(self.suite, "python", ""):
            raise ValueError(
                f"suite {self.suite.name!r} runs in its own interpreter ({self.suite.python}): use worker processes"
                " (SubprocEnvs, --workers >= 1), not serial envs"
            )
        self._args = (self.suite, seed, render)
        self.reconfigure(specs)

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        if getattr(self, "_group", None) is not None:
            self._group.close()
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._group = EnvGroup(self.specs, *self._args)

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        return stack_obs(self._group.reset(batch_instructions(instructions, self.num_envs), episode))

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        return collate(self._group.step_chunk(check_actions(actions, self.num_envs, self.suite.action_dim)))

    @property
    def envs(self):
        return self._group.envs

    def close(self) -> None:
        self._group.close()


def _worker(conn, specs, config, seed, render) -> None:  # pragma: no cover - runs in a child process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        group = EnvGroup(specs, config, seed, render)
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
                group = EnvGroup(payload, config, seed, render)
                conn.send(("ok", None))
            elif cmd == "close":
                group.close()
                conn.send(("ok", None))
                return
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}"))


class WorkerLost(RuntimeError):
    """An env worker died or stayed silent; ``SubprocEnvs`` restarts and replays it."""


class RestartBudgetExhausted(RuntimeError):
    """More env-worker restarts than ``max_restarts`` within one window (between two resets)."""


def count_restart(backend, why: str) -> None:
    """Count one worker restart against the backend's budget: ``max_restarts`` per window, a window
    being the episodes between two ``reset()`` calls (one iteration's rollouts, one evaluation wave), so
    a long run survives crashes spread over hours and stops only when one window keeps crashing."""
    backend.restarts += 1
    backend.window_restarts += 1
    if backend.window_restarts > backend.max_restarts:
        raise RestartBudgetExhausted(
            f"{why}; gave up after {backend.max_restarts} restarts within one batch of episodes"
        )


class SubprocEnvs:
    """Envs spread in contiguous blocks over ``num_workers`` processes; a lost worker is restarted and
    replayed (see the module docstring). ``timeout``: seconds a worker may take for one command."""

    def __init__(
        self,
        specs: Sequence[EnvSpec],
        config=None,
        seed: int = 0,
        render: bool = True,
        num_workers: int | None = None,
        timeout: float = 300.0,
        max_restarts: int = 3,
    ) -> None:
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self.suite = as_suite(config)  # an EnvConfig: the built-in suite
        self.config, self.seed, self.render, self.timeout, self.max_restarts = (
            self.suite,
            seed,
            render,
            timeout,
            max_restarts,
        )
        self.restarts = 0  # workers restarted so far (logged by callers that care)
        self.window_restarts = 0  # ... since the last reset (the budget counts these)
        workers = max(1, min(num_workers or os.cpu_count() or 1, self.num_envs))
        self._slices = self._split(workers)
        # spawn, not fork: a forked child inherits the parent's GL (EGL) state, which hangs it when
        # the parent has rendered. Scripts that build SubprocEnvs need the usual __main__ guard.
        self._ctx = mp.get_context("spawn")
        self._conns: list = [None] * workers
        self._procs: list = [None] * workers
        self._history: list[list] = [[] for _ in range(workers)]  # per worker: the reset, then the chunks since
        self._episodes: list[int | None] = [None] * workers  # the episode number of each worker's last reset
        for w in range(workers):
            self._start(w)
        for w in range(workers):
            self._recv(w)

    def _split(self, workers: int) -> list[slice]:
        bounds = np.linspace(0, self.num_envs, workers + 1).astype(int)
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def _start(self, w: int) -> None:
        parent, child = self._ctx.Pipe()
        args = (self.specs[self._slices[w]], self.config, self.seed, self.render)
        if getattr(self.suite, "python", ""):  # a suite whose simulator lives in another venv (mosar.envs.foreign)
            proc = ForeignWorker(self.suite.python, child, args)
            proc.start_with(parent)
        else:
            proc = self._ctx.Process(target=_worker, args=(child, *args), daemon=True)
            proc.start()
        child.close()
        self._conns[w], self._procs[w] = parent, proc

    def _recv(self, w: int):
        conn = self._conns[w]
        try:
            if not conn.poll(self.timeout):
                raise WorkerLost(f"env worker {w} was silent for {self.timeout:.0f} s")
            status, payload = conn.recv()
        except (EOFError, OSError, ConnectionError):
            said = self._procs[w].last_output() if hasattr(self._procs[w], "last_output") else ""
            raise WorkerLost(
                f"env worker {w} (pid {self._procs[w].pid}) exited unexpectedly"
                + (f"; its last output: {said}" if said else "")
            ) from None
        if status != "ok":
            raise RuntimeError(f"env worker failed: {payload}")
        return payload

    def _send(self, w: int, message) -> None:
        try:
            self._conns[w].send(message)
        except (BrokenPipeError, OSError, ConnectionError):
            pass  # the reply's absence reports it

    def _restart(self, w: int, why: str) -> None:
        """Replace worker ``w`` by a fresh one in the state it had before its last command."""
        count_restart(self, why)
        print(f"mosar: {why}; restarting it and replaying its {len(self._history[w])} commands", file=sys.stderr)
        proc = self._procs[w]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=5)
        self._start(w)
        self._recv(w)
        for message in self._history[w]:
            self._send(w, message)
            self._recv(w)

    def _call(self, build_message) -> list:
        """Send each worker its command, collect the replies in order; a lost worker is restarted,
        replayed and asked again."""
        messages = [build_message(w, sl) for w, sl in enumerate(self._slices)]
        for w, m in enumerate(messages):
            self._send(w, m)
        replies = []
        for w, m in enumerate(messages):
            while True:
                try:
                    replies.append(self._recv(w))
                    break
                except WorkerLost as lost:
                    self._restart(w, str(lost))
                    self._send(w, m)
            if m[0] == "step":
                self._history[w].append(m)
        return replies

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        """Replace the envs by ``specs`` in the running workers (no process start-up)."""
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._slices = self._split(len(self._conns))
        self._history = [[] for _ in self._conns]  # a worker replaced during the build needs no replay
        self._episodes = [None] * len(self._conns)
        self._call(lambda w, sl: ("build", self.specs[sl]))

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        instr = batch_instructions(instructions, self.num_envs)
        nxt = next_episodes(self._episodes, episode)
        self.window_restarts = 0  # a new batch of episodes: a new restart budget
        replies = self._call(lambda w, sl: ("reset", (instr[sl], nxt[w])))
        self._episodes = nxt
        self._history = [[("reset", (instr[sl], nxt[w]))] for w, sl in enumerate(self._slices)]
        return stack_obs([o for items in replies for o in items])

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        a = check_actions(actions, self.num_envs, self.suite.action_dim)
        replies = self._call(lambda w, sl: ("step", a[sl]))
        return collate([r for items in replies for r in items])

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
                if conn.poll(5):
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


def make_envs(
    specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True, num_workers: int | None = None
) -> EnvBackend:
    """Serial envs for ``num_workers == 0``, worker processes otherwise (default: one per core)."""
    check_tasks(as_suite(config), [s.task for s in specs])  # refuse an unknown task before starting any process
    if num_workers == 0:
        return SerialEnvs(specs, config, seed, render)
    return SubprocEnvs(specs, config, seed, render, num_workers)
