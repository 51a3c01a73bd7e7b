"""mosar.diagnostics.bc_fit (benchmarks/bc_fit.py drives it): the base's chunk against the expert's, in
physical units, over the executed steps."""

import numpy as np
import torch

from mosar.diagnostics import bc_fit
from mosar.envs.scenes import TASKS
from mosar.policy.act import policy_actions
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig


def test_fit_measures_the_executed_steps_in_centimetres_against_an_independent_computation():
    torch.manual_seed(0)
    policy = BuiltinVLA(
        BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4, open_loop_steps=2)
    ).eval()
    rng = np.random.default_rng(0)
    n, task = 10, "SauceBottlesCrate"
    demos = {
        "external": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
        "state": rng.normal(size=(n, 6)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
        "lengths": np.array([n]),
        "episode_task": np.array([0]),
    }
    got = bc_fit.fit(policy, demos, [task], frames=n, num_steps=2, seed=3)[task]
    pred = policy_actions(
        policy, demos, [TASKS[task].instructions["specific"]] * n, torch.Generator().manual_seed(3), 2
    )[:, :2]
    expert = np.stack(
        [demos["action"][[min(i, n - 1), min(i + 1, n - 1)]] for i in range(n)]
    )  # the next 2 labels, end-padded
    xy = np.hypot((pred[..., 0] - expert[..., 0]) * 0.36, (pred[..., 1] - expert[..., 1]) * 0.27).mean(
        -1
    )  # workspace half-ranges (m)
    assert got["frames"] == n
    assert abs(got["xy_median"] - np.median(xy)) < 1e-5 and abs(got["xy_p90"] - np.quantile(xy, 0.9)) < 1e-5
    assert abs(got["gripper_wrong"] - (np.sign(pred[..., 4]) != np.sign(expert[..., 4])).mean()) < 1e-9
