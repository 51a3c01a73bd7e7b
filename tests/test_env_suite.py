"""The env-suite seam (mosar.envs.suite): the built-in suite behind it unchanged, another suite through the trainer."""

from dataclasses import replace

import numpy as np
import pytest

from mosar.envs.reach import GOALS, ReachEnv, ReachSuite
from mosar.envs.suite import Suite, SuiteEnv, TabletopSuite, as_suite, get_suite
from mosar.envs.tabletop import EnvConfig, TabletopEnv
from mosar.envs.vector import EnvSpec, SerialEnvs, SubprocEnvs, make_envs
from mosar.eval.calibrate import calibrate
from mosar.eval.run import evaluate
from mosar.eval.summary import read_episodes
from mosar.method.config import SMOKE_TRAIN


def test_the_builtin_suite_through_the_seam_runs_the_episodes_the_env_runs():
    cfg = EnvConfig(image_size=32, time_limit=24)
    spec = EnvSpec("MustardInRightBin", 2, distractors=True, seed=4)
    direct = TabletopEnv("MustardInRightBin", cfg, seed=4, env_index=2, distractors=True)
    backend = SerialEnvs([spec], TabletopSuite(cfg), seed=0)
    a, b = direct.reset("pick the mustard", episode=1), backend.reset(["pick the mustard"], episode=1)
    acts = np.random.default_rng(0).uniform(-1, 1, size=(3, 1, 8, 5))
    for c in range(3):
        a = direct.step_chunk(acts[c, 0])[0]
        b = backend.step_chunk(acts[c]).obs
    for k in ("external", "wrist", "state"):
        np.testing.assert_array_equal(a[k], b[k][0])
    backend.close()


def test_suites_are_named_and_bad_names_refused():
    assert isinstance(get_suite("tabletop"), Suite) and get_suite("tabletop").task("SauceBottlesCrate").prompts
    assert get_suite("tabletop").task("RubiksCubeOrBanana").prompts is None  # an OOD task has no pools
    reach = get_suite("mosar.envs.reach:suite", EnvConfig(image_size=32, time_limit=20))
    assert isinstance(reach, ReachSuite) and reach.image_size == 32 and reach.time_limit == 20
    assert isinstance(as_suite(None), TabletopSuite) and as_suite(reach) is reach
    with pytest.raises(ValueError, match="unknown env suite 'libero'"):
        get_suite("libero")
    with pytest.raises(ValueError, match="cannot load 'nope'"):
        get_suite("mosar.envs.reach:nope")
    with pytest.raises(TypeError, match="not an env suite: it lacks name"):
        as_suite(object())
    with pytest.raises(ValueError, match="unknown task 'Nope'; known tasks: ReachRed, ReachBlue"):
        make_envs([EnvSpec("Nope", 0)], reach, num_workers=0)


def test_the_reach_env_succeeds_only_at_its_goal():
    env = ReachEnv("ReachRed", seed=0, env_index=0, image_size=32, time_limit=40, render=True)
    assert isinstance(env, SuiteEnv)
    obs = env.reset()
    assert obs["external"].shape == (32, 32, 3) and obs["state"].shape == (6,)
    assert obs["instruction"] == "reach the red square"
    blue = np.tile(2 * np.array(GOALS["ReachBlue"]) - 1, (40, 1))
    _, _, term, trunc, info = env.step_chunk(np.pad(blue, ((0, 0), (0, 3))))
    assert not term and trunc and not info["success"] and env.outcome == "never_grasped"
    env.reset()
    red = np.tile(2 * np.array(GOALS["ReachRed"]) - 1, (40, 1))
    _, r, term, _, info = env.step_chunk(np.pad(red, ((0, 0), (0, 3))))
    assert term and r == 1.0 and info["success"] and info["executed"] < 40 and env.outcome == "success"


def test_an_env_suite_travels_to_worker_processes():
    reach = ReachSuite(image_size=16, time_limit=8)
    specs = [EnvSpec("ReachRed", 0), EnvSpec("ReachBlue", 1)]
    serial, sub = SerialEnvs(specs, reach, seed=3), SubprocEnvs(specs, reach, seed=3, num_workers=2)
    try:
        for k in ("external", "state"):
            np.testing.assert_array_equal(serial.reset(episode=0)[k], sub.reset(episode=0)[k])
        acts = np.zeros((2, 4, 5))
        a, b = serial.step_chunk(acts), sub.step_chunk(acts)
        np.testing.assert_array_equal(a.obs["state"], b.obs["state"])
        assert list(a.executed) == list(b.executed) == [4, 4]
    finally:
        serial.close()
        sub.close()


def test_the_trainer_trains_on_another_suite(make):
    """One iteration of MOSAR and of GRPO on the reach suite: its tasks, teacher prompt and prompt pools."""
    for method in ("mosar", "grpo"):
        tr = make(method=method, env_suite="mosar.envs.reach:suite", tasks=("ReachRed", "ReachBlue"), workers=0)
        assert tr.teacher_prompts == ["move the point onto the red square", "move the point onto the blue square"]
        assert isinstance(tr.suite, ReachSuite) and tr.suite.image_size == tr.policy.cfg.image_size
        metrics = tr.iteration_step()
        assert "ReachRed/w" in metrics and np.isfinite(metrics["success"])
        prompts = {o for o in tr.envs.reset()["instruction"]}
        pool = {p.text for t in ("ReachRed", "ReachBlue") for p in tr.suite.task(t).prompts.train}
        assert prompts <= pool | set(tr.teacher_prompts)  # the iteration's prompts came from the suite's pools


def test_a_config_names_its_suite_tasks():
    with pytest.raises(ValueError, match="unknown task 'ReachRed'"):
        replace(SMOKE_TRAIN, tasks=("ReachRed",))  # the built-in suite has no such task
    with pytest.raises(ValueError, match="unknown env suite"):
        replace(SMOKE_TRAIN, env_suite="reach")
    with pytest.raises(ValueError, match="no training prompts"):
        replace(SMOKE_TRAIN, tasks=("RubiksCubeOrBanana",))  # an OOD task has no pool to train on
    assert replace(SMOKE_TRAIN, env_suite="mosar.envs.reach:suite", tasks=("ReachBlue",)).tasks == ("ReachBlue",)


def test_evaluation_and_calibration_run_on_another_suite(tiny_base, tmp_path):
    """The paper's protocols over the reach suite's tasks and prompt pools; a protocol it cannot serve is refused
    before any episode."""
    reach = "mosar.envs.reach:suite"
    summary = evaluate(
        tiny_base,
        ["trained", "unseen", "teacher"],
        str(tmp_path / "e"),
        trials=2,
        reps=1,
        seeds=(7,),
        workers=0,
        progress=False,
        env_suite=reach,
        num_steps=2,
        time_limit=8,
    )
    rows = read_episodes(tmp_path / "e" / "episodes.csv")
    assert {r["task"] for r in rows} == set(GOALS) and summary["suite"].startswith(reach)
    pools = {p.text for t in GOALS for p in ReachSuite().task(t).prompts.train + ReachSuite().task(t).prompts.unseen}
    teacher = {ReachSuite().task(t).instructions["specific"] for t in GOALS}
    assert {r["prompt"] for r in rows} == pools | teacher
    assert len(rows) == 2 * (10 + 3 + 2)
    for proto, match in (("ood", "no held-out"), ("goal-swap", "no goal-swap mirror")):
        with pytest.raises(ValueError, match=match):
            evaluate(tiny_base, [proto], str(tmp_path / proto), workers=0, env_suite=reach)
    cal = calibrate(tiny_base, trials=2, workers=0, env_suite=reach)
    assert set(cal["tasks"]) == set(GOALS) and cal["other_tasks"] == {}
    assert cal["episodes"] == 2 * (2 + 10 * 4 + 3 * 4)
