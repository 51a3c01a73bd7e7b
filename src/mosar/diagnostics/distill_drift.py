"""Does Eq. 2's distillation, on its own, move a student's chunks further than the teacher's chunk is? At the
base's re-planning states (``mosar.diagnostics.chunk_drift.probe_states``), a copy of the base distilled as
the trainer does it (Eq. 2 or the velocity loss, the frozen base's deterministic chunk under a teacher prompt
as a_T, one AdamW state, the post-training groups), under the conditions ``CONDITIONS``, and the signed change
of its chunks against the base's. Driven by ``benchmarks/distill_drift.py``."""

from __future__ import annotations

import numpy as np
import torch

from mosar.constants import AdamWConfig
from mosar.diagnostics.chunk_drift import SCALE, chunks, probe_states
from mosar.envs.scenes import TASKS
from mosar.flow.distill import distillation_loss, sample_distill_time, velocity_distillation_loss
from mosar.flow.sampling import euler_sample
from mosar.method.optim import clipped_step, make_adamw
from mosar.policy.act import obs_to_torch

#: condition -> (teacher prompt: "specific" | "self", loss: "flow" | "velocity", weight decay, trained groups)
CONDITIONS = {
    "teacher": ("specific", "flow", AdamWConfig().weight_decay, ("language_lora", "prefix", "expert")),
    "self": ("self", "flow", AdamWConfig().weight_decay, ("language_lora", "prefix", "expert")),
    "teacher-velocity": ("specific", "velocity", AdamWConfig().weight_decay, ("language_lora", "prefix", "expert")),
    "teacher-no-decay": ("specific", "flow", 0.0, ("language_lora", "prefix", "expert")),
    "teacher-expert": ("specific", "flow", AdamWConfig().weight_decay, ("expert",)),
    "teacher-language": ("specific", "flow", AdamWConfig().weight_decay, ("language_lora", "prefix")),
}


def signed_change(got: np.ndarray, reference: np.ndarray, hold: np.ndarray) -> dict[str, np.ndarray]:
    """Signed mean change of the executed steps' targets against ``reference``, held and not held (SCALE units)."""
    return {
        name: (got[sel] - reference[sel]).mean(axis=(0, 1)) * SCALE
        for name, sel in (("held", hold), ("not held", ~hold))
    }


def signed_drift(policy, states, reference: np.ndarray, hold: np.ndarray, num_steps: int) -> dict[str, np.ndarray]:
    """``signed_change`` of the policy's chunks at ``states`` (under their own prompts)."""
    return signed_change(chunks(policy, states, num_steps), reference, hold)


def distill(
    base,
    student,
    vision,
    state,
    student_prompts,
    teacher_prompts,
    loss: str,
    weight_decay: float,
    groups: tuple[str, ...],
    steps: int,
    per_iteration: int,
    lr: float,
    num_steps: int,
    seed: int,
    on_report,
    report_every: int,
) -> None:
    """``steps`` AdamW steps of the distillation objective on every state (one minibatch)."""
    gen = torch.Generator().manual_seed(seed)
    params = [p for g in groups for p in student.parameter_groups()[g]]
    for p in student.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = make_adamw(params, lr, AdamWConfig(weight_decay=weight_decay))
    shape = (len(student_prompts), base.chunk_horizon, base.action_dim)
    with torch.no_grad():  # the frozen teacher's prefix at fixed inputs: computed once
        tprefix = base.encode_prefix(vision, state, teacher_prompts)
    teacher_field = lambda x, tt: base.velocity(tprefix, x, tt)  # noqa: E731
    targets = None
    for step in range(steps):
        if step % per_iteration == 0:  # a_T = sg[pi_base(o, p_T; x_1)], fresh x_1
            with torch.no_grad():
                targets = euler_sample(teacher_field, torch.randn(shape, generator=gen), num_steps)
        eps, t = torch.randn(shape, generator=gen), sample_distill_time(shape[0], gen)
        prefix = student.encode_prefix(vision, state, student_prompts)
        field = lambda x, tt: student.velocity(prefix, x, tt)  # noqa: E731
        if loss == "velocity":  # the loss evaluates the teacher's field without gradient
            per = velocity_distillation_loss(field, teacher_field, targets, eps, t)
        else:
            per = distillation_loss(field, targets, eps, t)
        opt.zero_grad(set_to_none=True)
        per.mean().backward()
        clipped_step(opt, AdamWConfig().max_grad_norm)
        if (step + 1) % report_every == 0:
            on_report(step + 1, float(per.detach().mean()))


def probe(base, tasks, episodes: int, seed: int, num_steps: int, env_cfg, log=print):
    """The base's re-planning states on ``tasks`` as distillation inputs: ((obs, prompts, x_1), the base's
    chunks there, held mask, vision features, proprio state, each state's teacher (specific) prompt)."""
    obs, prompts, noise, hold, ref, task_of = [], [], [], [], [], []
    for task in tasks:
        st = probe_states(base, task, episodes, seed, num_steps, env_cfg)
        obs += st[0]
        prompts += st[1]
        noise += st[2]
        hold += st[3]
        ref.append(st[4])
        task_of += [task] * len(st[1])
        log(f"{task}: {len(st[1])} states, held at {100 * np.mean(st[3]):.0f} %")
    with torch.no_grad():
        cams = [obs_to_torch(o, base.cfg.cameras) for o in obs]
        vision = torch.cat([base.encode_vision(im) for im, _ in cams])
        state = torch.cat([s for _, s in cams])
    specific = [TASKS[t].instructions["specific"] for t in task_of]
    return (obs, prompts, noise), np.concatenate(ref), np.asarray(hold), vision, state, specific
