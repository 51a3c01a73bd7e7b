"""The episode score the RL step optimises: the paper's binary success, or success plus a grasp bonus.

The paper's reward is sparse: +1 when the task succeeds, 0 otherwise. On the embedded suite most failures of
the packaged base never grasp the object (``mosar.envs.outcomes``), so most groups of k rollouts of one state
score all 0 and carry no actor signal, and the credit of a success is spread over every chunk of the episode
(``results/grad_signal/``). The grasp bonus is a stage reward (not in the paper): an episode that held an object
its task picks but did not finish scores ``grasp_bonus`` instead of 0. It keeps a success worth more than any
failure (``0 <= grasp_bonus < 1``), and at 0 it is the paper's reward.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# outcomes (mosar.envs.outcomes) of a failed episode in which an object the task picks was held
GRASPED_OUTCOMES = ("wrong_goal", "dropped", "timeout_holding")


def check_grasp_bonus(grasp_bonus: float) -> float:
    if not 0.0 <= grasp_bonus < 1.0:
        raise ValueError(f"grasp_bonus must be in [0, 1) (a success outscores every failure), got {grasp_bonus}")
    return grasp_bonus


def episode_scores(success: np.ndarray, outcomes: Sequence[str], grasp_bonus: float) -> np.ndarray:
    """Per episode ``1`` for a success, ``grasp_bonus`` for a failure that held a picked object
    (:data:`GRASPED_OUTCOMES`), else ``0``; float32 ``(E,)``. ``outcomes`` are the episodes' final outcomes
    (``""`` where none was recorded, which scores as a plain failure)."""
    check_grasp_bonus(grasp_bonus)
    success = np.asarray(success, dtype=bool)
    if len(outcomes) != len(success):
        raise ValueError(f"episode_scores: {len(outcomes)} outcomes for {len(success)} episodes")
    grasped = np.fromiter((o in GRASPED_OUTCOMES for o in outcomes), dtype=bool, count=len(success))
    return np.where(success, 1.0, np.where(grasped, grasp_bonus, 0.0)).astype(np.float32)
