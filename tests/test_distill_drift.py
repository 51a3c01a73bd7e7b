"""mosar.diagnostics.distill_drift (benchmarks/distill_drift.py drives it): offline Eq. 2 distillation of a copy
of the base at the base's own states (real MuJoCo, the packaged base, the real text encoder)."""

import copy

import numpy as np
import torch

from mosar.diagnostics import distill_drift as dd
from mosar.eval.run import eval_settings
from mosar.flow.sampling import euler_sample
from mosar.policy.checkpoint import load_policy, packaged_base


class ShiftedTeacher:
    """The base's field carried along y = x + shift (1 - t): from the same x_1 its Euler chunk is the base's
    plus ``shift``, exactly (each Euler step of y is the base's step of x, shifted by shift (1 - t))."""

    def __init__(self, base, shift):
        self.base, self.shift = base, torch.as_tensor(shift, dtype=torch.float32)
        self.chunk_horizon, self.action_dim, self.encode_prefix = (
            base.chunk_horizon,
            base.action_dim,
            base.encode_prefix,
        )

    def velocity(self, prefix, x, t):
        return self.base.velocity(prefix, x - self.shift * (1 - t)[:, None, None], t) - self.shift


def test_distillation_pulls_the_students_chunk_towards_the_teachers():
    base = load_policy(packaged_base()).eval()
    base.requires_grad_(False)
    num_steps, env_cfg = eval_settings(str(packaged_base()), base, time_limit=12)
    states, ref, hold, vision, state, specific = dd.probe(
        base, ["MustardInRightBin"], 1, 7, num_steps, env_cfg, log=lambda m: None
    )
    obs, prompts, noise = states
    assert len(prompts) >= 3 and ref.shape[0] == len(prompts) == len(specific) and specific[0] not in prompts
    shift = np.array([0.0, 0.0, 0.3, 0.0, 0.0], dtype=np.float32)  # 4.8 cm up
    teacher = ShiftedTeacher(base, shift)
    with torch.no_grad():  # the wrapper's chunk is the base's, shifted
        prefix = base.encode_prefix(vision[:1], state[:1], specific[:1])
        x1 = torch.randn(1, base.chunk_horizon, base.action_dim)
        a = euler_sample(lambda x, t: base.velocity(prefix, x, t), x1, num_steps)
        b = euler_sample(lambda x, t: teacher.velocity(prefix, x, t), x1, num_steps)
    assert torch.allclose(b - a, torch.as_tensor(shift).expand_as(a), atol=1e-4)
    student = copy.deepcopy(base)
    _, loss, weight_decay, groups = dd.CONDITIONS["teacher"]
    losses = []
    dd.distill(
        teacher,
        student,
        vision,
        state,
        prompts,
        specific,
        loss,
        weight_decay,
        groups,
        steps=30,
        per_iteration=10,
        lr=1.5e-4,
        num_steps=num_steps,
        seed=0,
        on_report=lambda step, value: losses.append(value),
        report_every=10,
    )
    assert len(losses) == 3
    change = (dd.chunks(student.eval(), states, num_steps) - ref).mean(axis=(0, 1))  # normalised units
    assert change[2] > 0.5 * shift[2], change  # towards the teacher's chunk: fails if a_T ignored the teacher
    assert np.abs(change[[0, 1, 3]]).max() < 0.5 * change[2], change
