"""How well a base fits the expert where the expert (or the policy) went: the error of the executed part of the
base's deterministic chunk against the expert's, per task, in physical units (x-y and z in metres), as the
unexplained share of the expert actions' spread, and as the share of wrong-signed gripper commands. Driven by
``benchmarks/bc_fit.py``."""

from __future__ import annotations

import numpy as np
import torch

from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import WORKSPACE_HIGH, WORKSPACE_LOW
from mosar.policy.act import executed_steps, policy_actions
from mosar.pretrain import ChunkDataset


HALF_RANGE = (WORKSPACE_HIGH - WORKSPACE_LOW) / 2  # metres (x, y, z) and radians (yaw) per normalised unit


def fit(policy, demos: dict, tasks: list[str], frames: int, num_steps: int, seed: int) -> dict[str, dict]:
    """Per task, over the executed chunk steps: x-y target error (m; median, 90th percentile), z error (median),
    1 - R^2 over x, y, z and yaw, and the share of steps whose gripper command has the wrong sign."""
    ds = ChunkDataset(demos, policy.chunk_horizon)
    k = executed_steps(policy)
    rng = np.random.default_rng(seed)
    out = {}
    for ti, task in enumerate(tasks):
        rows = np.flatnonzero(ds.frame_task == ti)
        if not len(rows):
            continue
        idx = np.sort(rng.choice(rows, size=min(frames, len(rows)), replace=False))
        expert = ds.chunk(idx)[:, :k]
        pred = np.concatenate(
            [
                policy_actions(
                    policy,
                    {c: demos[c][part] for c in ("external", "wrist", "state")},
                    [TASKS[task].instructions["specific"]] * len(part),
                    torch.Generator().manual_seed(seed),
                    num_steps,
                )[:, :k]
                for part in np.array_split(idx, max(1, len(idx) // 64))
            ]
        )
        err = pred[..., :4] - expert[..., :4]
        spread = expert[..., :4].reshape(-1, 4).var(0).sum()
        metres = err[..., :3] * HALF_RANGE[:3]  # normalised -> physical target error
        xy = np.linalg.norm(metres[..., :2], axis=-1).mean(-1)  # per frame, over the executed steps
        out[task] = {
            "frames": len(idx),
            "unexplained": float((err**2).reshape(-1, 4).mean(0).sum() / spread),
            "xy_median": float(np.median(xy)),
            "xy_p90": float(np.quantile(xy, 0.9)),
            "z_median": float(np.median(np.abs(metres[..., 2]).mean(-1))),
            "gripper_wrong": float((np.sign(pred[..., 4]) != np.sign(expert[..., 4])).mean()),
        }
    return out
