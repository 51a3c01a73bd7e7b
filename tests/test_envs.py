"""The tabletop suite on real MuJoCo: expert success, success predicates on hand-placed states,
determinism, distractor placement, rendering, batched workers and bad input."""

import math

import numpy as np
import pytest

from mosar.envs import EnvSpec, SerialEnvs, SubprocEnvs, TabletopEnv, make_envs
from mosar.envs.expert import ScriptedExpert, run_expert_episode
from mosar.envs.scenes import DISTRACTORS, TASKS, TRAINING_TASKS
from mosar.envs.tabletop import ACTION_DIM, EnvConfig, layout_for_env, yaw_quat
from mosar.policy.bases import PACKAGED_BASES
from mosar.suites import SUITE


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_on_a_small_sample(task):
    # a small sample per task (the note's table uses 50 episodes per cell); episodes 2 and 3
    # reuse env index 0 with its second and third reset
    env = TabletopEnv(task, render=False, seed=11, env_index=0)
    results = [run_expert_episode(env) for _ in range(3)]
    results += [
        run_expert_episode(TabletopEnv(task, render=False, seed=11, env_index=5, distractors=task in TRAINING_TASKS))
    ]
    assert sum(s for s, _ in results) >= 3, results


def _place(env, name, x, y, z=0.0015, yaw=0.0):
    if name in env._mocap:
        env.data.mocap_pos[env._mocap[name]] = (x, y, z)
    else:
        a = env._qadr[name]
        env.data.qpos[a : a + 3] = (x, y, z)
        env.data.qpos[a + 3 : a + 7] = yaw_quat(yaw)
        env.data.qvel[:] = 0


def _settle(env, steps=240):
    import mujoco

    mujoco.mj_step(env.model, env.data, nstep=steps)


def _park_hand(env):
    q = env.data.qpos
    q[env._hand_qadr[2]] = 0.3
    env.data.ctrl[2] = 0.3


def test_in_container_positive_and_negative():
    env = TabletopEnv("SauceBottlesCrate", render=False)
    env.reset()
    _park_hand(env)
    crate = env.object_position("crate")
    _place(env, "bbq_sauce", crate[0], crate[1], 0.012)
    _settle(env)
    assert env.check_success()
    _place(env, "bbq_sauce", crate[0] - 0.2, crate[1] - 0.05)  # on the table beside the crate
    _settle(env)
    assert not env.check_success()
    _place(env, "salad_dressing", crate[0], crate[1], 0.012)  # the wrong bottle in the crate
    _settle(env)
    assert not env.check_success()
    mirror = TabletopEnv("SaladDressingCrate", render=False)
    mirror.reset()
    _park_hand(mirror)
    c2 = mirror.object_position("crate")
    _place(mirror, "salad_dressing", c2[0], c2[1], 0.012)
    _settle(mirror)
    assert mirror.check_success()


def test_object_above_container_is_not_inside():
    env = TabletopEnv("MustardInRightBin", render=False)
    env.reset()
    _park_hand(env)
    b = env.object_position("right_bin")
    _place(env, "mustard", b[0], b[1], 0.2)  # hovering in free fall above the bin
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    assert not env.check_success()
    _settle(env, 480)
    assert env.check_success()  # once it has fallen in


def test_held_object_does_not_count():
    env = TabletopEnv("LargerObjectRaisinBoxInBin", render=False)
    env.reset()
    expert = ScriptedExpert(env)
    held_inside = False
    for _ in range(150):
        _, _, term, trunc, _ = env.step(expert.act(), render=False)
        finger, _, _ = env.contacts("raisin_box")
        if expert.phase == "release" and expert.timer == 0:
            held_inside = finger  # lowered into the bin, still gripped
            assert not env.check_success()
        if term or trunc:
            break
    assert held_inside and env.succeeded


def test_bowl_stacking_predicate():
    env = TabletopEnv("BowlStackingLeftOnRight", render=False)
    env.reset()
    _park_hand(env)
    r = env.object_position("right_bowl")
    _place(env, "left_bowl", r[0], r[1], 0.03)
    _settle(env, 480)
    assert env.check_success()
    ool = TabletopEnv("BowlStackingRightOnLeft", render=False)  # the same state seen by the mirror scorer
    ool.reset()
    _park_hand(ool)
    assert not ool.check_success()
    _place(env, "left_bowl", r[0] - 0.15, r[1])  # side by side
    _settle(env)
    assert not env.check_success()


def test_behind_and_in_bowl_predicates():
    env = TabletopEnv("RubiksCubeBehindBowl", render=False)
    env.reset()
    _park_hand(env)
    b = env.object_position("bowl")
    _place(env, "rubiks_cube", b[0], b[1] + env.object_footprint("bowl") + 0.05)
    _settle(env)
    assert env.check_success()
    _place(env, "rubiks_cube", b[0], b[1] - env.object_footprint("bowl") - 0.05)  # in front
    _settle(env)
    assert not env.check_success()
    either = TabletopEnv("RubiksCubeOrBanana", render=False)
    either.reset()
    _park_hand(either)
    b = either.object_position("bowl")
    assert not either.check_success()
    _place(either, "banana", b[0], b[1], 0.02)
    _settle(either)
    assert either.check_success()


def test_same_seed_same_layouts_and_trajectory():
    def trajectory(seed, index):
        env = TabletopEnv("BowlStackingLeftOnRight", render=False, seed=seed, env_index=index)
        env.reset()
        expert = ScriptedExpert(env)
        qs = []
        for _ in range(40):
            env.step(expert.act(), render=False)
            qs.append(env.data.qpos.copy())
        return np.array(qs)

    a, b = trajectory(3, 1), trajectory(3, 1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[0], trajectory(3, 2)[0])  # another env index, another layout
    assert not np.array_equal(a[0], trajectory(4, 1)[0])  # another seed
    scene = TabletopEnv("SauceBottlesCrate", render=False).scene
    cfg = EnvConfig()
    assert layout_for_env(scene, 7, 3, cfg) == layout_for_env(scene, 7, 3, cfg)


def test_layout_displacements_follow_the_rule():
    env = TabletopEnv("SauceBottlesCrate", render=False, seed=0, env_index=4)
    defaults = {o.name: o.pos for o in env.scene.objects}
    for name, (x, y, _) in env.layout.items():
        assert math.hypot(x - defaults[name][0], y - defaults[name][1]) <= 0.07 + 1e-9
    for _ in range(5):
        env.reset()
        for name in ("bbq_sauce", "salad_dressing"):
            p = env.object_position(name)
            lx, ly, _ = env.layout[name]
            assert math.hypot(p[0] - lx, p[1] - ly) <= 0.07 + 0.01  # plus settling
        assert (
            env.object_position("salad_dressing")[0]
            < env.object_position("bbq_sauce")[0]
            < env.object_position("crate")[0]
        )


@pytest.mark.parametrize("task", TRAINING_TASKS)
def test_distractors_never_overlap_targets_or_paths(task):
    from mosar.envs.tabletop import _segment_distance

    for index in range(6):
        env = TabletopEnv(task, render=False, seed=2, env_index=index, distractors=True)
        for _ in range(2):
            env.reset()
            objs = [o.name for o in env.scene.objects]
            goal = env.object_position(env.task.goal.target)[:2]
            for d in DISTRACTORS:
                p = env.object_position(d.name)[:2]
                r = env.object_footprint(d.name)
                for o in objs:
                    q = env.object_position(o)[:2]
                    assert np.linalg.norm(p - q) > r + env.object_footprint(o), (d.name, o)
                for pick in env.task.pick:
                    start = env.object_position(pick)[:2]
                    assert _segment_distance(p, start, goal) > r + 0.03


def test_rendering_shapes_and_content():
    env = TabletopEnv("MustardInRightBin", config=EnvConfig(image_size=48))
    obs = env.reset()
    for cam in ("external", "wrist"):
        img = obs[cam]
        assert img.shape == (48, 48, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
    assert obs["state"].shape == (6,) and obs["state"].dtype == np.float32
    assert obs["instruction"] == "Put the mustard in the right bin"
    env.close()


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="NoSuchTask"):
        TabletopEnv("NoSuchTask")
    env = TabletopEnv("SauceBottlesCrate", render=False)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0, 0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="non-empty"):
        env.reset(instruction="  ")
    with pytest.raises(ValueError, match="camera"):
        EnvConfig(cameras=("top",))
    with pytest.raises(ValueError, match="NoSuchTask"):
        make_envs([EnvSpec("NoSuchTask", 0)])
    envs = SerialEnvs([EnvSpec("SauceBottlesCrate", 0)], render=False)
    envs.reset()
    with pytest.raises(ValueError, match="non-finite"):
        envs.step_chunk(np.full((1, 3, ACTION_DIM), np.nan))
    with pytest.raises(ValueError, match="shape"):
        envs.step_chunk(np.zeros((2, 3, ACTION_DIM)))


def test_time_limit_truncates_and_finished_envs_are_skipped():
    cfg = EnvConfig(time_limit=10)
    envs = SerialEnvs([EnvSpec("SauceBottlesCrate", 0)], config=cfg, render=False)
    envs.reset()
    out = envs.step_chunk(np.zeros((1, 15, ACTION_DIM)))
    assert out.truncated[0] and not out.terminated[0] and out.executed[0] == 10
    again = envs.step_chunk(np.zeros((1, 15, ACTION_DIM)))
    assert again.executed[0] == 0 and again.truncated[0]


def test_worker_processes_match_serial():
    specs = [EnvSpec("SauceBottlesCrate", i) for i in range(2)] + [EnvSpec("BowlStackingLeftOnRight", 0, True)]
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (3, 4, ACTION_DIM)) for _ in range(3)]
    outs = []
    for backend in (SerialEnvs(specs, seed=5), SubprocEnvs(specs, seed=5, num_workers=2)):
        backend.reset(["a", "b", "c"])
        for a in actions:
            last = backend.step_chunk(a)
        outs.append(last)
        backend.close()
    assert np.array_equal(outs[0].obs["external"], outs[1].obs["external"])
    assert np.array_equal(outs[0].obs["state"], outs[1].obs["state"])
    assert outs[1].obs["instruction"] == ["a", "b", "c"]


def test_the_default_suite_is_the_packaged_bases():
    """What a user pretrains, records or makes as a gym env with no --suite acts where the packaged bases do."""
    assert {b.suite for b in PACKAGED_BASES} == {SUITE}
    assert EnvConfig().suite == SUITE
