"""The per-update trust region (``drift_cap``): an update that moves the probe's Euler chunk by more than the cap is
scaled back until it does not, the value head left alone; below the cap nothing changes."""

import pytest
import torch

from mosar.method.config import SMOKE_TRAIN
from mosar.method.drift import shrink_update
from mosar.method.trainer import Trainer
from mosar.rl.schedule import controller_update

PPO_SMOKE = SMOKE_TRAIN.override(
    method="ppo",
    tasks=("LargerObjectRaisinBoxInBin",),
    envs_per_task=8,
    controller="drift",
    baseline_controller=True,
    baseline_lr=2e-4,  # a step far above the cap below
    iterations=1,
)
PPO_BOUNDS = (PPO_SMOKE.step.controller_max_factor, PPO_SMOKE.step.scale_min, PPO_SMOKE.step.scale_max)


def _one_iteration(tmp_path, name: str, **fields) -> dict:
    trainer = Trainer(PPO_SMOKE.override(out=str(tmp_path / name), **fields), progress=False)
    try:
        return trainer.iteration_step() | {"s_next": trainer.scale}  # s_next: the controller's s for the next one
    finally:
        trainer.close()


def test_shrink_update_interpolates_toward_the_snapshot():
    p = torch.nn.Parameter(torch.tensor([1.0, 3.0]))
    before = {"g": [torch.tensor([0.0, 1.0])]}
    shrink_update(before, {"g": [p]}, 0.25)
    assert torch.allclose(p.detach(), torch.tensor([0.25, 1.5]))


@pytest.mark.slow
def test_an_update_above_the_cap_is_scaled_back_and_the_value_head_is_not(tmp_path):
    free = _one_iteration(tmp_path, "free")
    cap = free["drift"] / 20
    target = free["drift"] / 4  # between the capped drift and the update's own
    capped = _one_iteration(tmp_path, "capped", drift_cap=cap, drift_target=target)
    # the same update before the cap (one seed, one machine), then scaled back to the cap
    assert capped["drift_uncapped"] == pytest.approx(free["drift"], rel=1e-3)
    assert capped["drift"] <= cap * 1.05 and capped["drift_cap_factor"] < 0.5
    assert capped["update_norm/expert"] == pytest.approx(
        capped["drift_cap_factor"] * free["update_norm/expert"], rel=0.02
    )
    assert capped["update_norm/value"] == pytest.approx(free["update_norm/value"], rel=1e-3)
    # the controller sets the next step from the update's own drift, not the capped one: reading the capped drift
    # (below its target) it would raise s while the cap cuts every update back (issue 43's crossfit_cap run)
    assert capped["s_next"] == pytest.approx(
        controller_update(1.0, capped["drift_uncapped"], target, *PPO_BOUNDS), rel=1e-6
    )
    assert capped["s_next"] < 1.0
    loose = _one_iteration(tmp_path, "loose", drift_cap=free["drift"] * 2)
    assert loose["drift_cap_factor"] == 1.0 and loose["drift"] == pytest.approx(free["drift"], rel=1e-3)


def test_a_cap_without_the_probe_is_refused():
    with pytest.raises(ValueError, match="drift_cap"):
        PPO_SMOKE.override(drift_cap=1e-4, probe_per_cell=0)
    with pytest.raises(ValueError, match="drift_cap"):
        PPO_SMOKE.override(drift_cap=-1.0)
