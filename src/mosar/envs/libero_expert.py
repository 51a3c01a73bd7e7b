"""A scripted expert for LIBERO's pick-and-place tasks (libero_object) from privileged simulator state.

It runs in the LIBERO interpreter (``mosar.envs.libero``'s worker side) on a ``LiberoEnv``: the object of interest
and its container come from the task (``obj_of_interest``), their extents from the object's collision geoms
(world-frame bounding box), so nothing is tuned per object. Phases: above the object, the gripper turned across the
object's short horizontal side; down to the grasp height (the middle of a low object, 3 cm under the top of a tall
one), the fingers open only as wide as the object needs; close; lift; over the container; lower; open. Actions are OSC deltas, ``clip(k (target - eef), -1, 1)``.

``python -m mosar.envs.libero_expert --benchmark libero_object --states 50`` (in .venv-libero, with the package on
its path; ``benchmarks/libero_expert.py`` does that from the project's venv) prints its success per task over the
stored initial states.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from mosar.envs.libero import libero_observation

GAIN = 20.0  # OSC input per metre of error: 1 (the controller's 5 cm a step at most) at 5 cm
YAW_GAIN = 2.0
OPEN, CLOSED = -1.0, 1.0
HOVER = 0.10  # above the object's top before descending
CARRY_Z = 0.30  # height of the carry
TALL = 0.06  # an object taller than this is grasped 3 cm under its top
MAX_OPENING = 0.08  # the Panda's fingers
PALM = 0.04  # a neighbour whose top is this far above the grasp point can meet the hand
HAND_REACH = 0.09  # ... when it is within this of the object along the closing direction (the Panda hand is wide)
HAND_THICK = 0.035  # half the hand's thickness across the closing direction


def _model(env):
    inner = env.env.env if hasattr(env.env, "env") else env.env
    return inner, inner.sim.model._model, inner.sim.data._data


def object_box(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World-frame (low, high) corners of the collision geoms of object ``name`` (its root body and children)."""
    import mujoco

    inner, m, d = _model(env)
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, inner.objects_dict[name].root_body)
    bodies = {root} | {b for b in range(m.nbody) if m.body_parentid[b] == root}
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in bodies or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        pts = d.geom_xpos[g] + (c + corners * h) @ d.geom_xmat[g].reshape(3, 3).T
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    return lo, hi


def closing_axis(env) -> np.ndarray:
    """The unit horizontal direction from one finger pad to the other (the direction the gripper closes along)."""
    import mujoco

    _, m, d = _model(env)
    pads = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"gripper0_{s}finger") for s in ("left", "right")]
    v = (d.xpos[pads[1]] - d.xpos[pads[0]])[:2]
    return v / max(float(np.linalg.norm(v)), 1e-9)


def wrap(angle: float) -> float:
    """An angle in [-pi/2, pi/2): a parallel gripper is the same turned by pi."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def grasp_plan(env, obj: str, container: str) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Where to grasp ``obj``: across its shorter horizontal side (the closing direction), 3 cm under the top of a
    tall object or at the middle of a low one, and, where a tall neighbour stands near along the closing direction
    (the hand is wide there), moved along the object's long side and off the neighbour so the hand passes beside it.
    Returns the point, the fingers' opening, the object's height and the closing direction."""
    lo, hi = object_box(env, obj)
    size = hi - lo
    k, j = (0, 1) if size[0] <= size[1] else (1, 0)  # k: closing (short side), j: the long side
    axis = np.eye(2)[k]
    short = float(size[k])
    opening = min(short + 0.03, MAX_OPENING)
    point = (lo + hi) / 2
    point[2] = hi[2] - 0.03 if size[2] > TALL else point[2]
    inner, _, _ = _model(env)
    near = []  # tall neighbours within the hand's reach along the closing direction: their span along the long side
    for other in inner.objects_dict:
        if other in (obj, container):
            continue
        o_lo, o_hi = object_box(env, other)
        gap = max(o_lo[k] - hi[k], lo[k] - o_hi[k])
        if o_hi[2] > point[2] + PALM and gap < HAND_REACH:
            near.append((o_lo[j], o_hi[j], 1.0 if o_lo[k] >= hi[k] else -1.0))
    if near:
        room = max(0.0, size[j] / 2 - 0.015)
        candidates = point[j] + np.linspace(-room, room, 9)

        def overlap(c: float) -> float:
            return sum(max(0.0, min(c + HAND_THICK, b) - max(c - HAND_THICK, a)) for a, b, _ in near)

        point[j] = min(candidates, key=lambda c: (round(overlap(c), 4), abs(c - point[j])))
        side = sum(d for *_, d in near)  # and off them along the closing direction, as far as the opening allows
        point[k] -= np.sign(side) * max(0.0, (opening - short) / 2 - 0.004)
    return point, opening, float(size[2]), axis


def expert_episode(env, limit: int = 280, frames: list | None = None) -> tuple[bool, int]:
    """Run the expert on a reset ``LiberoEnv`` (its ``env`` the LIBERO env); (success, control steps). ``frames``:
    each step's external | wrist view appended (the env built with cameras)."""
    inner, _, _ = _model(env)
    obj, container = inner.obj_of_interest[:2]
    raw = env.last_raw
    point, width, height, axis = grasp_plan(env, obj, container)
    _, o_hi = object_box(env, obj)
    phase, t_phase, steps = 0, 0, 0
    while steps < limit:
        eef = raw["robot0_eef_pos"]
        c_lo, c_hi = object_box(env, container)
        goal = (c_lo + c_hi) / 2
        now = closing_axis(env)
        rot = float(np.clip(YAW_GAIN * wrap(math.atan2(axis[1], axis[0]) - math.atan2(now[1], now[0])), -1, 1))
        opening = float(raw["robot0_gripper_qpos"][0] - raw["robot0_gripper_qpos"][1])
        pre = OPEN if opening < width - 0.004 else (CLOSED if opening > width + 0.004 else 0.0)
        if phase == 0:  # above the object, turning, the fingers as wide as it needs
            target, grip = np.array([point[0], point[1], o_hi[2] + HOVER]), pre
            done = np.linalg.norm(target - eef) < 0.015 and abs(rot) < 0.1
        elif phase == 1:  # down to the grasp height
            target, grip = point.copy(), pre
            done = abs(target[2] - eef[2]) < 0.006 or t_phase > 60
        elif phase == 2:  # close
            target, grip, done = eef.copy(), CLOSED, t_phase > 12
        elif phase == 3:  # lift
            target, grip = np.array([eef[0], eef[1], CARRY_Z]), CLOSED
            done = eef[2] > CARRY_Z - 0.03
        elif phase == 4:  # over the container
            target, grip = np.array([goal[0], goal[1], CARRY_Z]), CLOSED
            done = np.linalg.norm(target[:2] - eef[:2]) < 0.02 or t_phase > 80
        else:  # lower, then open
            target = np.array([goal[0], goal[1], c_hi[2] + height / 2 + 0.03])
            grip, done = (CLOSED if t_phase < 20 else OPEN), False
        action = np.zeros(7)
        action[:3] = np.clip(GAIN * (target - eef), -1, 1)
        action[5] = rot if phase < 2 else 0.0
        action[6] = grip
        if done:
            phase, t_phase = phase + 1, 0
        raw, _, success, _ = inner_step(env, action)
        if frames is not None:
            view = libero_observation(raw, "", True)
            frames.append(np.concatenate([view["external"], view["wrist"]], axis=1))
        steps += 1
        t_phase += 1
        if success:
            return True, steps
    return False, steps


def inner_step(env, action):
    raw, reward, done, info = env.env.step(action)
    env.last_raw = raw
    return raw, reward, bool(done), info


def main() -> None:  # pragma: no cover - runs in the LIBERO interpreter
    from libero.libero import benchmark

    from mosar.envs.libero import LiberoEnv  # lazy: main only (the module's functions take an env)

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--benchmark", default="libero_object")
    p.add_argument("--states", type=int, default=50, help="stored initial states per task (from the first)")
    p.add_argument("--tasks", type=int, nargs="*", default=None, help="task indices (default: all)")
    p.add_argument("--limit", type=int, default=280)
    p.add_argument("--record", default="", help="one episode's frames to this .npz (task --tasks[0], --env-index)")
    p.add_argument("--env-index", type=int, default=0)
    p.add_argument("--size", type=int, default=160, help="--record: camera size (pixels)")
    a = p.parse_args()
    reg = benchmark.get_benchmark_dict()[a.benchmark]()
    if a.record:
        name = reg.get_task((a.tasks or [0])[0]).name
        env = LiberoEnv(a.benchmark, name, 0, a.env_index, a.size, a.limit, render=True)
        env.reset()
        frames: list = []
        success, steps = expert_episode(env, a.limit, frames)
        env.close()
        np.savez_compressed(a.record, frames=np.stack(frames), success=success, steps=steps)
        print("MOSAR-EXPERT" + json.dumps({"task": name, "success": bool(success), "steps": int(steps)}))
        return
    out = {}
    t0 = time.perf_counter()
    for i in a.tasks if a.tasks is not None else range(reg.n_tasks):
        name = reg.get_task(i).name
        wins = []
        env = LiberoEnv(a.benchmark, name, seed=0, env_index=0, image_size=64, time_limit=a.limit, render=False)
        for k in range(a.states):
            env.init_state = env.states[k % len(env.states)]  # the layout of env index k
            env.reset()
            wins.append(expert_episode(env, a.limit)[0])
        env.close()
        out[name] = {
            "successes": int(sum(wins)),
            "episodes": len(wins),
            "failed_states": [k for k, w in enumerate(wins) if not w],
        }
        print(f"{name:70s} {sum(wins):3d}/{len(wins)}", flush=True)
    total = sum(v["successes"] for v in out.values())
    n = sum(v["episodes"] for v in out.values())
    print(f"total {total}/{n} ({100 * total / max(n, 1):.1f} %), {time.perf_counter() - t0:.0f} s")
    print("MOSAR-EXPERT" + json.dumps(out))


if __name__ == "__main__":  # pragma: no cover
    main()
