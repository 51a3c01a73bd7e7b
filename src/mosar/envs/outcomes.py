"""Why an episode failed, from privileged simulator state (issue 12, part 2).

Every control step records which scene objects the gripper holds (finger contact, off the table);
at the episode's end the outcome is one of:

- ``success``;
- ``wrong_object``: another object of the scene was carried to a goal (another task's goal holds for
  an object this task does not pick), or only objects this task does not pick were ever grasped;
- ``wrong_goal``: an object this task picks ends at another task's goal of the same scene (the
  mustard in the left bin instead of the right one);
- ``never_grasped``: no object this task picks was ever held;
- ``dropped``: it was held, then let go short of the goal;
- ``timeout_holding``: still held when time ran out.

The first two are language failures (what a prompt-robust method can fix); the last three are motor
failures.
"""

from __future__ import annotations

from mosar.envs.scenes import TASKS, TaskSpec
from mosar.envs.success import goal_success

OUTCOMES = ("success", "wrong_object", "wrong_goal", "never_grasped", "dropped", "timeout_holding")
LANGUAGE_FAILURES = ("wrong_object", "wrong_goal")
MOTOR_FAILURES = ("never_grasped", "dropped", "timeout_holding")


def held(env, name: str) -> bool:
    """The object touches a finger and not the table."""
    finger, table, _ = env.contacts(name)
    return finger and not table


class OutcomeTracker:
    """Grasp history of one episode; ``update`` after every control step, ``outcome`` at its end."""

    def __init__(self, task: TaskSpec, object_names: list[str]) -> None:
        self.task = task
        self.objects = [n for n in object_names if n != task.goal.target]
        self.others = [t for t in TASKS.values() if t.scene == task.scene and t.name != task.name]
        self.grasped: set[str] = set()

    def reset(self) -> None:
        self.grasped = set()

    def update(self, env) -> None:
        for name in self.objects:
            if name not in self.grasped and held(env, name):
                self.grasped.add(name)

    def outcome(self, env, success: bool) -> str:
        if success:
            return "success"
        pick = set(self.task.pick)
        for other in self.others:
            if goal_success(env, other):
                return "wrong_goal" if set(other.pick) & pick else "wrong_object"
        if not self.grasped & pick:
            return "wrong_object" if self.grasped else "never_grasped"
        return "timeout_holding" if any(held(env, n) for n in pick) else "dropped"
