"""A dead or silent env worker is restarted and replayed: the rollout goes on exactly as without it."""

import os
import signal

import numpy as np
import pytest
import torch

from mosar.envs.tabletop import EnvConfig
from mosar.envs.vector import EnvSpec, RestartBudgetExhausted, SubprocEnvs
from mosar.method.config import SMOKE_TRAIN
from mosar.method.trainer import Trainer
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy

SPECS = [EnvSpec("MustardInRightBin", i) for i in range(3)] + [EnvSpec("SauceBottlesCrate", i) for i in range(3)]


def _roll(envs, kill_at=None, how=signal.SIGKILL):
    rng = np.random.default_rng(0)
    out = [envs.reset()["state"]]
    for k in range(4):
        if k == kill_at:
            os.kill(envs._procs[1].pid, how)
        step = envs.step_chunk(rng.uniform(-1, 1, (len(SPECS), 2, 5)))
        out.append(np.concatenate([step.obs["state"], step.obs["external"].reshape(len(SPECS), -1)[:, :64]], axis=1))
    out.append(envs.reset()["state"])  # the next episode too
    return out


def test_a_killed_worker_is_restarted_and_the_rollout_is_unchanged():
    cfg = EnvConfig(image_size=16)
    clean = SubprocEnvs(SPECS, cfg, num_workers=2)
    try:
        expected = _roll(clean)
    finally:
        clean.close()
    hurt = SubprocEnvs(SPECS, cfg, num_workers=2)
    try:
        got = _roll(hurt, kill_at=2)
        assert hurt.restarts == 1
    finally:
        hurt.close()
    for a, b in zip(expected, got):
        np.testing.assert_array_equal(a, b)


def test_a_silent_worker_is_restarted_after_the_timeout():
    envs = SubprocEnvs(SPECS[:2], EnvConfig(image_size=16), num_workers=2, timeout=5)
    try:
        envs.reset()
        os.kill(envs._procs[1].pid, signal.SIGSTOP)  # alive but silent
        step = envs.step_chunk(np.zeros((2, 2, 5)))
        assert envs.restarts == 1 and step.executed.tolist() == [2, 2]
    finally:
        envs.close()


def test_training_survives_a_killed_worker_with_the_same_metrics(tmp_path):
    torch.manual_seed(0)
    base = str(
        save_policy(
            tmp_path / "base",
            BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)),
        )
    )

    def run(out, kill):
        tr = Trainer(
            SMOKE_TRAIN.override(checkpoint=base, out=str(tmp_path / out), threads=1, workers=2), progress=False
        )
        calls = {"n": 0}
        step = tr.envs.step_chunk

        def step_and_maybe_kill(actions):
            calls["n"] += 1
            if kill and calls["n"] == 3:
                os.kill(tr.envs._procs[0].pid, signal.SIGKILL)
            return step(actions)

        tr.envs.step_chunk = step_and_maybe_kill
        try:
            return tr.run(), tr.envs.restarts
        finally:
            tr.close()

    clean, _ = run("clean", False)
    hurt, restarts = run("hurt", True)
    assert restarts == 1
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("time/")}  # noqa: E731
    assert [strip(m) for m in hurt] == [strip(m) for m in clean]


def test_the_restart_budget_is_per_batch_of_episodes_not_per_run():
    """max_restarts counts restarts between two resets: crashes spread over many batches never stop
    a run; more than max_restarts within one batch stop it with RestartBudgetExhausted."""
    envs = SubprocEnvs(SPECS[:2], EnvConfig(image_size=16), num_workers=2, max_restarts=1)
    try:
        for _ in range(3):  # one crash per batch, three batches: three restarts, budget 1 per batch
            envs.reset()
            os.kill(envs._procs[1].pid, signal.SIGKILL)
            envs.step_chunk(np.zeros((2, 2, 5)))
        assert envs.restarts == 3
        envs.reset()
        os.kill(envs._procs[1].pid, signal.SIGKILL)
        envs.step_chunk(np.zeros((2, 2, 5)))
        os.kill(envs._procs[1].pid, signal.SIGKILL)
        with pytest.raises(RestartBudgetExhausted, match="gave up after 1 restarts within one batch"):
            envs.step_chunk(np.zeros((2, 2, 5)))
    finally:
        envs.close()
