"""Success predicates of the tabletop tasks, evaluated from the simulator state after every
control step. Each requires the object to be *released* (no finger contact)."""

from __future__ import annotations

import math

import numpy as np


def _local_xy(env, point: np.ndarray, frame: str) -> np.ndarray:
    origin = env.object_position(frame)
    yaw = env.object_yaw(frame)
    d = point[:2] - origin[:2]
    c, s = math.cos(-yaw), math.sin(-yaw)
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def in_container(env, obj: str, container: str) -> bool:
    """The object's centre of mass lies inside the container's walls and its base below their top
    (it is in, not hovering above), released."""
    finger, _, _ = env.contacts(obj)
    if finger:
        return False
    com = env.object_com(obj)
    hx, hy = env.spec(container).interior
    lx, ly = _local_xy(env, com, container)
    base_z = env.object_position(container)[2]
    obj_base_z = env.object_position(obj)[2]
    return abs(lx) < hx and abs(ly) < hy and base_z < com[2] and obj_base_z < base_z + env.object_height(container)


def in_bowl(env, obj: str, bowl: str) -> bool:
    """Inside the bowl's rim, resting in it (not on the table), released."""
    finger, table, _ = env.contacts(obj)
    if finger or table:
        return False
    com = env.object_com(obj)
    centre = env.object_position(bowl)
    rim = env.object_footprint(bowl) - 0.004
    return (
        math.hypot(com[0] - centre[0], com[1] - centre[1]) < rim and com[2] < centre[2] + env.object_height(bowl) + 0.03
    )


def on_bowl(env, upper: str, lower: str) -> bool:
    """``upper`` rests on ``lower``: centred on it, above it, touching it, off the table, released."""
    finger, table, others = env.contacts(upper)
    if finger or table or env.body_id(lower) not in others:
        return False
    pu, pl = env.object_position(upper), env.object_position(lower)
    return math.hypot(pu[0] - pl[0], pu[1] - pl[1]) < 0.03 and pu[2] - pl[2] > 0.004


def behind(env, obj: str, ref: str) -> bool:
    """On the table directly behind ``ref`` (further from the robot), released."""
    finger, table, _ = env.contacts(obj)
    if finger or not table:
        return False
    p, r = env.object_com(obj), env.object_position(ref)
    gap = p[1] - r[1]
    return env.object_footprint(ref) < gap < env.object_footprint(ref) + 0.15 and abs(p[0] - r[0]) < 0.07


PREDICATES = {"in_container": in_container, "in_bowl": in_bowl, "on_bowl": on_bowl, "behind": behind}


def goal_success(env, task) -> bool:
    """Whether the scene's current state satisfies ``task``'s goal (any task of the same scene)."""
    goal = task.goal
    pred = PREDICATES[goal.kind]
    return any(pred(env, obj, goal.target) for obj in task.pick)


def task_success(env) -> bool:
    return goal_success(env, env.task)
