"""The two AdamW states of Eq. 11 are distinct and step independently; the preset is Table A1."""

import dataclasses

import pytest
import torch

from mosar.constants import PAPER_REALM, PAPER_ROBOLAB, get_preset
from mosar.method.optim import clipped_step, make_optimizer_pair, rms_gradient, set_lr


def _model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))


def test_two_states_are_distinct_and_step_independently():
    model = _model()
    params = list(model.parameters())
    opt_r, opt_d = make_optimizer_pair([{"params": params}], [{"params": params}], 1e-3, 5e-4)
    assert opt_r.defaults["betas"] == (0.9, 0.95) and opt_r.defaults["eps"] == 1e-8
    assert opt_r.defaults["weight_decay"] == 0.01 and opt_d.defaults["weight_decay"] == 0.01
    x = torch.randn(16, 4)
    model(x).pow(2).mean().backward()
    clipped_step(opt_r)
    assert all(p in opt_r.state for p in params) and not opt_d.state
    snap_r = {id(p): opt_r.state[p]["exp_avg"].clone() for p in params}
    (model(x) - 1).abs().mean().backward()
    clipped_step(opt_d)
    for p in params:
        assert opt_r.state[p]["exp_avg"] is not opt_d.state[p]["exp_avg"]
        assert torch.equal(opt_r.state[p]["exp_avg"], snap_r[id(p)])  # psi_R untouched by U_D
        assert int(opt_r.state[p]["step"]) == 1 and int(opt_d.state[p]["step"]) == 1
    assert rms_gradient(opt_r) > 0 and rms_gradient(opt_d) > 0


def test_clipping_to_unit_norm_each_step():
    p = torch.nn.Parameter(torch.zeros(3))
    opt_r, _ = make_optimizer_pair([{"params": [p]}], [{"params": [p]}], 1.0, 1.0)
    p.grad = torch.tensor([30.0, 40.0, 0.0])
    norm = clipped_step(opt_r, 1.0)
    assert norm == pytest.approx(50.0)
    assert opt_r.state[p]["exp_avg"].norm().item() == pytest.approx(0.1 * 1.0, rel=1e-5)  # (1-beta1) * clipped grad
    p.grad = torch.tensor([float("nan"), 0.0, 0.0])
    with pytest.raises(FloatingPointError):
        clipped_step(opt_r, 1.0)


def test_set_lr_with_group_scale():
    p, q = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt, _ = make_optimizer_pair([{"params": [p]}, {"params": [q], "lr_scale": 40.0}], [{"params": [p]}], 1.0, 1.0)
    set_lr(opt, 2.5e-6)
    assert opt.param_groups[0]["lr"] == pytest.approx(2.5e-6) and opt.param_groups[1]["lr"] == pytest.approx(1e-4)


def test_paper_preset_values():
    c = PAPER_ROBOLAB
    assert (c.num_denoise_steps, c.stochastic_window, c.noise_level) == (10, 3, 0.5)
    assert c.rollout_batch == 3840 and c.minibatch_size == 1920 and c.optimizer_steps_per_iteration == 32
    assert (c.gate.tau_lo, c.gate.tau_hi, c.gate.zeta, c.gate.g_mid) == (0.10, 0.30, 0.75, 5.5)
    assert (c.clip_eps, c.dual_clip, c.value_clip, c.alpha_s) == (0.2, 3.0, 0.2, 0.1)
    assert c.eta_0 == 2.5e-6 and c.value_lr == 1e-4 and c.adamw.max_grad_norm == 1.0
    assert (PAPER_REALM.gate.tau_lo, PAPER_REALM.gate.tau_hi) == (0.15, 0.45)
    assert PAPER_REALM.num_envs == 32 and PAPER_REALM.optimizer_steps_per_iteration == 32
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.eta_0 = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        get_preset("nope")
    with pytest.raises(ValueError, match="student split"):
        dataclasses.replace(c, student_env_split=(6, 5, 4))
