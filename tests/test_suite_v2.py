"""Suites v2 and v3 on real MuJoCo: the assisted grasp (weld) engages only when the command squeezes an
object both pads touch (v2: below its width; v3: closer than the pads are), holds it at the relative pose it had, counts as not released, and lets go when the
command opens; v1 keeps friction grasps; checkpoints record the suite they act in."""

import json

import numpy as np
import pytest

from mosar.envs.expert import ScriptedExpert, run_expert_episode
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import EnvConfig, TabletopEnv, env_config_for, grip_for_opening
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import load_policy, save_policy
from mosar.pretrain import ChunkDataset, apply_drift, batch_prompts, merge_demos, sloppy_drift

TASK = "SauceBottlesCrate"


def _run_until(env, expert, phase, limit=80):
    for _ in range(limit):
        _, _, term, trunc, _ = env.step(expert.act())
        if expert.phase == phase or term or trunc:
            return
    raise AssertionError(f"the expert never reached {phase!r} (at {expert.phase!r})")


def test_the_weld_engages_at_the_grasp_keeps_the_relative_pose_and_releases_when_the_command_opens():
    env = TabletopEnv(TASK, EnvConfig(suite="v2"), seed=1000, env_index=0, render=False)
    env.reset()
    expert = ScriptedExpert(env)
    _run_until(env, expert, "close")
    assert env.attached is None, "no weld before the fingers squeeze"
    before = env.object_position("bbq_sauce")
    _run_until(env, expert, "lift")
    assert env.attached == "bbq_sauce" and all(env.pads_touching("bbq_sauce"))
    # engaged at the current relative pose, not the compile-time one: the bottle did not jump
    assert np.abs(env.object_position("bbq_sauce") - before).max() < 0.005
    _run_until(env, expert, "carry")
    assert env.object_position("bbq_sauce")[2] > 0.1, "the weld carries the bottle"
    finger, _, _ = env.contacts("bbq_sauce")
    assert finger, "a welded object is held, never 'released' for the success predicates"
    _run_until(env, expert, "retreat", limit=120)
    assert env.attached is None and env.succeeded, "the opening command lets go, and the bottle is in the crate"


def test_no_weld_without_both_pads_on_the_object_and_none_in_v1():
    env = TabletopEnv(TASK, EnvConfig(suite="v2"), seed=1000, env_index=0, render=False)
    env.reset()
    for _ in range(8):  # squeeze in the air at the home pose
        env.step(np.array([0.0, 0.0, 0.5, 0.0, 1.0]))
    assert env.attached is None
    v1 = TabletopEnv(TASK, EnvConfig(suite="v1"), seed=1000, env_index=0, render=False)
    assert v1.config.grasp == "friction" and v1.config.physics_hz == 240 and v1.model.neq == 0
    assert env.config.physics_hz == 60 and env.model.neq == sum(o.movable for o in env.scene.objects)


def test_the_weld_waits_for_the_closing_command_to_be_held():
    env = TabletopEnv(TASK, EnvConfig(suite="v2", assist_close_steps=50), seed=1000, env_index=0, render=False)
    env.reset()
    expert = ScriptedExpert(env)
    _run_until(env, expert, "lift")
    assert env.attached is None, "assist_close_steps not reached: no weld yet"


def _steps_to_weld(suite: str, task: str, **kw) -> int:
    env = TabletopEnv(task, EnvConfig(suite=suite, **kw), seed=1000, env_index=0, render=False)
    env.reset()
    expert = ScriptedExpert(env)
    _run_until(env, expert, "close")
    for n in range(1, 40):
        env.step(expert.act())
        if env.attached:
            return n
    raise AssertionError(f"no weld on {suite}")


def test_v3_engages_while_the_gripper_closes_v2_once_the_command_passed_the_width():
    """v3's rule (OmniGibson's): both pads touch while the command drives them closer, one step; v2
    waits until the command has been below the object's width for two steps. A bowl's flared wall meets
    the pads wider than its grasp width: on v2 the pads squeeze it on for steps before the weld."""
    bowl = "BowlStackingLeftOnRight"
    v2, v3 = _steps_to_weld("v2", bowl), _steps_to_weld("v3", bowl)
    v3_width = _steps_to_weld("v3", bowl, engage="width")  # v3 with the rule ignored: only the step count differs
    assert v3 < v3_width and v3 < v2, (v3, v3_width, v2)
    env = TabletopEnv(TASK, EnvConfig(suite="v3"), seed=1000, env_index=0, render=False)
    assert env.config.engage == "closing" and env.config.assist_close_steps == 1
    env.reset()
    for _ in range(3):  # a constant open command: not closing
        env.step(np.array([0.0, 0.0, 0.5, 0.0, -1.0]))
    assert env._squeeze["bbq_sauce"] == 0
    for _ in range(4):  # closing in the air: the pads follow the command, nothing blocks them, nothing counts
        env.step(np.array([0.0, 0.0, 0.5, 0.0, 1.0]))
        assert env._squeeze["bbq_sauce"] == 0 and env.attached is None
    # pads on the bottle (the weld held back): a command that does not drive them >= 2 mm closer does not count
    env = TabletopEnv(TASK, EnvConfig(suite="v3", assist_close_steps=50), seed=1000, env_index=0, render=False)
    env.reset()
    expert = ScriptedExpert(env)
    _run_until(env, expert, "lift")
    a = expert.act().copy()
    for opening, counts in [(0.0405, None)] + [(0.0405, False)] * 2 + [(0.030, None), (0.030, True)]:
        a[4] = grip_for_opening(opening)  # the bottle holds the pads at ~4.1 cm
        env.step(a)
        assert all(env.pads_touching("bbq_sauce"))
        if counts is not None:
            assert (env._squeeze["bbq_sauce"] > 0) == counts, (opening, env._squeeze, env.finger_opening())
    with pytest.raises(ValueError, match="unknown assisted-grasp rule 'suction'"):
        EnvConfig(engage="suction")


@pytest.mark.parametrize("suite", ["v2", "v3"])
@pytest.mark.parametrize("task", list(TASKS))
def test_the_expert_succeeds_on_v2_and_v3(task, suite):
    env = TabletopEnv(task, EnvConfig(suite=suite), seed=12, env_index=3, render=False)
    assert sum(run_expert_episode(env)[0] for _ in range(2)) == 2


def test_bad_suite_and_grasp_are_refused():
    with pytest.raises(ValueError, match="unknown suite 'v9'"):
        EnvConfig(suite="v9")
    with pytest.raises(ValueError, match="unknown grasp mode 'suction'"):
        EnvConfig(grasp="suction")


def test_a_checkpoint_records_its_suite_and_one_without_it_is_v1(tmp_path):
    pol = BuiltinVLA(
        BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4, suite="v2")
    )
    d = save_policy(tmp_path / "p", pol)
    assert env_config_for(load_policy(d)).suite == "v2"
    on_v3 = env_config_for(load_policy(d), suite="v3")  # calibrate --suite: the same frames, v3's grasp rule
    assert on_v3.suite == "v3" and on_v3.engage == "closing" and on_v3.image_size == 32
    assert env_config_for(load_policy(d), suite="").suite == "v2"
    with pytest.raises(ValueError, match="a suite-v2 policy cannot act in suite v1: its external camera differs"):
        env_config_for(load_policy(d), suite="v1")
    info = json.loads((d / "config.json").read_text())
    del info["config"]["suite"]
    assert BuiltinVLAConfig.from_dict(info["config"]).suite == "v1"


def test_sloppy_frames_never_get_the_specific_instruction_and_the_drift_is_stationary():
    z = lambda n: np.zeros((n, 2, 2, 3), np.uint8)
    demos = {
        "external": z(5),
        "wrist": z(5),
        "state": np.zeros((5, 6), np.float32),
        "action": np.zeros((5, 5), np.float32),
        "lengths": np.array([3, 2]),
        "episode_task": np.array([0, 0]),
        "tried": np.asarray(2),
        "episode_recovery": np.zeros(2, bool),
    }
    slop = {
        "external": z(2),
        "wrist": z(2),
        "state": np.zeros((2, 6), np.float32),
        "action": np.zeros((2, 5), np.float32),
        "lengths": np.array([2]),
        "episode_task": np.array([0]),
        "tried": np.asarray(1),
    }
    ds = ChunkDataset(merge_demos(demos, slop, "episode_sloppy"), 2)
    assert ds.frame_sloppy.tolist() == [False] * 5 + [True] * 2 and not ds.frame_recovery.any()
    prompts = batch_prompts(ds, np.arange(7), np.zeros(7, int), np.ones(7, bool), [("pool",)], ["specific"])
    assert prompts == ["specific"] * 5 + ["pool"] * 2
    rng, d, draws = np.random.default_rng(0), np.zeros(4), []
    for _ in range(20000):
        d = sloppy_drift(d, rng, 0.05, 0.9)
        draws.append(d.copy())
    draws = np.array(draws[100:])
    assert abs(draws.std() - 0.05) < 0.004  # stationary std = std (a missing sqrt(1 - rho^2) gives 0.115)
    lag1 = np.corrcoef(draws[1:, 0], draws[:-1, 0])[0, 1]
    assert abs(lag1 - 0.9) < 0.02
    a = apply_drift(np.array([0.0, 0.0, 0.99, 0.0, 0.5]), np.array([0.1, -0.1, 0.1, 0.1]))
    np.testing.assert_allclose(a, [0.1, -0.1, 1.0, 0.0, 0.8])
