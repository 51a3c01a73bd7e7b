"""``RayEnvs``: the env-worker interface (``EnvBackend``) on Ray actors, so rollouts can use the CPUs
of several machines (optional extra ``[ray]``). Each actor owns a contiguous block of envs, exactly
as a ``SubprocEnvs`` worker does, so the same seeds give the same layouts and results.

    ray start --head                                  # on the head machine
    ray start --address HEAD_IP:6379                  # on every other machine
    mosar train --env-backend ray --ray-address auto ...

``address``: ``auto`` joins a running cluster, ``HOST:PORT`` a given one, ``local`` (or empty) starts a
private Ray on this machine."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from mosar.envs.vector import BatchStep, EnvSpec, _check_actions, _collate, _EnvGroup, _instructions, stack_obs


class _EnvActor:
    """One block of envs inside a Ray actor (the body of a ``SubprocEnvs`` worker)."""

    def __init__(self, specs, config, seed, render) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self.group = _EnvGroup(specs, config, seed, render)

    def ping(self) -> int:
        return len(self.group.envs)

    def rebuild(self, specs, config, seed, render) -> None:
        self.group.close()
        self.group = _EnvGroup(specs, config, seed, render)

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

    def __init__(self, specs: Sequence[EnvSpec], config=None, seed: int = 0, render: bool = True,
                 num_workers: int | None = None, address: str = "local", cpus_per_actor: float = 1.0) -> None:
        import ray

        connect(address)
        self._ray = ray
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._args = (config, seed, render)
        total = int(ray.cluster_resources().get("CPU", 1))
        workers = max(1, min(num_workers or total, self.num_envs))
        self._slices = self._split(workers)
        actor = ray.remote(num_cpus=min(cpus_per_actor, total / workers))(_EnvActor)
        self._actors = [actor.remote(self.specs[sl], *self._args) for sl in self._slices]
        ray.get([a.ping.remote() for a in self._actors])  # construction errors surface here

    def _split(self, workers: int) -> list[slice]:
        bounds = np.linspace(0, self.num_envs, workers + 1).astype(int)
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def reconfigure(self, specs: Sequence[EnvSpec]) -> None:
        self.specs = list(specs)
        self.num_envs = len(self.specs)
        self._slices = self._split(len(self._actors))
        self._ray.get([a.rebuild.remote(self.specs[sl], *self._args) for a, sl in zip(self._actors, self._slices)])

    def reset(self, instructions: Sequence[str] | None = None, episode: int | None = None) -> dict:
        instr = _instructions(instructions, self.num_envs)
        parts = self._ray.get([a.reset.remote(instr[sl], episode) for a, sl in zip(self._actors, self._slices)])
        return stack_obs([o for items in parts for o in items])

    def step_chunk(self, actions: np.ndarray) -> BatchStep:
        a = _check_actions(actions, self.num_envs)
        parts = self._ray.get([act.step_chunk.remote(a[sl]) for act, sl in zip(self._actors, self._slices)])
        return _collate([r for items in parts for r in items])

    def close(self) -> None:
        for a in self._actors:
            try:
                self._ray.get(a.close.remote(), timeout=30)
                self._ray.kill(a)
            except Exception:  # noqa: BLE001 -- best effort on shutdown
                pass
        self._actors = []
