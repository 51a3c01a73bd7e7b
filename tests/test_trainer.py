"""The trainer on the real env and a real (tiny, untrained) built-in VLA, smoke preset."""

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import torch

from mosar.method.config import PRESETS, RUN_LABELS, SMOKE_TRAIN, TrainConfig, flat_config, train_preset
from mosar.method.trainer import NonFiniteLoss, Trainer

RESULTS = Path(__file__).resolve().parents[1] / "results"


def _cfg(base, tmp_path, **kw):
    return SMOKE_TRAIN.override(checkpoint=base, out=str(tmp_path / "run"), threads=1, **kw)


@pytest.mark.parametrize(
    "method,ablation",
    [
        ("mosar", "none"),
        ("ppo", "none"),
        ("grpo", "none"),
        ("opsd-s", "none"),
        ("opsd-m", "none"),
        ("mosar", "shared-optimizer"),
        ("mosar", "no-task-weights"),
        ("mosar", "no-rl"),
    ],
)
def test_every_method_runs_two_smoke_iterations(tiny_base, tmp_path, method, ablation):
    tr = Trainer(_cfg(tiny_base, tmp_path, method=method, ablation=ablation))
    try:
        history = tr.run()
    finally:
        tr.close()
    assert [m["iteration"] for m in history] == [0, 1]
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2
    m = json.loads(lines[-1])
    for key in (
        "time/rollout",
        "time/rl",
        "time/teacher_targets",
        "time/distill",
        "s",
        "eta_D",
        "rms_grad_R",
        "rms_grad_D",
    ):
        assert key in m
    for task in SMOKE_TRAIN.tasks:
        assert f"{task}/w" in m and f"{task}/r_T_raw" in m
    if tr.cfg.uses_rl:
        assert m["first_minibatch_ratio_dev"] < 1e-3
    assert (tmp_path / "run" / "latest").read_text() == "iter_0002"


def test_teacher_targets_follow_each_rl_step(tiny_base, tmp_path):
    tr = Trainer(_cfg(tiny_base, tmp_path, ablation="no-task-weights", iterations=1))
    try:
        tr.iteration_step()
        per_mb = [e for e in tr.events if e[1] == 0]
        kinds = [e[0] for e in per_mb]
        # every minibatch: RL step, then teacher targets at theta_{i+1/2}, then the distillation step
        assert kinds[:3] == ["rl", "targets", "distill"] and kinds.count("rl") == kinds.count("targets") == kinds.count(
            "distill"
        )
        # the targets are recomputed from the current parameters: an RL step changes them
        _, teachers, _, _, batch = tr.collect()
        idx = torch.nonzero(batch.is_student).flatten()[:4]
        g = tr.gen.get_state()
        before = tr.teacher_targets(batch, idx, teachers)
        tr.rl_step(batch, torch.arange(len(batch)), first=False)
        tr.gen.set_state(g)
        after = tr.teacher_targets(batch, idx, teachers)
        tr.gen.set_state(g)
        again = tr.teacher_targets(batch, idx, teachers)
        assert not torch.equal(before, after)
        assert torch.equal(after, again)
    finally:
        tr.close()


def test_two_optimizer_states_each_step_once_per_minibatch(tiny_base, tmp_path):
    tr = Trainer(_cfg(tiny_base, tmp_path, ablation="no-task-weights", iterations=1))
    try:
        tr.iteration_step()
        assert tr.opt_r is not tr.opt_d
        p = next(q for q in tr.policy.expert.parameters())
        sr, sd = tr.opt_r.state[p], tr.opt_d.state[p]
        n_mb = SMOKE_TRAIN.rl.epochs * SMOKE_TRAIN.rl.num_minibatches
        assert int(sr["step"]) == n_mb and int(sd["step"]) == n_mb
        assert sr["exp_avg"] is not sd["exp_avg"] and not torch.equal(sr["exp_avg_sq"], sd["exp_avg_sq"])
        v = next(iter(tr.policy.value_head.parameters()))
        assert v in tr.opt_r.state and v not in tr.opt_d.state  # value head: RL step only
    finally:
        tr.close()


def test_zero_weight_task_gives_no_distillation_gradient(tiny_base, tmp_path):
    tr = Trainer(_cfg(tiny_base, tmp_path, ablation="no-task-weights", iterations=1))
    try:
        _, teachers, _, _, batch = tr.collect()
        idx = torch.nonzero(batch.is_student).flatten()
        assert set(batch.task[idx].tolist()) == {0, 1}
        targets = tr.teacher_targets(batch, idx, teachers)
        weights = {0: 0.0, 1: 1.0}
        params = [p for p in tr.policy.parameters() if p.requires_grad]
        start = [p.detach().clone() for p in params]
        opt_state = {k: v for k, v in tr.opt_d.state_dict().items()}

        def update(tgt):
            for p, s in zip(params, start):
                p.data.copy_(s)
            tr.opt_d.load_state_dict(opt_state)
            g = torch.Generator().manual_seed(0)
            tr.gen = g
            tr.distill_step(batch, idx, tgt, weights)
            return [p.detach().clone() for p in params]

        a = update(targets)
        changed = targets.clone()
        changed[batch.task[idx] == 0] += 5.0  # wildly different targets for the w = 0 task
        b = update(changed)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        changed1 = targets.clone()
        changed1[batch.task[idx] == 1] += 5.0
        c = update(changed1)
        assert not all(torch.equal(x, y) for x, y in zip(a, c))
    finally:
        tr.close()


def test_resume_reproduces_the_next_iteration(tiny_base, tmp_path):
    def run(out, iterations, resume=False):
        cfg = SMOKE_TRAIN.override(
            checkpoint=tiny_base,
            out=str(out),
            threads=1,
            iterations=iterations,
            resume=resume,
            ablation="no-task-weights",
        )
        tr = Trainer(cfg)
        try:
            return tr.run()
        finally:
            tr.close()

    full = run(tmp_path / "a", 3)
    run(tmp_path / "b", 2)
    resumed = run(tmp_path / "b", 3, resume=True)
    assert [m["iteration"] for m in resumed] == [2]
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("time/")}
    assert strip(resumed[0]) == strip(full[2])
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [0, 1, 2]
    with pytest.raises(ValueError, match="--resume"):
        Trainer(SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(tmp_path / "a"), threads=1)).run()


def test_bad_config_is_refused_before_any_rollout(tiny_base, tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        TrainConfig(method="dpo")
    with pytest.raises(ValueError, match="student split"):
        SMOKE_TRAIN.override(student_env_split=(1, 2))
    with pytest.raises(ValueError, match="unknown task"):
        replace(SMOKE_TRAIN, tasks=("Nope",))
    with pytest.raises(ValueError, match="ablation"):
        replace(SMOKE_TRAIN, method="ppo", ablation="no-rl")
    with pytest.raises(FileNotFoundError, match="no policy checkpoint"):
        Trainer(replace(SMOKE_TRAIN, checkpoint=str(tmp_path / "missing"), out=str(tmp_path / "r")))


def test_non_finite_loss_stops_and_keeps_the_last_checkpoint(tiny_base, tmp_path):
    tr = Trainer(_cfg(tiny_base, tmp_path, iterations=3))
    try:
        tr.iteration_step()
        tr.save()
        with torch.no_grad():
            next(tr.policy.expert.parameters()).fill_(float("nan"))
        with pytest.raises(NonFiniteLoss):
            tr.iteration_step()
        assert (tmp_path / "run" / "latest").read_text() == "iter_0001"
    finally:
        tr.close()


def test_first_minibatch_ratio_check_catches_off_policy_logprobs(tiny_base, tmp_path):
    tr = Trainer(_cfg(tiny_base, tmp_path, method="ppo", iterations=1))
    try:
        batch = tr.collect()[-1]
        batch.logp = batch.logp + 0.5  # as if the rollout had used another precision or parameters
        with pytest.raises(RuntimeError, match="ratio check"):
            tr.rl_step(batch, torch.arange(len(batch)), first=True)
    finally:
        tr.close()


@pytest.mark.parametrize("size", list(PRESETS))
def test_every_run_label_builds_at_every_size(size):
    """`mosar train SIZE:LABEL` is a valid configuration for every size and label (none refused)."""
    for label in RUN_LABELS:
        cfg = train_preset(f"{size}:{label}")
        assert (cfg.method, cfg.ablation) == RUN_LABELS[label][:2]


def test_ppo_climb_is_the_milestones_setting_but_for_what_the_preset_scales():
    """``cpu:ppo-climb`` against the committed milestone run's config (results/ppo_milestone/fpo_critic/sauce):
    every field equal but the ones ``climb_overrides`` scales to the study and says so."""
    milestone = flat_config(json.loads((RESULTS / "ppo_milestone/fpo_critic/sauce/train_config.json").read_text()))
    ours = flat_config(json.loads(json.dumps(asdict(train_preset("cpu:ppo-climb")))))
    scaled = {"checkpoint", "out", "tensorboard", "tasks", "iterations", "envs_per_task", "rollout_waves"}
    scaled |= {"probe_per_cell", "rl_prompts", "rl_freeze"}  # 16 per cell; dealt over the waves; + prefix (frozen)
    differ = sorted(k for k in milestone.keys() | ours.keys() if k not in scaled and milestone.get(k) != ours.get(k))
    assert differ == []
    assert ours["rl_freeze"] == ["language_lora", "prefix"] and "prefix" in ours["freeze"]


@pytest.mark.parametrize("label", ["ppo-climb", "grpo-climb", "mosar-climb"])
def test_the_climbing_rl_labels_train_at_smoke_size(tiny_base, tmp_path, label):
    """The milestone's RL setting inside each study method (issue 43 part 4) runs end to end past the critic's
    warm-up: several rollout waves into one update, the flow ratio over Euler rollouts, the critic fitted (PPO,
    MOSAR), the drift cap; under constant advantages (a gradient whatever the smoke episodes' outcomes) its RL
    step moves the expert and leaves the language LoRA where it was (PPO / GRPO: nothing else trains it)."""
    cfg = train_preset(f"smoke:{label}")
    fit = {"value_fit_steps": 20} if cfg.uses_value else {}
    cfg = cfg.override(
        checkpoint=tiny_base, out=str(tmp_path / "run"), threads=1, iterations=2, rollout_waves=2, **fit
    ).override(advantage_control="constant")
    tr = Trainer(cfg, progress=False)
    try:
        tr.iteration_step()  # PPO / MOSAR: the critic's warm-up
        groups = tr.policy.parameter_groups()
        lora, expert = ([p.detach().clone() for p in groups[g]] for g in ("language_lora", "expert"))
        m = tr.iteration_step()
        groups = tr.policy.parameter_groups()
        moved = lambda g, before: any(not torch.equal(a, p) for a, p in zip(before, groups[g]))
        assert moved("expert", expert), "the RL step trains the action expert"
        if label != "mosar-climb":
            assert not moved("language_lora", lora), "the RL step leaves the language LoRA"
    finally:
        tr.close()
    assert "drift_uncapped" in m and m["eta_R"] > 0
    if cfg.uses_value:
        assert "value_fit_explained_variance" in m
