"""Teachers that only move forward (issue 44): the ratchet snapshot and the EMA teacher, their memory (one copy of
the trainable parameters), their rules against independent computations, and resume."""

import math

import pytest
import torch
from scipy.optimize import brentq

from mosar.method.config import SMOKE_TRAIN
from mosar.method.teacher_update import HeldTeacher, ema_update_, ratchet_moves, shared_copy, trainable_pairs
from mosar.method.trainer import Trainer


def _one_sided_wilson_by_root(k: int, n: int, z: float) -> float:
    """Independent: the p0 below p-hat at which the score statistic (p-hat - p0) / sqrt(p0 (1 - p0) / n) equals z."""
    phat = k / n
    return brentq(lambda p0: (phat - p0) / math.sqrt(p0 * (1 - p0) / n) - z, 1e-12, phat - 1e-12)


def test_the_ratchet_bound_is_the_one_sided_wilson_bound_and_moves_only_on_a_confirmed_gain():
    move, lower = ratchet_moves(20, 32, 0.4)
    assert lower == pytest.approx(_one_sided_wilson_by_root(20, 32, 1.645), abs=1e-9)
    assert move and 0.47 < lower < 0.49  # 62.5 % of 32: confirmed above 40 %
    # stub success rates: a policy that got worse, or level, never moves the snapshot
    for k in range(0, 17):
        assert not ratchet_moves(k, 32, 0.5)[0], k
    assert ratchet_moves(26, 32, 0.5)[0]  # 81 % of 32: lower bound ~0.67
    assert not ratchet_moves(5, 6, 0.5)[0]  # 83 % of 6 episodes: not enough to confirm
    assert not ratchet_moves(0, 0, 0.5)[0] and not ratchet_moves(32, 32, None)[0]


def test_ema_is_the_mean_teacher_average():
    g = torch.Generator().manual_seed(0)
    t, p = torch.randn(5, generator=g), torch.randn(5, generator=g)
    expected = [0.9 * a + 0.1 * b for a, b in zip(t.tolist(), p.tolist())]  # element by element, by hand
    ema_update_([t], [p], 0.9)
    assert t.tolist() == pytest.approx(expected, abs=1e-6)
    with pytest.raises(ValueError, match="tau must be in"):
        ema_update_([t], [p], 1.0)


def test_the_held_copy_shares_the_frozen_parameters_and_owns_one_copy_of_the_trainable_ones(make):
    tr = make(method="mosar", teacher="ratchet")
    pol, held = tr.policy, tr.held_teacher.policy
    frozen = [p for p in pol.parameters() if not p.requires_grad]
    trainable = [p for p in pol.parameters() if p.requires_grad]
    assert frozen and trainable
    held_ids = {id(p) for p in held.parameters()}
    assert all(id(p) in held_ids for p in frozen), "the frozen MiniLM / prefix are the policy's own tensors"
    pairs = trainable_pairs(pol, held)
    own = sum(t.numel() for _, _, t in pairs)
    assert own == sum(p.numel() for p in trainable), "the added memory is one copy of the trainable parameters"
    assert all(t.data_ptr() != p.data_ptr() and torch.equal(t, p) and not t.requires_grad for _, p, t in pairs)
    assert tr.teacher_policy is held


def test_the_ratchet_keeps_the_snapshot_until_a_better_policy_is_confirmed_and_targets_come_from_it(make):
    tr = make(method="mosar", teacher="ratchet")
    ht = tr.held_teacher
    base = {n: t.clone() for n, _, t in trainable_pairs(tr.policy, ht.policy)}
    expert = next(p for p in tr.policy.parameter_groups()["expert"] if p.requires_grad)
    ht.observe(0, 16, 32, tr.policy)  # iteration 0: the base's own rollouts measure the snapshot
    assert ht.snapshot_estimate == 0.5 and ht.snapshot_iteration == 0
    with torch.no_grad():
        expert.add_(0.5)  # the current policy moves away from the snapshot
    for it, k in enumerate([10, 16, 19], start=1):  # worse, level, better but not confirmed at 32 episodes
        ht.observe(it, k, 32, tr.policy)
        assert ht.snapshot_iteration == 0 and ht.snapshot_estimate == 0.5, (it, k)
    assert all(torch.equal(t, base[n]) for n, _, t in trainable_pairs(tr.policy, ht.policy)), "the snapshot is the base"
    # the teacher targets come from the snapshot, not the current weights
    plans, teachers = tr.plan()
    raw = tr.rollout(plans)
    batch = tr.build_batch(raw, plans)
    idx = torch.arange(min(4, len(batch)))
    state = tr.gen.get_state()
    got = tr.teacher_targets(batch, idx, teachers)
    tr.teacher_policy = None  # the current policy as the teacher, the same noise
    tr.gen.set_state(state)
    current = tr.teacher_targets(batch, idx, teachers)
    tr.teacher_policy = ht.policy
    assert (got - current).abs().max() > 1e-3, "a relabel by the current weights would differ"
    ht.observe(4, 28, 32, tr.policy)  # 87.5 % of 32: confirmed above 50 %
    assert ht.snapshot_iteration == 4 and ht.snapshot_estimate == pytest.approx(28 / 32)
    assert all(torch.equal(t, p) for _, p, t in trainable_pairs(tr.policy, ht.policy)), "the snapshot is now the policy"
    assert tr.held_teacher.log()["teacher_snapshot_iteration"] == 4


def test_ema_teacher_follows_the_policy_by_tau_each_iteration(make):
    tr = make(method="mosar", teacher="ema", teacher_ema_tau=0.5, iterations=1)
    before = {n: t.clone() for n, _, t in trainable_pairs(tr.policy, tr.held_teacher.policy)}
    m = tr.iteration_step()
    assert m["teacher_ema_tau"] == 0.5
    moved = 0
    for n, p, t in trainable_pairs(tr.policy, tr.held_teacher.policy):
        torch.testing.assert_close(t, 0.5 * before[n] + 0.5 * p.detach(), rtol=0, atol=1e-6)
        moved += int(not torch.equal(t, before[n]))
    assert moved, "the policy moved, so did the average"


@pytest.mark.parametrize("teacher", ["ratchet", "ema"])
def test_resume_with_a_held_teacher_is_the_uninterrupted_run(tiny_base, tmp_path, teacher):
    def run(out, iterations, resume=False):
        cfg = SMOKE_TRAIN.override(
            checkpoint=tiny_base,
            out=str(out),
            threads=1,
            iterations=iterations,
            resume=resume,
            method="mosar",
            teacher=teacher,
            ablation="no-task-weights",
        )
        tr = Trainer(cfg, progress=False)
        try:
            return tr.run(), {n: t.clone() for n, _, t in trainable_pairs(tr.policy, tr.held_teacher.policy)}
        finally:
            tr.close()

    full, held_full = run(tmp_path / "a", 3)
    run(tmp_path / "b", 2)
    resumed, held_resumed = run(tmp_path / "b", 3, resume=True)
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("time/")}  # noqa: E731
    assert strip(resumed[0]) == strip(full[2])
    assert all(torch.equal(held_full[n], held_resumed[n]) for n in held_full)


def test_held_teacher_configs_are_refused_where_they_cannot_work():
    with pytest.raises(ValueError, match="ratchet"):
        SMOKE_TRAIN.override(method="opsd-s", teacher="ratchet")
    with pytest.raises(ValueError, match="teacher_selection"):
        SMOKE_TRAIN.override(method="mosar", teacher="ratchet", teacher_selection="auto")
    with pytest.raises(ValueError, match="teacher_ema_tau"):
        SMOKE_TRAIN.override(method="mosar", teacher="ema", teacher_ema_tau=1.5)
    with pytest.raises(ValueError, match="unknown held-teacher"):
        HeldTeacher.of(torch.nn.Linear(2, 2), "current", 0.9)


def test_shared_copy_of_a_plain_module():
    m = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Linear(3, 1))
    m[0].requires_grad_(False)
    c = shared_copy(m)
    assert c[0].weight is m[0].weight and c[1].weight is not m[1].weight and not c[1].weight.requires_grad


def test_the_held_copy_of_a_tiny_pi05_shares_its_frozen_weights_and_owns_the_trainable_ones(tmp_path):
    """The pi0.5 path: the held teacher is a copy of the trainable parameters only."""
    from mosar.data import task_prompts
    from mosar.envs.scenes import TRAINING_TASKS
    from mosar.policy.pi05 import PI05_TINY, Pi05Policy
    from mosar.policy.pi05.prompt import build_tokenizer

    texts = [p.text for t in TRAINING_TASKS for p in task_prompts(t).train]
    texts += [f"Task: a, State: {' '.join(map(str, range(i, 256, 7)))};\nAction: " for i in range(7)]
    torch.manual_seed(0)
    pol = Pi05Policy(PI05_TINY, build_tokenizer(texts, tmp_path / "tok", 400))
    pol.set_mode("posttrain")
    held = HeldTeacher.of(pol, "ema", 0.9)
    frozen = [p for p in pol.parameters() if not p.requires_grad]
    ids = {id(p) for p in held.policy.parameters()}
    assert frozen and all(id(p) in ids for p in frozen)
    assert sum(t.numel() for _, _, t in trainable_pairs(pol, held.policy)) == sum(
        p.numel() for p in pol.parameters() if p.requires_grad
    )
    assert set(held.state_dict()["params"]) == set(held.owned) and held.owned
