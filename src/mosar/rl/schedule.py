"""Step sizes (App. A.3): the clip-fraction controller of the RL step and the cosine factor of the
distillation step."""

from __future__ import annotations

import math


def controller_update(
    scale: float,
    clip_fraction: float,
    target: float = 0.08,
    max_factor: float = 1.25,
    scale_min: float = 0.15,
    scale_max: float = 2.0,
) -> float:
    """RL step-size controller (App. A.3, Table A1): ``s <- s * sqrt(f* / f)``.

    The factor is limited to ``[1 / max_factor, max_factor]`` per iteration and ``s`` to
    ``[scale_min, scale_max]``. At ``f = 0`` (no sample clipped, the step is surely too small)
    ``sqrt(f*/f)`` is infinite, so the factor is the cap ``max_factor``. A negative or non-finite
    ``f`` is refused.
    """
    if not math.isfinite(clip_fraction) or clip_fraction < 0.0:
        raise ValueError(f"clip_fraction must be a finite number >= 0, got {clip_fraction}")
    if target <= 0 or max_factor < 1.0 or not 0 < scale_min <= scale_max:
        raise ValueError(
            f"bad controller settings: target={target}, max_factor={max_factor}, range=[{scale_min}, {scale_max}]"
        )
    factor = max_factor if clip_fraction == 0.0 else math.sqrt(target / clip_fraction)
    factor = min(max(factor, 1.0 / max_factor), max_factor)
    return min(max(scale * factor, scale_min), scale_max)


def cosine_factor(iteration: int, total: int = 200, floor: float = 0.1) -> float:
    """Cosine factor ``c_i`` of the distillation step size (App. A.3): 1 at ``i = 0``, ``floor``
    (0.1) at ``i = total`` (200 scheduled iterations) and after,
    ``c_i = floor + (1 - floor) * (1 + cos(pi * min(i, total) / total)) / 2``."""
    if iteration < 0 or total < 1:
        raise ValueError(f"cosine_factor needs iteration >= 0 and total >= 1, got {iteration}, {total}")
    progress = min(iteration, total) / total
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def distill_step_size(iteration: int, eta_0: float, scale: float = 0.55, total: int = 200, floor: float = 0.1) -> float:
    """Distillation step size ``eta_D = 0.55 * c_i * eta_0`` (App. A.3, Table A1); the RL
    controller does not touch it."""
    return scale * cosine_factor(iteration, total, floor) * eta_0


def rl_step_size(scale: float, eta_0: float) -> float:
    """RL step size ``eta_R = s * eta_0`` (App. A.3)."""
    return scale * eta_0
