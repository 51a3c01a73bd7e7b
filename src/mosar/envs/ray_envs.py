"""``RayEnvs``: the env-worker interface (``EnvBackend``) on Ray actors, so rollouts can use the CPUs
of several machines (optional extra ``[ray]``). Each actor owns a contiguous block of envs, exactly
as a ``SubprocEnvs`` worker does, so the same seeds give the same layouts and results.

    ray start --head                                  # on the head machine
    ray start --address HEAD_IP:6379                  # on every other machine
    mosar train --env-backend ray --ray-address auto ...

``address``: ``auto`` joins a running cluster, ``HOST:PORT`` a given one, ``local`` (or empty) starts a
private Ray on this machine.

A lost actor (its process or its machine died, or it was silent past ``timeout``) is replaced by a
fresh one that is reset to the same episode and replayed through the chunks it had executed, then
asked again — as ``SubprocEnvs`` does with its workers — so a run goes on with the results it would
have had; after ``max_restarts`` replacements the run stops with the reason."""

from __future__ import annotations

import os
import sys
from typing import Sequence

import numpy as np

from mosar.envs.suite import as_suite
from mosar.envs.vector import (
    BatchStep,
    EnvSpec,
    check_actions,
    collate,
    EnvGroup,
    batch_instructions,
    count_restart,
    next_episodes,
    stack_obs,
)


class _EnvActor:
    """One block of envs inside a Ray actor (the body of a ``SubprocEnvs`` worker)."""

    def __init__(self, specs, config, seed, render) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self.group = EnvGroup(specs, config, seed, render)

    def ping(self) -> int:
        return len(self.group.envs)

    def rebuild(self, specs, config, seed, render) -> None:
        self.group.close()
        self.group = EnvGroup(specs, config, seed, render)

    def reset(self, instructions, episode):
        return self.group.reset(instructions, episode)

    def step_chunk(self, actions):
        return self.group.step_chunk(actions)

    def close(self) -> None:
        self.group.close()


def connect(address: str = "local", num_cpus: int | None = None) -> None:
    """``ray.init`` once per process: join ``auto`` / ``HOST:PORT`` or start a private local Ray."""
    import ray

    if ray.is_initialized():
        return
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    if address in ("", "local"):
        ray.init(num_cpus=num_cpus or os.cpu_count(), **kw)
    else:
        ray.init(address=address, **kw)


class RayEnvs:
    """Envs over ``num_workers`` Ray actors (default: one per CPU the cluster has, at most one per env)."""

    def __init__(
        self,
        specs: Sequence[EnvSpec],
        config=None,
        seed: int = 0,
        render: bool = True,
        num_workers: int | None = None,
        address: str = "local",
        cpus_per_actor: float = 1.0,
        timeout: float = 300.0,
        max_restarts: int = 3,
    ) -> None:
        self.suite = as_suite(config)  # an EnvConfig: the built-in suite
        if getattr(self.suite, "python", ""):
            raise ValueError(f"suite {self.suite.name!r} runs in its own interpreter: use --env-backend subproc")
        import ray

        connect(address)
        self._ray = ray
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._args = (self.suite, seed, render)
        self.timeout, self.max_restarts, self.restarts, self.window_restarts = timeout, max_restarts, 0, 0
        total = int(ray.cluster_resources().get("CPU", 1))
        workers = max(1, min(num_workers or total, self.num_envs))
        self._slices = self._split(workers)
        self._actor_cls = ray.remote(num_cpus=min(cpus_per_actor, total / workers))(_EnvActor)
        self._actors = [self._actor_cls.remote(self.specs[sl], *self._args) for sl in self._slices]
        self._history: list[list] = [[] for _ in self._actors]  # per actor: the reset, then the chunks since
        self._episodes: list[int | None] = [None] * len(self._actors)
        ray.get([a.ping.remote() for a in self._actors])  # construction errors surface here

    def _split(self, workers: int) -> list[slice]:
        bounds = np.linspace(0, self.num_envs, workers + 1).astype(int)
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def _restart(self, i: int, why: str) -> None:
        """Replace actor ``i`` by a fresh one in the state it had before its last call."""
        count_restart(self, why)
        print(f"mosar: {why}; restarting it and replaying its {len(self._history[i])} calls", file=sys.stderr)
        try:
            self._ray.kill(self._actors[i])
        except Exception:  # noqa: BLE001 -- it may be gone already
            pass
        self._actors[i] = self._actor_cls.remote(self.specs[self._slices[i]], *self._args)
        for method, args in self._history[i]:
            self._ray.get(getattr(self._actors[i], method).remote(*args), timeout=self.timeout)

    def _call(self, method: str, args_for) -> list:
        """``method(*args_for(i, slice))`` on every actor, replies in order; a lost actor is replaced,
        replayed and asked again."""
        lost = (self._ray.exceptions.RayActorError, self._ray.exceptions.GetTimeoutError)
        calls = [args_for(i, sl) for i, sl in enumerate(self._slices)]
        refs = [getattr(a, method).remote(*args) for a, args in zip(self._actors, calls)]
        out = []
        for i, (ref, args) in enumerate(zip(refs, calls)):
            while True:
                try:
                    out.append(self._ray.get(ref, timeout=self.timeout))
                    break
                except lost as err:
                    self._restart(i, f"env actor {i} lost ({type(err).__name__})")
                    ref = getattr(self._actors[i], method).remote(*args)
            if method == "step_chunk":
                self._history[i].append((method, args))
        return out

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._slices = self._split(len(self._actors))
        self._history = [[] for _ in self._actors]  # a replacement made during the build needs no replay
        self._episodes = [None] * len(self._actors)
        self._call("rebuild", lambda i, sl: (self.specs[sl], *self._args))

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        instr = batch_instructions(instructions, self.num_envs)
        self.window_restarts = 0  # a new batch of episodes: a new restart budget
        nxt = next_episodes(self._episodes, episode)
        parts = self._call("reset", lambda i, sl: (instr[sl], nxt[i]))
        self._episodes = nxt
        self._history = [[("reset", (instr[sl], nxt[i]))] for i, sl in enumerate(self._slices)]
        return stack_obs([o for items in parts for o in items])

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        a = check_actions(actions, self.num_envs, self.suite.action_dim)
        parts = self._call("step_chunk", lambda i, sl: (a[sl],))
        return collate([r for items in parts for r in items])

    def close(self) -> None:
        for a in self._actors:
            try:
                self._ray.get(a.close.remote(), timeout=30)
                self._ray.kill(a)
            except Exception:  # noqa: BLE001 -- best effort on shutdown
                pass
        self._actors = []
