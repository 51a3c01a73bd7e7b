"""The RL step's optional anchor (``rl_anchor`` = beta): beta times the per-step KL of the policy's denoising
kernels to the frozen base's, under each sample's own prompt or the task's teacher prompt. Not in the paper;
off (0) by default."""

import pytest
import torch

from mosar.envs.scenes import TASKS
from mosar.flow.distill import sample_distill_time
from mosar.flow.sampling import interpolate
from mosar.method.config import TrainConfig


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"rl_anchor": -1.0}, "rl_anchor must be a finite number >= 0, got -1.0"),
        ({"rl_anchor": float("nan")}, "got nan"),
        ({"rl_anchor": 1.0, "method": "opsd-s"}, "'opsd-s' does not take"),
        ({"rl_anchor": 1.0, "ablation": "no-rl"}, r"'mosar' \(no-rl\) does not take"),
        ({"anchor_prompt": "student"}, "unknown anchor_prompt 'student'"),
        ({"anchor_scope": "lora"}, "unknown anchor_scope 'lora'"),
        ({"anchor_prompt": "teacher"}, "rl_anchor 0 turns off"),
        ({"anchor_scope": "expert"}, "rl_anchor 0 turns off"),
    ],
)
def test_bad_anchor_is_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig().override(**kw)


def _independent_anchor(tr, batch, mb, eps, t, prompts):
    """mean over the minibatch of 1/(HD) ||v_theta(x_t, t | o, p) - v_base(x_t, t | o, p)||^2, x_t = t eps + (1 - t) a."""
    x_t = interpolate(batch.actions[mb], eps, t)
    with torch.no_grad():
        v = {}
        for name, pol in (("policy", tr.policy), ("base", tr.reference)):
            prefix = pol.encode_prefix(batch.vision[mb], batch.state[mb], prompts)
            v[name] = pol.velocity(prefix, x_t, t)
    return float((v["policy"] - v["base"]).pow(2).flatten(1).mean(-1).mean())


@pytest.mark.parametrize(
    "method, anchor_prompt, scope",
    [("ppo", "own", "all"), ("mosar", "own", "all"), ("mosar", "teacher", "all"), ("mosar", "teacher", "expert")],
)
def test_anchor_is_the_velocity_kl_to_the_frozen_base(make, method, anchor_prompt, scope):
    tr = make(method=method, rl_anchor=3.0, anchor_prompt=anchor_prompt, anchor_scope=scope)
    _, _, _, _, batch = tr.collect()
    mb = torch.arange(len(batch))
    assert tr.rl_step(batch, mb, first=True)["anchor_loss"] < 1e-10  # the policy is the base: no KL
    with torch.no_grad():  # move the policy off the base
        for p in tr.policy.expert.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    gen = torch.Generator()
    gen.set_state(tr.gen.get_state())  # the draws rl_step makes next
    eps = torch.randn(batch.actions[mb].shape, generator=gen)
    t = sample_distill_time(len(mb), gen)
    own = [batch.prompts[i] for i in mb.tolist()]
    teacher = [TASKS[tr.cfg.tasks[int(k)]].instructions["specific"] for k in batch.task[mb]]
    expected = _independent_anchor(tr, batch, mb, eps, t, own if anchor_prompt == "own" else teacher)
    other = _independent_anchor(tr, batch, mb, eps, t, teacher if anchor_prompt == "own" else own)
    assert expected > 1e-6 and abs(other - expected) > 1e-3 * expected  # the two prompts give different terms
    assert tr.rl_step(batch, mb, first=False)["anchor_loss"] == pytest.approx(expected, rel=1e-5)


def test_anchor_holds_the_policy_near_the_base(make):
    """Random advantages at a high rate carry the deterministic chunk away from the base's (the probe's
    drift_total); the anchor pulls it back."""
    far = {}
    for beta in (0.0, 100.0):
        tr = make(
            method="ppo",
            rl_anchor=beta,
            advantage_control="random",
            baseline_lr=1e-3,
            epochs=6,
            iterations=3,
            cosine_floor=1.0,
        )
        far[beta] = [tr.iteration_step()["drift_total"] for _ in range(3)]
    assert far[100.0][-1] < 0.2 * far[0.0][-1], far


@pytest.mark.parametrize("scope", ["all", "expert"])
@pytest.mark.parametrize("anchor_prompt", ["own", "teacher"])
def test_anchor_scope_sets_which_groups_its_gradient_reaches(make, scope, anchor_prompt):
    """With anchor_scope expert the anchor's gradient reaches the action expert and nothing of the language
    pathway (LoRA, prefix); with all it reaches both. The anchor alone: no actor or value loss."""
    tr = make(method="ppo", rl_anchor=1.0, anchor_prompt=anchor_prompt, anchor_scope=scope, freeze=())
    _, _, _, _, batch = tr.collect()
    mb = torch.arange(len(batch))
    with torch.no_grad():  # off the base, so the KL has a gradient
        for p in tr.policy.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=torch.Generator().manual_seed(5)))
    tr.policy.zero_grad(set_to_none=True)
    own = [batch.prompts[i] for i in mb.tolist()]
    tr.anchor.loss(
        tr.policy, batch, mb, tr.policy.encode_prefix(batch.vision[mb], batch.state[mb], own), own, tr.gen
    ).backward()
    groups = tr.policy.parameter_groups()
    reached = {
        g: sum(float(p.grad.abs().sum()) for p in groups[g] if p.grad is not None)
        for g in ("expert", "language_lora", "prefix")
    }
    assert reached["expert"] > 0, reached
    if scope == "expert":
        assert reached["language_lora"] == 0 and reached["prefix"] == 0, reached
    else:
        assert reached["language_lora"] > 0 and reached["prefix"] > 0, reached
