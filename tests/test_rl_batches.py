"""RL batches that carry a signal: k rollouts of one initial state, groups whose episodes all succeeded or
all failed dropped from the actor loss, and a value-head warm-up before the first policy step."""

from collections import Counter

import numpy as np
import pytest
import torch

from mosar.method.config import SMOKE_TRAIN
from mosar.envs.suite import get_suite
from mosar.method.methods import dealt_prompts, mixed_prompts
from mosar.method.schedule import PromptSchedule
from mosar.rl.advantages import grpo_advantages, mixed_group_mask, shuffle_within_groups


def test_mixed_group_mask_against_a_direct_computation():
    rng = np.random.default_rng(0)
    s = rng.random(48) < 0.5
    s[:4] = True  # an all-success group
    s[4:8] = False  # an all-failure group
    got = mixed_group_mask(torch.from_numpy(s), 4).numpy()
    want = np.array([0 < s[i // 4 * 4 : i // 4 * 4 + 4].sum() < 4 for i in range(48)])
    assert got.tolist() == want.tolist() and not got[:8].any() and got.any()
    with pytest.raises(ValueError, match="divisible by group_size=5"):
        mixed_group_mask(torch.from_numpy(s), 5)


def test_a_group_of_k_rollouts_shares_its_initial_state(make):
    tr = make(method="ppo", rollouts_per_state=2, iterations=1)
    assert [s.env_index for s in tr.envs.specs][:4] == [0, 0, 1, 1]
    obs = tr.envs.reset(episode=0)
    st = obs["state"]
    img = obs["external"].reshape(len(st), -1)
    assert np.array_equal(img[0], img[1]) and np.array_equal(img[2], img[3])
    assert not np.array_equal(img[0], img[2])  # another group, another layout


def test_uniform_groups_get_no_actor_advantage_and_mixed_ones_are_normalised_alone(make):
    tr = make(method="ppo", rollouts_per_state=2, drop_uniform_groups=True, iterations=1)
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    raw.success = np.array([True, False, True, True, False, False, True, False])  # groups: mixed, all, none, mixed
    b = tr.build_batch(raw, plans)
    env = b.env.numpy()
    dropped = np.isin(env, [2, 3, 4, 5])
    assert torch.all(b.actor_adv[torch.from_numpy(dropped)] == 0)
    kept = b.actor_adv[torch.from_numpy(~dropped)]
    assert kept.abs().sum() > 0
    assert float(kept.mean()) == pytest.approx(0.0, abs=1e-5) and float(kept.std()) == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(ValueError, match="drop_uniform_groups needs groups"):
        make(method="ppo", drop_uniform_groups=True)


def test_a_grpo_group_of_one_is_refused_before_any_work():
    """Groups of one standardise every advantage to 0: a GRPO run would train on no signal, silently."""
    with pytest.raises(ValueError, match="grpo_group_size 1 must be >= 2"):
        SMOKE_TRAIN.override(method="grpo", grpo_group_size=1)
    assert SMOKE_TRAIN.override(method="grpo", grpo_group_size=2).rl.grpo_group_size == 2


def test_shuffle_within_groups_keeps_each_groups_values_and_severs_their_link_to_the_episodes():
    """GRPO's matched control: the same advantage values per group (the true run's update size and structure),
    assigned to the group's episodes at random -- uncorrelated with what each episode did."""
    rng = np.random.default_rng(0)
    adv = grpo_advantages(torch.from_numpy(rng.random(8 * 2000) < 0.6), 8)
    got = shuffle_within_groups(adv, 8, torch.Generator().manual_seed(0))
    assert torch.allclose(got.reshape(-1, 8).sort(dim=1).values, adv.reshape(-1, 8).sort(dim=1).values)
    corr = float(np.corrcoef(adv.numpy(), got.numpy())[0, 1])
    assert abs(corr) < 0.05, corr  # the identity gives 1; keeping any of the link gives far more than 0.05
    with pytest.raises(ValueError, match="divisible by group_size=3"):
        shuffle_within_groups(adv[:10], 3)


def test_the_grpo_shuffle_control_trains_on_the_true_values_of_other_episodes(make):
    with pytest.raises(ValueError, match="'shuffle' permutes GRPO's group advantages; method 'ppo'"):
        make(method="ppo", advantage_control="shuffle")

    def per_episode(b):  # one advantage per episode, the same on every chunk
        env, adv = b.env.numpy(), b.actor_adv.numpy()
        assert all(np.ptp(adv[env == e]) == 0 for e in range(8))
        return np.array([adv[env == e][0] for e in range(8)])

    batches = {}
    for control in ("none", "shuffle"):
        tr = make(method="grpo", grpo_group_size=4, advantage_control=control, iterations=1)
        plans, _ = tr.plan()
        raw = tr.rollout(plans)
        raw.success = np.array([True, False, False, False, True, True, False, True])
        tr.gen.manual_seed(7)
        batches[control] = [per_episode(tr.build_batch(raw, plans)) for _ in range(5)]  # 5 permutations in a row
        tr.gen.manual_seed(7)
        torch.manual_seed(999)  # a shuffle drawn from torch's global generator would not repeat
        assert np.array_equal(batches[control][0], per_episode(tr.build_batch(raw, plans))), (
            "drawn from the run's generator"
        )
    true = batches["none"][0]
    assert all(np.array_equal(true, t) for t in batches["none"])
    for shuffled in batches["shuffle"]:
        assert np.allclose(np.sort(true.reshape(2, 4), 1), np.sort(shuffled.reshape(2, 4), 1), atol=1e-6)
    assert any(not np.allclose(true, shuffled) for shuffled in batches["shuffle"])  # identical 5 times: p = 16^-5


def test_value_warmup_trains_the_value_loss_only(make):
    expert = lambda tr: [p.detach().clone() for p in tr.policy.parameter_groups()["expert"]]
    tr = make(method="ppo", value_warmup=1, iterations=1)
    before, value = expert(tr), [p.detach().clone() for p in tr.policy.value_head.parameters()]
    tr.iteration_step()
    assert all(torch.equal(a, p) for a, p in zip(before, tr.policy.parameter_groups()["expert"])), (
        "warm-up: the actor stays"
    )
    assert not all(torch.equal(a, p) for a, p in zip(value, tr.policy.value_head.parameters())), "the critic learns"
    before = expert(tr)
    tr.iteration_step()  # past the warm-up: the actor moves
    assert not all(torch.equal(a, p) for a, p in zip(before, tr.policy.parameter_groups()["expert"]))


def test_each_ppo_iteration_logs_the_prompt_it_rolled_out(make):
    """--rl-prompts train rolls out one of the task's ten training prompts per iteration: the log names it,
    else a rollout success (which varies 3x between prompts) cannot be read; --rl-prompts teacher logs the teacher."""
    tr = make(method="ppo", iterations=1)
    m = tr.iteration_step()
    assert set(m["rl_prompt"]) == set(tr.cfg.tasks)
    assert all(m["rl_prompt"][t] in {p.text for p in tr.schedule.prompt_sets[t].train} for t in tr.cfg.tasks)
    tr = make(method="ppo", rl_prompts="teacher", iterations=1)
    m = tr.iteration_step()
    assert m["rl_prompt"] == {t: tr.teacher_prompts[k] for k, t in enumerate(tr.cfg.tasks)}


def test_mixed_prompts_deal_the_pool_evenly_over_the_groups():
    pool = [f"p{i}" for i in range(10)]
    got = mixed_prompts(pool, 256, 8, np.random.default_rng(0))
    assert all(len(set(got[g : g + 8])) == 1 for g in range(0, 256, 8)), "a group of one initial state: one prompt"
    counts = Counter(got[::8])
    assert set(counts) == set(pool) and set(counts.values()) <= {3, 4}  # 32 groups over 10 prompts
    assert got != mixed_prompts(pool, 256, 8, np.random.default_rng(1))


def test_mixed_ppo_rolls_out_every_prompt_in_groups_and_logs_each_ones_success(make):
    """--rl-prompts mixed: in one wave each group of an initial state under its own training prompt (the roles dealt
    in blocks of a group), and the log's per-prompt counts add up to the iteration's rollouts."""
    tr = make(method="ppo", rl_prompts="mixed", envs_per_task=8, rollouts_per_state=2, iterations=1)
    plans, _ = tr.plan()
    for k, task in enumerate(tr.cfg.tasks):
        mine = [p.prompt for p in plans if p.task == k]
        assert all(mine[j] == mine[j + 1] for j in range(0, 8, 2)) and len(set(mine)) == 4
        assert set(mine) <= {p.text for p in tr.schedule.prompt_sets[task].train}
    m = tr.iteration_step()
    assert "rl_prompt" not in m and "rl_prompt_waves" not in m
    per = m["rl_prompt_success"]
    assert set(per) == set(tr.cfg.tasks) and all(len(v) == 4 for v in per.values())
    assert sum(n for v in per.values() for _, n in v.values()) == 16
    assert sum(h for v in per.values() for h, _ in v.values()) == pytest.approx(m["success"] * 16, abs=1e-6)


def test_mosar_with_group_advantages_keeps_one_condition_per_group_and_scales_the_students(make):
    """``rl_advantage group`` (not in the paper): MOSAR's RL step on GRPO's advantages. Each group of rollouts of
    one initial state holds one condition, so the teacher's group is standardised among teacher episodes; the
    students' advantages are then scaled by alpha_S (App. B.3) as with GAE, and no value head is trained."""
    tr = make(rl_advantage="group", iterations=1)
    assert tr.group_size == tr.cfg.rl.grpo_group_size == 2 and not tr.cfg.uses_value
    assert [s.env_index for s in tr.envs.specs][:4] == [0, 0, 1, 1], "a group shares its initial state"
    n, g = tr.cfg.rollout.envs_per_task, tr.group_size
    teacher_groups = set()
    for i in range(6):
        tr.iteration = i
        plans, _ = tr.plan()
        for start in range(0, len(plans), g):
            assert len({plans[j].is_student for j in range(start, start + g)}) == 1, (
                "a group mixes teacher and students"
            )
        teacher_groups.add(tuple(j // g for j in range(n) if not plans[j].is_student))
    assert len(teacher_groups) > 1, "the teacher's group moves over the layouts"
    tr.iteration = 0
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    raw.success = np.array([True, False, True, True, False, True, False, False])  # groups: mixed, all, mixed, none
    b = tr.build_batch(raw, plans)
    by_hand = {0: 1.0, 1: -1.0, 2: 0.0, 3: 0.0, 4: -1.0, 5: 1.0, 6: 0.0, 7: 0.0}  # (R - mean) / std of groups of two
    want = torch.tensor([by_hand[int(e)] * (tr.cfg.rl.alpha_s if plans[int(e)].is_student else 1.0) for e in b.env])
    assert (want[b.is_student] != 0).any() and (want[~b.is_student] != 0).any()  # both scalings are checked, not zeros
    torch.testing.assert_close(b.actor_adv, want, atol=1e-5, rtol=0)
    value = [p.detach().clone() for p in tr.policy.value_head.parameters()]
    expert = [p.detach().clone() for p in tr.policy.parameter_groups()["expert"]]
    m = tr.rl_step(b, torch.arange(len(b)), first=True)  # U_R on these advantages
    assert all(torch.equal(a, p) for a, p in zip(value, tr.policy.value_head.parameters())), "no value head is trained"
    assert not all(torch.equal(a, p) for a, p in zip(expert, tr.policy.parameter_groups()["expert"])), "the actor moves"
    assert m["value_loss"] == 0.0
    m = tr.iteration_step()  # one whole iteration end to end: rollouts, gate, U_R, teacher targets, U_D, controller
    assert np.isfinite(m["actor_loss"]) and m["value_loss"] == 0.0 and m["iteration"] == 0


def test_group_advantages_are_refused_where_they_cannot_apply():
    for kw, msg in [
        (dict(method="ppo", rl_advantage="group"), "method 'ppo' does not take it"),
        (dict(rl_advantage="group", ablation="no-rl"), "the no-rl ablation does not take"),
        (dict(rl_advantage="group", grpo_group_size=4), "must divide teacher_envs_per_task 2"),
        (dict(rl_advantage="groups"), "unknown rl_advantage 'groups'"),
        (dict(rl_advantage="group", teacher_selection="auto"), "would mix prompts within a group"),
        (dict(advantage_control="shuffle"), "has none \\(use 'random', or rl_advantage group\\)"),
        (dict(rl_advantage="group", value_warmup=1), "mosar with rl_advantage gae"),
    ]:
        with pytest.raises(ValueError, match=msg):
            SMOKE_TRAIN.override(**kw)


@pytest.mark.parametrize("method", ["ppo", "grpo"])
def test_the_constant_control_pulls_every_learned_sample_alike(make, method):
    """advantage_control constant: advantage 1 on every sample the actor learns from (a regression of the policy onto
    its own chunks), whatever the episodes' outcomes; the true advantages differ between a success and a failure."""
    got = {}
    for control in ("none", "constant"):
        tr = make(
            method=method,
            advantage_control=control,
            iterations=1,
            **({"grpo_group_size": 4} if method == "grpo" else {}),
        )
        plans, _ = tr.plan()
        raw = tr.rollout(plans)
        raw.success = np.array([True, False, False, False, True, True, False, True])
        got[control] = tr.build_batch(raw, plans).actor_adv
    assert torch.equal(got["constant"], torch.ones_like(got["constant"]))
    assert got["none"].std() > 0.1


def test_dealt_prompts_take_the_next_cards_of_the_iterations_deck():
    pool = [f"p{i}" for i in range(10)]
    deck = [3, 1, 4, 1, 5]
    assert dealt_prompts(pool, deck, 4, 2) == ["p3", "p3", "p1", "p1"] and deck == [4, 1, 5]
    with pytest.raises(ValueError, match="holds 3 cards, a wave needs 4"):
        dealt_prompts(pool, deck, 8, 2)


@pytest.mark.parametrize("mode", ["dealt", "mixed"])
def test_dealt_prompts_spread_an_iterations_groups_over_the_pool_across_its_waves(mode):
    """``rl_prompts dealt`` with fewer groups per wave than prompts (the study's 16 envs in groups of 8: 2 per wave)
    still deals the iteration's groups evenly: 4 waves x 2 groups over 10 prompts, no prompt twice; ``mixed``
    deals each wave afresh, so an iteration repeats some prompt and leaves out others."""
    task = "SauceBottlesCrate"
    cfg = SMOKE_TRAIN.override(method="ppo", rl_prompts=mode, rollouts_per_state=2, rollout_waves=4, tasks=(task,))
    sched = PromptSchedule(cfg, get_suite(cfg.env_suite))
    pool = {p.text for p in sched.prompt_sets[task].train}
    distinct = []
    for it in range(4):
        waves = [sched.plan(it)[0] for _ in range(cfg.rollout.rollout_waves)]
        assert all(w[j].prompt == w[j + 1].prompt for w in waves for j in (0, 2)), "a group: one prompt"
        groups = [w[j].prompt for w in waves for j in (0, 2)]
        assert set(groups) <= pool
        distinct.append(len(set(groups)))
    if mode == "dealt":
        assert distinct == [8] * 4
    else:
        assert min(distinct) < 8
