"""Method pieces: the task gate (Eqs. 6-8) and the optimizer pair (Eq. 11)."""

from mosar.method.gate import (
    GateConfig,
    TaskGate,
    TaskGateState,
    ema,
    gap_standard_error,
    gap_weight,
    rise_fall,
    tau_lo_from_budget,
    teacher_brake,
)
from mosar.method.optim import AdamWConfig, clipped_step, make_adamw, make_optimizer_pair, rms_gradient, set_lr

__all__ = [
    "AdamWConfig",
    "GateConfig",
    "TaskGate",
    "TaskGateState",
    "clipped_step",
    "ema",
    "gap_standard_error",
    "gap_weight",
    "make_adamw",
    "make_optimizer_pair",
    "rise_fall",
    "rms_gradient",
    "set_lr",
    "tau_lo_from_budget",
    "teacher_brake",
]
