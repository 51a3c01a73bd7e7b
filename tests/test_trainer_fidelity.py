"""Tests that bite where the method lives (issue 12, part 1): each fails when the part it guards is
broken on purpose (teacher prompt, Eq. 9's normalisation, the controller, the shared-optimizer
rate, GRPO's advantage, OPSD-M's ties, the env roles)."""

import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import mosar.method.trainer as trainer_mod
from mosar.envs.scenes import TASKS
from mosar.flow.distill import distillation_loss, sample_distill_time
from mosar.flow.sampling import euler_sample
from mosar.method.checkpointing import check_same_config
from mosar.method.config import CPU_TRAIN, SMOKE_TRAIN, flat_config
from mosar.rl.advantages import grpo_advantages
from mosar.rl.schedule import controller_update, cosine_factor
from mosar.policy.checkpoint import policy_fingerprint, resolve_checkpoint


@pytest.fixture()
def step_rates(monkeypatch):
    """The learning rate of each optimizer step, in call order, read at the moment it steps."""
    seen = []
    real = trainer_mod.clipped_step

    def spy(opt, max_norm):
        seen.append((id(opt), [g["lr"] for g in opt.param_groups]))
        return real(opt, max_norm)

    monkeypatch.setattr(trainer_mod, "clipped_step", spy)
    return seen


def _manual_euler(tr, batch, idx, prompts, x1):
    pol = tr.policy
    with torch.no_grad():
        prefix = pol.encode_prefix(batch.vision[idx], batch.state[idx], prompts)
        return euler_sample(lambda x, t: pol.velocity(prefix, x, t), x1, tr.cfg.rollout.num_denoise_steps)


def test_teacher_targets_are_the_teacher_prompts_deterministic_chunk(make):
    tr = make(ablation="no-task-weights", iterations=1)
    _, teachers, _, _, batch = tr.collect()
    idx = torch.nonzero(batch.is_student).flatten()
    g = tr.gen.get_state()
    targets = tr.teacher_targets(batch, idx, teachers)
    tr.gen.set_state(g)
    x1 = torch.randn((len(idx), tr.H, tr.D), generator=tr.gen)
    teacher_prompts = [TASKS[tr.cfg.tasks[int(k)]].instructions["specific"] for k in batch.task[idx]]
    assert all(p != batch.prompts[i] for p, i in zip(teacher_prompts, idx.tolist()))
    expected = _manual_euler(tr, batch, idx, teacher_prompts, x1)
    own = _manual_euler(tr, batch, idx, [batch.prompts[i] for i in idx.tolist()], x1)
    torch.testing.assert_close(targets, expected)
    assert (targets - own).abs().max() > 1e-4  # under the student's own prompt the target would differ


def test_eq9_is_normalised_by_all_student_samples(make):
    tr = make(ablation="no-task-weights", iterations=1)
    _, teachers, _, _, batch = tr.collect()
    idx = torch.nonzero(batch.is_student).flatten()
    targets = tr.teacher_targets(batch, idx, teachers)
    weights = {0: 0.0, 1: 2.0}
    g = tr.gen.get_state()
    loss, _ = tr.distill_objective(batch, idx, targets, weights)
    # independent: the kept samples (task 1) with the same eps and t draws, summed with w, over |B~_S|
    tr.gen.set_state(g)
    kept = idx[batch.task[idx] == 1]
    eps = torch.randn((len(kept), tr.H, tr.D), generator=tr.gen)
    t = sample_distill_time(len(kept), tr.gen)
    pol = tr.policy
    prefix = pol.encode_prefix(batch.vision[kept], batch.state[kept], [batch.prompts[i] for i in kept.tolist()])
    per = distillation_loss(lambda x, tt: pol.velocity(prefix, x, tt), targets[batch.task[idx] == 1], eps, t)
    assert 0 < len(kept) < len(idx)
    torch.testing.assert_close(loss, 2.0 * per.sum() / len(idx))


def test_velocity_distillation_matches_the_teacher_prompts_field_at_the_same_points(make):
    """distill_loss='velocity': l_D compares the student prompt's field with the teacher prompt's (current
    parameters) at Eq. 2's points: an independent recomputation agrees, and a student sample relabelled
    with the teacher prompt itself has loss 0 up to floating-point noise.

    The student and teacher fields of that relabelled sample are two separate forward passes (two
    batches), whose matmul kernels a CPU may choose differently: on an AMD EPYC they differed by
    ~4e-14 in the loss, so the check is ``same < 1e-9``. The mutations it guards against (the teacher's
    prompt ignored, the student's used on both sides, a wrong target) give losses of the order of the real
    student samples' ``per`` (> 1e-4 here, asserted below), at least five orders of magnitude above."""
    tr = make(ablation="no-task-weights", iterations=1, distill_loss="velocity")
    _, teachers, _, _, batch = tr.collect()
    idx = torch.nonzero(batch.is_student).flatten()
    targets = tr.teacher_targets(batch, idx, teachers)
    weights = {0: 1.0, 1: 1.0}
    g = tr.gen.get_state()
    loss, per = tr.distill_objective(batch, idx, targets, weights, teachers)
    tr.gen.set_state(g)
    eps = torch.randn((len(idx), tr.H, tr.D), generator=tr.gen)
    t = sample_distill_time(len(idx), tr.gen)
    pol = tr.policy
    x_t = t.reshape(-1, 1, 1) * eps + (1 - t.reshape(-1, 1, 1)) * targets
    with torch.no_grad():
        v_s = pol.velocity(
            pol.encode_prefix(batch.vision[idx], batch.state[idx], [batch.prompts[i] for i in idx.tolist()]), x_t, t
        )
        v_t = pol.velocity(
            pol.encode_prefix(batch.vision[idx], batch.state[idx], [teachers[int(k)] for k in batch.task[idx]]), x_t, t
        )
    torch.testing.assert_close(per, (v_s - v_t).pow(2).flatten(1).mean(-1))
    assert per.min() > 0
    for i in idx.tolist():
        batch.prompts[i] = teachers[int(batch.task[i])]
    tr.gen.set_state(g)
    _, same = tr.distill_objective(batch, idx, targets, weights, teachers)
    assert per.min() > 1e-4, "the real student samples' loss must dwarf the tolerance used for `same`"
    assert same.abs().max() < 1e-9
    with pytest.raises(ValueError, match="teacher prompts"):
        tr.distill_objective(batch, idx, targets, weights)


def test_controller_sets_the_next_iterations_rl_rate(make, step_rates):
    tr = make(iterations=2, controller="clip")
    m0 = tr.iteration_step()
    s1 = controller_update(
        1.0,
        m0["clip_fraction"],
        tr.cfg.step.clip_fraction_target,
        tr.cfg.step.controller_max_factor,
        tr.cfg.step.scale_min,
        tr.cfg.step.scale_max,
    )
    assert s1 != 1.0 and tr.scale == pytest.approx(s1)
    step_rates.clear()
    m1 = tr.iteration_step()
    rl_lrs = [lrs[0] for opt, lrs in step_rates if opt == id(tr.opt_r)]
    assert rl_lrs and all(lr == pytest.approx(s1 * tr.cfg.step.eta_0) for lr in rl_lrs)
    assert m1["eta_R"] == pytest.approx(s1 * tr.cfg.step.eta_0)
    # the value head moves at its own rate, scaled by s as well (App. A.3)
    assert step_rates[0][1][1] == pytest.approx(s1 * tr.cfg.critic.value_lr)


def test_shared_optimizer_distills_at_055_eta0_on_the_one_state(make, step_rates):
    tr = make(ablation="shared-optimizer", iterations=1)
    assert tr.opt_r is tr.opt_d
    _, teachers, _, _, batch = tr.collect()
    mb = torch.arange(len(batch))
    tr.rl_step(batch, mb, first=True)
    stud = mb[batch.is_student]
    tr.distill_step(batch, stud, tr.teacher_targets(batch, stud, teachers), {0: 1.0, 1: 1.0})
    (o1, rl), (o2, dist) = step_rates
    assert o1 == o2 == id(tr.opt_r)
    assert rl[0] == pytest.approx(tr.cfg.step.eta_0)
    assert dist[0] == pytest.approx(tr.cfg.distill.distill_lr_scale * tr.cfg.step.eta_0)


def test_mosar_distillation_rate_is_cosine_scaled_and_baselines_cosine_over_their_run(make):
    tr = make(iterations=2)
    assert tr.step_sizes["eta_D"] == pytest.approx(0.55 * tr.cfg.step.eta_0)
    ppo = make(method="ppo", iterations=4)
    ppo.iteration = 3
    assert ppo.optim.set_rates(ppo.iteration, ppo.scale)["eta_R"] == pytest.approx(
        ppo.cfg.step.baseline_lr * cosine_factor(3, 4, ppo.cfg.step.cosine_floor)
    )


def test_grpo_uses_its_group_advantages_without_a_second_normalisation(make):
    tr = make(method="grpo", iterations=1)
    plans, _ = tr.plan()
    raw = tr.rollout(plans)
    raw.success = np.array([True, False, False, False, True, True, True, False])[: tr.num_envs]
    batch = tr.build_batch(raw, plans)
    expected = grpo_advantages(torch.from_numpy(raw.success.astype(np.float32)), tr.cfg.rl.grpo_group_size)[batch.env]
    torch.testing.assert_close(batch.actor_adv, expected)


def test_opsd_m_ties_are_broken_at_random(make):
    tr = make(method="opsd-m", iterations=1)
    picked = set()
    for _ in range(16):
        plans, _ = tr.plan()
        raw = SimpleNamespace(success=np.zeros(tr.num_envs, dtype=bool))  # every pair tied (only .success is read)
        a = next(p.prompt for p in plans if p.task == 0 and p.condition == "opsd-a")
        teachers = tr.schedule.choose_teachers(raw, plans, {})
        picked.add(teachers[0] == a)
    assert picked == {True, False}


def test_env_roles_rotate_over_iterations_the_same_for_every_method(make):
    tr = make(iterations=3)
    sets = []
    for i in range(3):
        tr.iteration = i
        plans, _ = tr.plan()
        for k in range(len(tr.cfg.tasks)):
            mine = plans[k * tr.cfg.rollout.envs_per_task : (k + 1) * tr.cfg.rollout.envs_per_task]
            assert sum(not p.is_student for p in mine) == tr.cfg.rollout.teacher_envs_per_task
        sets.append(tuple(i for i, p in enumerate(plans) if not p.is_student))
    assert len(set(sets)) > 1
    # the order is a function of (seed, iteration, task): another method deals the same one
    other = make(method="opsd-s", iterations=3)
    markers = [
        trainer_mod.EnvPlan(k, str(j), False, "x")
        for k in range(len(tr.cfg.tasks))
        for j in range(tr.cfg.rollout.envs_per_task)
    ]
    for i in range(3):
        tr.iteration = other.iteration = i
        assert tr.schedule.shuffle_roles(markers, i) == other.schedule.shuffle_roles(markers, i)


def test_scaled_presets_keep_the_papers_rate_ratio_and_the_gate_rule():
    from mosar.constants import PAPER_ROBOLAB
    from mosar.method.gate import tau_lo_from_budget

    per_condition = CPU_TRAIN.rollout.teacher_envs_per_task
    assert sum(CPU_TRAIN.rollout.student_env_split) == per_condition
    assert CPU_TRAIN.gate.tau_lo == pytest.approx(tau_lo_from_budget(per_condition)) and CPU_TRAIN.gate.tau_lo <= 0.15

    assert PAPER_ROBOLAB.baseline_lr / PAPER_ROBOLAB.eta_0 == pytest.approx(2.0)
    for cfg in (CPU_TRAIN, SMOKE_TRAIN):
        assert cfg.step.baseline_lr / cfg.step.eta_0 == pytest.approx(2.0)


def test_frozen_group_stays_put_and_drift_is_logged(make):
    tr = make(freeze=("prefix",), iterations=1)
    prefix = [p.detach().clone() for p in tr.policy.parameter_groups()["prefix"]]
    expert = [p.detach().clone() for p in tr.policy.parameter_groups()["expert"]]
    m = tr.iteration_step()
    assert all(torch.equal(a, p) for a, p in zip(prefix, tr.policy.parameter_groups()["prefix"]))
    assert not all(torch.equal(a, p) for a, p in zip(expert, tr.policy.parameter_groups()["expert"]))
    assert "update_norm/prefix" not in m and m["update_norm/expert"] > 0
    assert m["drift"] > 0 and m["drift"] == pytest.approx(m["drift_total"])
    assert any(k.startswith("drift/SauceBottlesCrate/") for k in m)


def test_drift_controller_steers_s_by_the_measured_drift(make):
    tr = make(controller="drift", drift_target=1e-3, iterations=1)
    m = tr.iteration_step()
    expected = controller_update(
        1.0, m["drift"], 1e-3, tr.cfg.step.controller_max_factor, tr.cfg.step.scale_min, tr.cfg.step.scale_max
    )
    assert tr.scale == pytest.approx(expected) and tr.scale != 1.0


def _group_copy(tr, g):
    return [p.detach().clone() for p in tr.policy.parameter_groups()[g]]


def _same(before, tr, g):
    return all(torch.equal(a, p) for a, p in zip(before, tr.policy.parameter_groups()[g]))


def test_rl_freeze_keeps_the_expert_out_of_the_rl_step_only(make):
    ppo = make(method="ppo", rl_freeze=("expert",), iterations=1)
    expert, lora = _group_copy(ppo, "expert"), _group_copy(ppo, "language_lora")
    ppo.iteration_step()
    assert _same(expert, ppo, "expert") and not _same(lora, ppo, "language_lora")

    tr = make(
        rl_freeze=("expert",), ablation="no-task-weights", iterations=1
    )  # MOSAR: distillation still trains the expert
    _, teachers, _, weights, batch = tr.collect()
    expert, lora = _group_copy(tr, "expert"), _group_copy(tr, "language_lora")
    mb = torch.arange(len(batch))
    tr.rl_step(batch, mb, first=True)
    assert _same(expert, tr, "expert") and not _same(lora, tr, "language_lora")
    students = torch.tensor([i for i in range(len(batch)) if batch.prompts[i] != teachers[int(batch.task[i])]])
    tr.distill_step(batch, students, tr.teacher_targets(batch, students, teachers), {k: 1.0 for k in weights})
    assert not _same(expert, tr, "expert")


def test_rl_freeze_is_validated():
    with pytest.raises(ValueError, match="'vision'"):
        SMOKE_TRAIN.override(rl_freeze=("vision",))
    with pytest.raises(ValueError, match="no policy parameter"):
        SMOKE_TRAIN.override(freeze=("prefix",), rl_freeze=("expert", "language_lora"))
    with pytest.raises(ValueError, match="shared-optimizer"):
        SMOKE_TRAIN.override(ablation="shared-optimizer", rl_freeze=("expert",))


@pytest.mark.parametrize(
    "method,teacher,frozen",
    [("opsd-s", "auto", True), ("opsd-s", "current", False), ("mosar", "auto", False), ("mosar", "frozen", True)],
)
def test_the_teacher_is_the_frozen_base_or_the_current_policy(make, method, teacher, frozen):
    """OPSD-S relabels with the frozen base (the paper's baseline), MOSAR with sg[pi_theta] (Eq. 1);
    ``teacher`` swaps either: after the policy moves, frozen targets stay put, current ones follow."""
    tr = make(method=method, iterations=1, teacher=teacher)
    _, teachers, _, _, batch = tr.collect()
    idx = torch.arange(min(4, len(batch)))

    def targets():
        g = tr.gen.get_state()
        out = tr.teacher_targets(batch, idx, teachers)
        tr.gen.set_state(g)
        return out

    before = targets()
    with torch.no_grad():
        for p in tr.policy.expert.parameters():
            p.add_(0.05 * torch.randn_like(p))
    moved = (targets() - before).abs().max().item()
    assert (moved == 0.0) if frozen else (moved > 1e-4)
    with pytest.raises(ValueError, match="teacher 'frozen' applies to the distilling methods"):
        SMOKE_TRAIN.override(method="ppo", teacher="frozen")
    with pytest.raises(ValueError, match="unknown teacher 'median'"):
        SMOKE_TRAIN.override(method="opsd-s", teacher="median")


def test_a_checkpoint_written_before_the_groups_or_with_opsd_teacher_resumes(tmp_path):
    """Checkpoints from before the config groups are flat, those from before the rename carry ``opsd_teacher``
    (frozen meant what ``auto`` means for OPSD): both read as today's configuration, and a changed field is named."""
    flat = flat_config(SMOKE_TRAIN.to_dict())
    assert "rl" not in flat and flat["clip_eps"] == SMOKE_TRAIN.rl.clip_eps and flat["workers"] == 0
    assert flat_config(flat) == flat  # a flat (pre-group) configuration reads as itself
    old = {**flat, "method": "opsd-s"}
    del old["teacher"]
    frozen, current = (
        flat_config({**old, "opsd_teacher": "frozen"}),
        flat_config({**old, "opsd_teacher": "current"}),
    )
    assert frozen == {**old, "teacher": "auto"} and current["teacher"] == "current" and "opsd_teacher" not in current
    check_same_config(tmp_path, SMOKE_TRAIN, flat)  # the same settings, saved flat: resumes
    with pytest.raises(ValueError, match=r"differs in \['clip_eps'\]"):
        check_same_config(tmp_path, SMOKE_TRAIN, {**flat, "clip_eps": 0.3})


def test_a_run_resumes_from_the_same_base_at_another_path_but_not_from_other_weights(tmp_path):
    """A run's config stores its starting checkpoint as given (a path or a packaged name): with the fingerprint the
    run recorded at its start, the same policy at another path or under a name resumes and other weights are refused
    (even at the same path); a run that recorded none is compared by the two checkpoints' contents today."""
    base = resolve_checkpoint("base")
    a, b, c = (tmp_path / n for n in ("a", "b", "c"))
    for d in (a, b, c):
        shutil.copytree(base, d)
    (c / "config.json").write_text((c / "config.json").read_text().replace("}", ', "unused": 1}', 1))
    fa, fc = policy_fingerprint(a), policy_fingerprint(c)
    assert fa == policy_fingerprint(b) == policy_fingerprint(base) != fc
    saved = {**flat_config(SMOKE_TRAIN.to_dict()), "checkpoint": str(a)}
    for other in (b, "base"):
        check_same_config(tmp_path, SMOKE_TRAIN.override(checkpoint=str(other)), saved, fa, fa)
    with pytest.raises(ValueError, match=r"differs in \['checkpoint'\]"):  # the same path, other weights now
        check_same_config(tmp_path, SMOKE_TRAIN.override(checkpoint=str(a)), saved, fc, fa)
    check_same_config(tmp_path, SMOKE_TRAIN.override(checkpoint="base"), saved)  # none recorded: by contents
    with pytest.raises(ValueError, match=r"differs in \['checkpoint'\]"):
        check_same_config(tmp_path, SMOKE_TRAIN.override(checkpoint=str(c)), saved)
    with pytest.raises(ValueError, match=r"differs in \['checkpoint'\]"):  # the start's files are gone
        check_same_config(
            tmp_path, SMOKE_TRAIN.override(checkpoint="base"), {**saved, "checkpoint": str(tmp_path / "x")}
        )
