"""LIBERO as an env suite (mosar.envs.libero): its envs in worker processes of their own interpreter
(``bash scripts/setup.sh --libero``; the tests that need it are skipped without it, CI makes it)."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mosar.envs import libero as L
from mosar.envs.foreign import foreign_env
from mosar.envs.suite import check_policy_fits, get_suite
from mosar.envs.vector import EnvSpec, SerialEnvs, SubprocEnvs
from mosar.method.config import SMOKE_TRAIN


def _have_libero() -> bool:
    try:
        L.libero_python()
        return True
    except FileNotFoundError:
        return False


needs_libero = pytest.mark.skipif(not _have_libero(), reason="no .venv-libero (bash scripts/setup.sh --libero)")


def test_the_state_is_openpis_axis_angle():
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q = q / np.linalg.norm(q) * np.sign(q[3])  # w >= 0: the rotation vector of angle <= pi
        np.testing.assert_allclose(L.quat_to_axis_angle(q), Rotation.from_quat(q).as_rotvec(), atol=1e-6)
    assert np.allclose(L.quat_to_axis_angle(np.array([0, 0, 0, 1.0])), 0)


def test_observations_are_rotated_as_openpi_rotates_them():
    img = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    raw = {
        "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
        "robot0_eef_quat": np.array([0, 0, 0, 1.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
        "agentview_image": img,
        "robot0_eye_in_hand_image": img + 1,
    }
    obs = L.libero_observation(raw, "pick", True)
    np.testing.assert_array_equal(obs["external"], img[::-1, ::-1])
    np.testing.assert_array_equal(obs["wrist"], (img + 1)[::-1, ::-1])
    np.testing.assert_allclose(obs["state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04], atol=1e-7)
    assert obs["state"].dtype == np.float32 and "external" not in L.libero_observation(raw, "pick", False)


def test_a_missing_libero_venv_is_one_line_naming_the_command(monkeypatch, tmp_path):
    monkeypatch.setenv("MOSAR_LIBERO_PYTHON", str(tmp_path / "nope" / "python"))
    with pytest.raises(FileNotFoundError, match="bash scripts/setup.sh --libero"):
        get_suite("mosar.envs.libero:libero_object")
    monkeypatch.delenv("MOSAR_LIBERO_PYTHON")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "venv"))
    with pytest.raises(FileNotFoundError, match=r"\.venv-libero\) is not here; make it with bash scripts/setup.sh"):
        L.libero_python()


@needs_libero
def test_the_catalogue_splits_libero_pros_paraphrases():
    s = get_suite("mosar.envs.libero:libero_object")
    assert s.name == "libero:libero_object" and len(s.tasks()) == 10 and s.tasks("ood") == ()
    t = s.task("pick_up_the_alphabet_soup_and_place_it_in_the_basket")
    assert t.instructions["specific"] == "pick up the alphabet soup and place it in the basket"
    assert [p.text for p in t.prompts.train] == [
        "grab alphabet soup and put it into basket",
        "place alphabet soup in basket",
    ]
    assert [p.text for p in t.prompts.unseen] == ["pick alphabet soup and drop into basket"]
    assert all(c["init_states"] == 50 and len(c["paraphrases"]) == 3 for c in L.catalogue(s.python, s.benchmark))
    with pytest.raises(ValueError, match="unknown LIBERO benchmark 'libero_nope'"):
        L.catalogue(s.python, "libero_nope")
    with pytest.raises(ValueError, match="unknown task 'Nope'"):
        s.task("Nope")
    # a config names the suite's tasks, and the trainer refuses the built-in policy on it (5-d actions, not 7)
    assert replace(SMOKE_TRAIN, env_suite="mosar.envs.libero:libero_object", tasks=s.tasks()[:1]).tasks == s.tasks()[:1]
    policy = type("P", (), {"action_dim": 5, "cfg": type("C", (), {"state_dim": 6})()})()
    with pytest.raises(ValueError, match="acts in 5-d actions; suite 'libero:libero_object' takes 7-d"):
        check_policy_fits(s, policy)


@pytest.mark.slow
@needs_libero
def test_libero_envs_run_in_their_own_interpreter_and_survive_a_lost_worker():
    s = L.LiberoSuite("libero_object", image_size=32, time_limit=12)
    tasks = s.tasks()
    with pytest.raises(ValueError, match="own interpreter"):
        SerialEnvs([EnvSpec(tasks[0], 0)], s)
    envs = SubprocEnvs([EnvSpec(tasks[0], 0), EnvSpec(tasks[1], 7)], s, seed=0, num_workers=2)
    try:
        obs = envs.reset()
        assert obs["external"].shape == (2, 32, 32, 3) and obs["state"].shape == (2, 8)
        assert obs["instruction"][1] == s.task(tasks[1]).instructions["default"]
        assert not any(m.startswith(("robosuite", "libero.")) for m in sys.modules)  # never in this process
        with pytest.raises(ValueError, match=r"shape \(N=2, H, 7\)"):
            envs.step_chunk(np.zeros((2, 4, 5)))
        acts = np.zeros((2, 5, 7))
        acts[:, :, 2], acts[:, :, 6] = 0.5, -1.0  # up, gripper open
        first = envs.step_chunk(acts)
        assert list(first.executed) == [5, 5] and not first.success.any()
        assert first.obs["state"][0, 2] > obs["state"][0, 2]  # the hand rose
        again = envs.reset()
        np.testing.assert_allclose(again["state"], obs["state"], atol=1e-6)  # a layout is its stored initial state
        os.kill(envs._procs[1].pid, 9)  # a lost worker is restarted and replayed
        replayed = envs.step_chunk(acts)
        assert envs.restarts == 1
        np.testing.assert_allclose(replayed.obs["state"], first.obs["state"], atol=1e-5)
        envs.step_chunk(acts)
        final = envs.step_chunk(acts)
        assert final.truncated.all() and list(final.executed) == [2, 2]  # 12 control steps: 5 + 5 + 2
    finally:
        envs.close()
    assert Path(L.libero_python()).exists()


@pytest.mark.slow
@needs_libero
def test_the_scripted_expert_succeeds_through_the_adapters_success_detection():
    """The expert (privileged state) on two stored layouts of a can and of the flat box beside a tall can."""
    cmd = [str(L.libero_python()), "-m", "mosar.envs.libero_expert", "--tasks", "0", "1", "--states", "2"]
    env = foreign_env()
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    line = next(x for x in run.stdout.splitlines() if x.startswith("MOSAR-EXPERT"))
    result = json.loads(line[len("MOSAR-EXPERT") :])
    assert {t: r["successes"] for t, r in result.items()} == {
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket": 2,
        "pick_up_the_cream_cheese_and_place_it_in_the_basket": 2,
    }


@pytest.mark.slow
@needs_libero
def test_the_expert_records_a_libero_episode(tmp_path):
    import imageio.v2 as imageio

    s = L.LiberoSuite("libero_object", time_limit=12)
    success, steps, path = L.record_expert(s, s.tasks()[0], tmp_path / "a.gif", env_index=3, size=32)
    frames = imageio.mimread(path)
    assert not success and steps == 12 and len(frames) == 12 and frames[0].shape[:2] == (32, 64)
    with pytest.raises(ValueError, match="unknown task 'Nope'"):
        L.record_expert(s, "Nope", tmp_path / "b.gif")
