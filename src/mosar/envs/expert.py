"""Scripted expert from privileged simulator state: approach, descend, close, lift, carry, lower,
release, retreat. Closed loop (re-plans from the state every control step), so it corrects for
objects nudged during the grasp. It provides the demonstrations for pretraining."""

from __future__ import annotations


import numpy as np

from mosar.envs.tabletop import FINGER_MAX, TabletopEnv, grip_for_opening, normalize_target, wrap_half_pi

CARRY_Z = 0.2  # TCP height while carrying (m)
APPROACH_CLEARANCE = 0.07  # TCP above the grasp height before descending (m)
POS_TOL = 0.006
YAW_TOL = 0.06


class ScriptedExpert:
    """A finite-state expert for one env; ``act()`` returns the next normalised action (5,)."""

    @classmethod
    def resume(cls, env: TabletopEnv, target_object: str | None = None) -> "ScriptedExpert":
        """An expert taking over the env in the state it is in (DAgger's labeller): carrying when it holds
        the object (lifting while still low), approaching otherwise."""
        expert = cls(env, target_object)
        finger, table, _ = env.contacts(expert.obj)
        if finger and not table:
            tcp, obj = env.tcp_position(), env.object_position(expert.obj)
            expert.offset = tcp[:2] - obj[:2]
            expert.phase = "carry" if tcp[2] > CARRY_Z - 0.01 else "lift"
        return expert

    def __init__(self, env: TabletopEnv, target_object: str | None = None, goal=None) -> None:
        self.env = env
        self.obj = target_object or env.task.pick[0]
        self.goal = goal or env.task.goal  # another task's goal makes a deliberately wrong expert (tests)
        self.phase = "approach"
        self.timer = 0
        self.offset = np.zeros(2)  # TCP minus object xy after the grasp
        self.attempts = 0
        self.last_z: float | None = None
        self.release_grip = -1.0

    # ---- geometry of the goal
    def _grasp_yaw(self) -> float:
        spec = self.env.spec(self.obj)
        return (
            wrap_half_pi(self.env.object_yaw(self.obj) + spec.grasp_yaw)
            if spec.grasp_yaw or spec.grasp_width < 0.05
            else wrap_half_pi(self.env.object_yaw(self.obj))
        )

    def _place(self) -> tuple[np.ndarray, float]:
        """(xy where the object's base should go, height of its base above the table at release)."""
        env, goal = self.env, self.goal
        ref = env.object_position(goal.target)
        if goal.kind == "in_container":
            return ref[:2], ref[2] + 0.02
        if goal.kind == "in_bowl":
            return ref[:2], ref[2] + 0.025
        if goal.kind == "on_bowl":
            return ref[:2], ref[2] + 0.014
        if goal.kind == "behind":
            return np.array([ref[0], ref[1] + env.object_footprint(goal.target) + 0.065]), 0.006
        raise ValueError(f"unknown goal kind {goal.kind!r}")

    def act(self) -> np.ndarray:
        env, spec = self.env, self.env.spec(self.obj)
        tcp = env.tcp_position()
        obj = env.object_position(self.obj)
        pre_open = grip_for_opening(min(spec.grasp_width + 0.032, 2 * FINGER_MAX))
        yaw = self._grasp_yaw()
        target = np.array([tcp[0], tcp[1], tcp[2], yaw, pre_open])
        p = self.phase
        if p == "approach":
            target[:3] = [obj[0], obj[1], obj[2] + spec.grasp_z + APPROACH_CLEARANCE]
            if self._near(tcp, target, xy_only=False) and abs(wrap_half_pi(env.hand_yaw() - yaw)) < YAW_TOL:
                self._go("descend")
        elif p == "descend":
            target[:3] = [obj[0], obj[1], obj[2] + spec.grasp_z]
            if abs(tcp[2] - target[2]) < 0.004 or self.timer > 25:
                self._go("close")
        elif p == "close":
            target[:3] = [obj[0], obj[1], obj[2] + spec.grasp_z] if self.timer < 2 else tcp
            target[4] = 1.0
            if self.timer >= 6:
                self.offset = tcp[:2] - obj[:2]
                self._go("lift")
        elif p == "lift":
            target[:3] = [tcp[0], tcp[1], CARRY_Z]
            target[3] = env.hand_yaw()
            target[4] = 1.0
            finger, _, _ = env.contacts(self.obj)
            if not finger and tcp[2] > obj[2] + spec.grasp_z + 0.03:  # lost it: try again
                self._retry()
            elif tcp[2] > CARRY_Z - 0.01:
                self.offset = tcp[:2] - obj[:2]
                self._go("carry")
        elif p in ("carry", "lower"):
            xy, base_z = self._place()
            target[3] = env.hand_yaw()
            target[4] = 1.0
            held_z = tcp[2] - (obj[2] if obj[2] > 0 else 0.0)  # TCP height above the object's base
            target[:2] = xy + self.offset
            finger, _, _ = env.contacts(self.obj)
            if not finger:
                self._retry()
            elif p == "carry":
                target[2] = CARRY_Z
                if np.linalg.norm(tcp[:2] - target[:2]) < POS_TOL:
                    self._go("lower")
            else:
                target[2] = base_z + held_z
                stalled = self.last_z is not None and abs(self.last_z - tcp[2]) < 0.0008 and self.timer > 3
                if abs(tcp[2] - target[2]) < 0.005 or stalled or self.timer > 30:
                    self.release_grip = grip_for_opening(min(env.finger_opening() + 0.03, 2 * FINGER_MAX))
                    self._go("release")
        elif p == "release":
            target[:3] = tcp
            target[3] = env.hand_yaw()
            target[4] = self.release_grip
            if self.timer >= 5:
                self._go("retreat")
        elif p == "retreat":
            target[2] = CARRY_Z
            target[3] = env.hand_yaw()
            target[4] = self.release_grip
        self.last_z = float(tcp[2])
        self.timer += 1
        return np.clip(normalize_target(target), -1.0, 1.0)

    def _near(self, tcp, target, xy_only: bool) -> bool:
        if xy_only:
            return float(np.linalg.norm(tcp[:2] - target[:2])) < POS_TOL
        return float(np.linalg.norm(tcp[:3] - target[:3])) < POS_TOL * 1.5

    def _go(self, phase: str) -> None:
        self.phase = phase
        self.timer = -1

    def _retry(self) -> None:
        self.attempts += 1
        self._go("approach")


def run_expert_episode(
    env: TabletopEnv, render: bool = False, frames: list | None = None, frame_size: int = 128
) -> tuple[bool, int]:
    """Roll out the expert for one episode; returns (success, control steps)."""
    env.reset()
    expert = ScriptedExpert(env)
    while True:
        if frames is not None:
            frames.append(np.concatenate([env.render("external", frame_size), env.render("wrist", frame_size)], axis=1))
        _, _, term, trunc, info = env.step(expert.act(), render=render)
        if term or trunc:
            return bool(info["success"]), int(info["steps"])
