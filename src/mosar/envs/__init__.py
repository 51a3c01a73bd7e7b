"""The built-in MuJoCo tabletop suite and the env-worker interface."""

from mosar.envs.render import configure_gl

configure_gl()  # before anything imports mujoco

from mosar.envs.scenes import GOAL_SWAP, OOD_TASKS, SCENES, TASKS, TRAINING_TASKS, TaskSpec, get_task  # noqa: E402
from mosar.envs.tabletop import ACTION_DIM, STATE_DIM, EnvConfig, TabletopEnv  # noqa: E402
from mosar.envs.vector import BatchStep, EnvBackend, EnvSpec, SerialEnvs, SubprocEnvs, make_envs  # noqa: E402

__all__ = [
    "ACTION_DIM", "BatchStep", "EnvBackend", "EnvConfig", "EnvSpec", "GOAL_SWAP", "OOD_TASKS", "SCENES", "STATE_DIM",
    "SerialEnvs", "SubprocEnvs", "TASKS", "TRAINING_TASKS", "TabletopEnv", "TaskSpec", "get_task", "make_envs",
]
