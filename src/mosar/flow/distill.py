"""On-policy self-distillation loss for flow policies (Eq. 2), the velocity-matching form of the per-step
KL it stands in for, and the task-weighted batch objective (Eq. 9)."""

from __future__ import annotations

import torch
from torch import Tensor

from mosar.flow.sampling import VelocityFn, flow_target, interpolate

#: Parameters of the distillation time distribution t ~ Beta(1.5, 1) (Eq. 2, Table A1).
DISTILL_TIME_ALPHA = 1.5
DISTILL_TIME_BETA = 1.0


def sample_distill_time(
    batch: int,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    alpha: float = DISTILL_TIME_ALPHA,
) -> Tensor:
    """Draw ``t ~ Beta(alpha, 1)`` (Eq. 2: Beta(1.5, 1)) by inverse CDF, ``t = u^(1/alpha)``.

    The CDF of Beta(alpha, 1) is ``t^alpha`` on [0, 1], so this is exact and takes a generator
    (``torch.distributions.Beta`` does not), which keeps runs reproducible. Returns ``(B,)`` fp32.
    """
    u = torch.rand(batch, generator=generator, device=device, dtype=torch.float32)
    return u.pow(1.0 / alpha)


def distillation_loss(velocity_fn: VelocityFn, teacher_actions: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """Per-sample distillation loss (Eq. 2).

    ``l_D = 1/(HD) * || v(t eps + (1 - t) a_T, t | o, p_S) - (eps - a_T) ||^2`` for one draw of
    ``(t, eps)`` per sample. The teacher action ``a_T`` is held constant (detached here, whatever
    the caller passes). ``velocity_fn`` is the *student* field (conditioned on the student prompt).
    Returns ``(B,)`` float32.
    """
    a_t = teacher_actions.detach()
    x_t = interpolate(a_t, noise, t)
    v = velocity_fn(x_t, t)
    err = (v.to(torch.float32) - flow_target(a_t, noise).to(torch.float32)).pow(2)
    return err.flatten(1).mean(-1)  # mean over H x D == sum / (H D)


def velocity_distillation_loss(
    student_fn: VelocityFn, teacher_fn: VelocityFn, teacher_actions: Tensor, noise: Tensor, t: Tensor
) -> Tensor:
    """Per-sample velocity-matching distillation loss: the per-step KL that Eq. 2 is a surrogate for.

    Sec. 4.1 ("Self-distillation for flow policies"): with the sampler's Gaussian transitions (App. B.1)
    the per-step KL between the teacher's and the student's kernels reduces to a squared error between
    their means, and at one point ``x_t`` both means are the same affine function of the velocity. So
    ``l_V = 1/(HD) * || v(x_t, t | o, p_S) - sg[v(x_t, t | o, p_T)] ||^2`` with
    ``x_t = t eps + (1 - t) a_T`` (Eq. 2's points). Unlike Eq. 2 it is exactly zero, with zero
    gradient, where the student's field equals the teacher's: it moves the student prompt's field
    towards the teacher prompt's, and does not fit the field to its own Euler samples.
    ``teacher_fn`` is evaluated without gradient. Returns ``(B,)`` float32.
    """
    a_t = teacher_actions.detach()
    x_t = interpolate(a_t, noise, t)
    with torch.no_grad():
        v_teacher = teacher_fn(x_t, t).to(torch.float32)
    err = (student_fn(x_t, t).to(torch.float32) - v_teacher).pow(2)
    return err.flatten(1).mean(-1)


def weighted_distillation_objective(per_sample_loss: Tensor, sample_weights: Tensor) -> Tensor:
    """Task-weighted distillation objective over the student samples of a (mini-)batch (Eq. 9).

    ``L_D = 1/|B^S| * sum_k w_k * sum_{z in B^S_k} l_D(z)``: ``sample_weights`` holds
    ``w_{k(z)}`` for each student sample ``z``; ``|B^S|`` counts all student samples, including
    those whose task weight is zero (they contribute no gradient).
    """
    if per_sample_loss.shape != sample_weights.shape:
        raise ValueError(f"loss shape {tuple(per_sample_loss.shape)} != weight shape {tuple(sample_weights.shape)}")
    n = per_sample_loss.numel()
    if n == 0:
        return per_sample_loss.new_zeros(())
    return (sample_weights.to(per_sample_loss.dtype) * per_sample_loss).sum() / n
