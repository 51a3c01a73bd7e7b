"""Flow-matching maths: samplers (Eqs. A1-A3, App. B.3) and the distillation loss (Eqs. 2, 9)."""

from mosar.flow.distill import (
    distillation_loss,
    sample_distill_time,
    velocity_distillation_loss,
    weighted_distillation_objective,
)
from mosar.flow.sampling import (
    HybridSample,
    euler_sample,
    euler_step,
    flow_target,
    gaussian_logprob,
    hybrid_sample,
    interpolate,
    sde_mean_std,
    sde_sigma,
    step_times,
    transition_logprob,
)

__all__ = [
    "HybridSample",
    "distillation_loss",
    "euler_sample",
    "euler_step",
    "flow_target",
    "gaussian_logprob",
    "hybrid_sample",
    "interpolate",
    "sample_distill_time",
    "sde_mean_std",
    "sde_sigma",
    "step_times",
    "transition_logprob",
    "velocity_distillation_loss",
    "weighted_distillation_objective",
]
