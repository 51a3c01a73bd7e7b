"""The built-in MuJoCo tabletop suite and the env-worker interface.

The scene and task tables import without MuJoCo; the env classes load it on first use (PEP 562), so
configuration modules (``mosar.method.config``) and the CLI's start-up stay light."""

from importlib import import_module

from mosar.envs.render import configure_gl

configure_gl()  # before anything imports mujoco

from mosar.envs.scenes import GOAL_SWAP, OOD_TASKS, SCENES, TASKS, TRAINING_TASKS, TaskSpec, get_task  # noqa: E402

_LAZY = {name: "mosar.envs.tabletop" for name in ("ACTION_DIM", "STATE_DIM", "EnvConfig", "TabletopEnv")}
_LAZY |= {
    name: "mosar.envs.vector"
    for name in ("BatchStep", "EnvBackend", "EnvSpec", "SerialEnvs", "SubprocEnvs", "make_envs")
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mosar.envs' has no attribute {name!r}")


__all__ = [
    "ACTION_DIM",
    "BatchStep",
    "EnvBackend",
    "EnvConfig",
    "EnvSpec",
    "GOAL_SWAP",
    "OOD_TASKS",
    "SCENES",
    "STATE_DIM",
    "SerialEnvs",
    "SubprocEnvs",
    "TASKS",
    "TRAINING_TASKS",
    "TabletopEnv",
    "TaskSpec",
    "get_task",
    "make_envs",
]
