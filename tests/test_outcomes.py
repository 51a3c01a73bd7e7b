"""Per-episode outcomes from privileged state (issue 12, part 2), on real MuJoCo episodes."""

import pytest

from mosar.envs.expert import ScriptedExpert
from mosar.envs.outcomes import LANGUAGE_FAILURES, OUTCOMES
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import EnvConfig, TabletopEnv
from mosar.eval.summary import language_share_of_failures, outcome_shares


def _episode(task, *, obj=None, goal_of=None, stop_after=None, after="hold", time_limit=150, env_index=0):
    """The scripted expert (optionally on another object or toward another task's goal); from the phase
    ``stop_after`` on it holds still (``after="hold"``) or opens the gripper (``after="open"``)."""
    env = TabletopEnv(task, EnvConfig(image_size=32, time_limit=time_limit), seed=0, env_index=env_index, render=False)
    env.reset()
    ex = ScriptedExpert(env, obj, TASKS[goal_of].goal if goal_of else None)
    frozen = None
    while True:
        a = ex.act()
        if stop_after and ex.phase == stop_after:
            if frozen is None:
                frozen = a.copy()
                if after == "open":
                    frozen[4] = -1.0
            a = frozen
        _, _, term, trunc, _ = env.step(a, render=False)
        if term or trunc:
            env.close()
            return env.outcome


def test_expert_succeeds():
    assert _episode("MustardInRightBin") == "success"


def test_right_object_to_the_other_bin_is_a_wrong_goal():
    assert _episode("MustardInRightBin", goal_of="MustardInLeftBin") == "wrong_goal"


def test_the_other_package_in_the_bin_is_a_wrong_object():
    assert _episode("LargerObjectRaisinBoxInBin", obj=TASKS["SmallerObjectButterInBin"].pick[0]) == "wrong_object"


def test_motor_failures():
    assert _episode("MustardInRightBin", stop_after="approach", time_limit=20) == "never_grasped"
    assert _episode("MustardInRightBin", stop_after="carry", time_limit=90) == "timeout_holding"
    assert _episode("MustardInRightBin", stop_after="carry", after="open", time_limit=90) == "dropped"


def test_outcome_shares_and_language_share():
    rows = [
        {"success": 1, "outcome": "success"},
        {"success": 0, "outcome": "wrong_goal"},
        {"success": 0, "outcome": "dropped"},
        {"success": 0, "outcome": "wrong_object"},
    ]
    sh = outcome_shares(rows)
    assert set(sh) == set(OUTCOMES) and sh["success"] == 0.25 and sum(sh.values()) == pytest.approx(1.0)
    assert language_share_of_failures(rows) == pytest.approx(2 / 3)
    assert set(LANGUAGE_FAILURES) < set(OUTCOMES)
    assert "unknown" in outcome_shares([{"success": 0, "outcome": ""}])
