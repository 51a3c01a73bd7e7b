"""Discrepancy-weighted task gate (Sec. 4.2, Eqs. 6-8, App. A.2).

Per task k the gate smooths the teacher and student success rates, tracks the running maximum of the
smoothed teacher rate, and turns the gap into a distillation weight ``w_k = lambda_k / g_mid``.
It is updated once per iteration, after the rollouts, and held fixed while the batch is optimised.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from mosar.constants import GateConfig


def ema(previous: float | None, measurement: float, alpha: float) -> float:
    """Exponential moving average with weight ``alpha`` on the previous value (App. A.2,
    ``alpha_ema`` of Table A1), initialised by the first measurement."""
    if previous is None:
        return float(measurement)
    return alpha * previous + (1.0 - alpha) * float(measurement)


def gap_weight(delta: float, tau_lo: float, tau_hi: float, g_min: float, g_max: float) -> float:
    """Gap term g(Delta) of Eq. 6: 0 below ``tau_lo``; from ``g_min`` at ``tau_lo`` rising linearly
    to ``g_max`` at ``tau_hi``, then saturated."""
    if delta < tau_lo:
        return 0.0
    return g_min + (g_max - g_min) * min(1.0, (delta - tau_lo) / (tau_hi - tau_lo))


def teacher_brake(r_teacher: float, r_max: float, zeta: float) -> float:
    """Teacher brake b_k of Eq. 7: ``clip((r_T / r_max - zeta) / (1 - zeta), 0, 1)``; ``b = 1``
    while ``r_max = 0`` (App. A.2)."""
    if r_max <= 0.0:
        return 1.0
    return min(max((r_teacher / r_max - zeta) / (1.0 - zeta), 0.0), 1.0)


def rise_fall(previous: float, target: float, alpha_up: float) -> float:
    """Weight update of Eq. 8, ``lambda <- min(lambda*, alpha_up * lambda + (1 - alpha_up) * lambda*)``:
    an increase moves a fraction ``1 - alpha_up`` of the way, a decrease is immediate."""
    return min(target, alpha_up * previous + (1.0 - alpha_up) * target)


def gap_standard_error(episodes_per_condition: int, success_rate: float = 0.5, alpha_ema: float | None = 0.5) -> float:
    """Standard error of the smoothed gap ``Delta = r_T - r_S`` (App. A.2), which sets ``tau_lo``.

    Each rate is a mean of ``n`` Bernoulli(p) episodes, variance ``p (1 - p) / n``; the gap of two
    independent rates has twice that. The EMA of i.i.d. measurements with weight ``a`` on the
    previous value has stationary variance ``(1 - a) / (1 + a)`` times that of one measurement
    (sum of ``(1 - a)^2 a^(2j)``), i.e. 1/3 at ``a = 0.5``. ``alpha_ema=None`` gives the raw SE.

    16 episodes, p = 0.5, a = 0.5: ``sqrt(2 * 0.25 / 16 / 3) = 0.102`` -> the paper's 0.10.
    8 episodes (REALM): ``sqrt(2 * 0.25 / 8 / 3) = 0.144`` -> 0.15 on the paper's 0.05 grid.
    (Without smoothing the SEs would be 0.177 and 0.25, so the paper's values include it.)
    """
    if episodes_per_condition < 1 or not 0.0 <= success_rate <= 1.0:
        raise ValueError(f"need episodes >= 1 and 0 <= p <= 1, got {episodes_per_condition}, {success_rate}")
    var_gap = 2.0 * success_rate * (1.0 - success_rate) / episodes_per_condition
    if alpha_ema is not None:
        var_gap *= (1.0 - alpha_ema) / (1.0 + alpha_ema)
    return math.sqrt(var_gap)


def tau_lo_from_budget(
    episodes_per_condition: int, success_rate: float = 0.5, alpha_ema: float | None = 0.5, grid: float = 0.05
) -> float:
    """``tau_lo`` = one standard error of the smoothed gap, rounded to ``grid`` (App. A.2, A.6):
    16 episodes -> 0.10 (RoboLab), 8 episodes -> 0.15 (REALM). ``tau_hi = 3 tau_lo``."""
    se = gap_standard_error(episodes_per_condition, success_rate, alpha_ema)
    return round(round(se / grid) * grid, 10) if grid > 0 else se


@dataclass
class TaskGateState:
    """Running statistics of one task (Alg. 1 "running statistics")."""

    r_teacher: float | None = None  # smoothed teacher success rate r_k^T
    r_student: float | None = None  # smoothed pooled student success rate r_k^S
    r_max: float = 0.0  # running max of r_k^T
    lam: float | None = None  # lambda_k; None means "not yet measured" (= g_mid)
    # derived each update, kept for logging
    delta: float = 0.0
    brake: float = 1.0
    lam_star: float = 0.0


@dataclass
class TaskGate:
    """The gate over K tasks: ``update`` once per iteration with the rollout success rates."""

    config: GateConfig = field(default_factory=GateConfig)
    states: dict[str, TaskGateState] = field(default_factory=dict)

    def lam(self, task: str) -> float:
        state = self.states.get(task)
        return self.config.g_mid if state is None or state.lam is None else state.lam

    def weight(self, task: str) -> float:
        """``w_k = lambda_k / g_mid`` (Sec. 4.2); 1 before the first measurement."""
        return self.lam(task) / self.config.g_mid

    def update(self, task: str, teacher_rate: float, student_rate: float) -> float:
        """One gate step for task ``task`` (Alg. 1 lines 5-7) from this iteration's rollout success
        rates; returns the new ``w_k``."""
        for name, rate in (("teacher_rate", teacher_rate), ("student_rate", student_rate)):
            if not (math.isfinite(rate) and 0.0 <= rate <= 1.0):
                raise ValueError(f"gate.update({task!r}): {name} must be in [0, 1], got {rate}")
        c = self.config
        s = self.states.setdefault(task, TaskGateState())
        s.r_teacher = ema(s.r_teacher, teacher_rate, c.alpha_ema)
        s.r_student = ema(s.r_student, student_rate, c.alpha_ema)
        s.r_max = max(s.r_max, s.r_teacher)
        s.delta = s.r_teacher - s.r_student
        s.brake = teacher_brake(s.r_teacher, s.r_max, c.zeta)
        s.lam_star = gap_weight(s.delta, c.tau_lo, c.tau_hi, c.g_min, c.g_max) * s.brake
        s.lam = rise_fall(self.lam(task), s.lam_star, c.alpha_up)
        return self.weight(task)

    def state_dict(self) -> dict:
        return {task: asdict(s) for task, s in self.states.items()}

    def load_state_dict(self, data: dict) -> None:
        self.states = {task: TaskGateState(**s) for task, s in data.items()}
