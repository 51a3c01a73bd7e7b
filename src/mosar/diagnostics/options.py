"""The rollouts' exploration options the diagnostic scripts share (``benchmarks/grad_signal.py``,
``benchmarks/ppo_milestone.py``): one definition of the flags and of the TrainConfig fields they set."""

from __future__ import annotations

import argparse

from mosar.configs import literal_choices
from mosar.method.config import CPU_TRAIN, FIELD_GROUP, GROUPS


def add_exploration_args(ap: argparse.ArgumentParser) -> None:
    """``--noisy-chunks``, ``--noise-level``, ``--shared-noise`` (TrainConfig's noisy_chunks, noise_level, shared_noise)."""
    ap.add_argument(
        "--noisy-chunks",
        type=int,
        default=0,
        help="chunks per episode that take the stochastic step (0: every chunk; the rest deterministic)",
    )
    ap.add_argument(
        "--noise-level",
        type=float,
        default=CPU_TRAIN.rollout.noise_level,
        help="the rollouts' stochastic step nu (Eq. A2)",
    )
    ap.add_argument(
        "--shared-noise",
        action="store_true",
        help="a group's rollouts draw the same x_1 at every chunk (common random numbers)",
    )


def exploration_fields(a: argparse.Namespace) -> dict:
    """The TrainConfig fields those flags set."""
    return {"noisy_chunks": a.noisy_chunks, "noise_level": a.noise_level, "shared_noise": a.shared_noise}


def add_choice_arg(ap: argparse.ArgumentParser, field: str, help: str) -> None:
    """``--FIELD`` for a ``Literal`` field of TrainConfig: its choices from the type, its default the ``cpu`` preset's,
    so a script's flag cannot offer a value the config refuses or start from another default."""
    ap.add_argument(
        "--" + field.replace("_", "-"),
        default=getattr(getattr(CPU_TRAIN, FIELD_GROUP[field]), field),
        choices=literal_choices(GROUPS[FIELD_GROUP[field]])[field],
        help=help,
    )
