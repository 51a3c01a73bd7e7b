"""A policy's state and action normalisation, applied as LeRobot applies it, at the env boundary.

LeRobot's pi0.5 (``policies/pi05/processor_pi05.py``) normalises ``observation.state`` before the prompt bins it and
unnormalises the model's ``action`` after sampling, both with its dataset statistics and the mode of each feature
type (pi0.5: QUANTILES for state and action, IDENTITY for images); ``NormalizerProcessorStep._apply_transform`` has
the formulas (:func:`normalize`). Here the statistics travel with the policy checkpoint (``normalization.json``) and
the env suite is wrapped (:class:`NormalizedSuite`): its envs hand the policy the normalised state and take the
policy's actions in the normalised space, so the trainer, the sampler and the RL log-probs all live in the model's
space while the simulator gets its own units. numpy only: the wrapped envs run in the env workers (for LIBERO in
its own interpreter, without torch).

``from_lerobot(DIR)`` reads a LeRobot policy directory's ``policy_preprocessor.json`` /
``policy_postprocessor.json`` and the ``.safetensors`` files of their normaliser steps (keys
``observation.state.q01`` ..., ``action.q99`` ...).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

import numpy as np

Mode = Literal["IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10"]
MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10")
EPS = 1e-8  # LeRobot's NormalizerProcessorStep.eps
#: the statistics each mode reads (lower, upper bound or mean, std)
STATS = {
    "MEAN_STD": ("mean", "std"),
    "MIN_MAX": ("min", "max"),
    "QUANTILES": ("q01", "q99"),
    "QUANTILE10": ("q10", "q90"),
}
FILE = "normalization.json"


def normalize(x: np.ndarray, stats: Mapping[str, np.ndarray], mode: Mode, eps: float = EPS) -> np.ndarray:
    """LeRobot's forward transform (``NormalizerProcessorStep``): MEAN_STD ``(x - mean) / (std + eps)``; MIN_MAX,
    QUANTILES, QUANTILE10 ``2 (x - lo) / (hi - lo) - 1`` with ``hi - lo`` replaced by ``eps`` where it is 0
    (lo, hi: min / max, q01 / q99, q10 / q90); IDENTITY ``x``."""
    x = np.asarray(x, dtype=np.float64)
    if mode == "IDENTITY":
        return x
    a, b = (np.asarray(stats[k], dtype=np.float64) for k in STATS[mode])
    if mode == "MEAN_STD":
        return (x - a) / (b + eps)
    denom = np.where(b - a == 0, eps, b - a)
    return 2.0 * (x - a) / denom - 1.0


def unnormalize(y: np.ndarray, stats: Mapping[str, np.ndarray], mode: Mode, eps: float = EPS) -> np.ndarray:
    """LeRobot's inverse (``UnnormalizerProcessorStep``): MEAN_STD ``y std + mean`` (no eps); the bounded modes
    ``(y + 1) (hi - lo) / 2 + lo`` (``eps`` for a zero range); IDENTITY ``y``."""
    y = np.asarray(y, dtype=np.float64)
    if mode == "IDENTITY":
        return y
    a, b = (np.asarray(stats[k], dtype=np.float64) for k in STATS[mode])
    if mode == "MEAN_STD":
        return y * b + a
    denom = np.where(b - a == 0, eps, b - a)
    return (y + 1.0) * denom / 2.0 + a


@dataclass(frozen=True)
class Normalization:
    """The state and action statistics of a policy and their modes (LeRobot's feature types STATE, ACTION)."""

    state: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    action: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    state_mode: Mode = "IDENTITY"
    action_mode: Mode = "IDENTITY"
    eps: float = EPS

    def __post_init__(self) -> None:
        for what, mode, stats in (("state", self.state_mode, self.state), ("action", self.action_mode, self.action)):
            if mode not in MODES:
                raise ValueError(f"unknown {what} normalisation mode {mode!r}; modes: {', '.join(MODES)}")
            missing = [k for k in STATS.get(mode, ()) if k not in stats]
            if missing:
                raise ValueError(f"{what} normalisation {mode} needs statistics {', '.join(missing)}")
            for k, v in stats.items():
                if not np.all(np.isfinite(np.asarray(v, dtype=np.float64))):
                    raise ValueError(f"{what} statistic {k!r} holds a non-finite value")

    def state_in(self, state: np.ndarray) -> np.ndarray:
        return normalize(state, self.state, self.state_mode, self.eps).astype(np.float32)

    def action_out(self, action: np.ndarray) -> np.ndarray:
        return unnormalize(action, self.action, self.action_mode, self.eps)

    def to_dict(self) -> dict:
        return {
            "state_mode": self.state_mode,
            "action_mode": self.action_mode,
            "eps": self.eps,
            "state": {k: list(map(float, v)) for k, v in self.state.items()},
            "action": {k: list(map(float, v)) for k, v in self.action.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        tup = lambda s: {k: tuple(float(x) for x in v) for k, v in s.items()}  # noqa: E731
        return cls(tup(d.get("state", {})), tup(d.get("action", {})), d["state_mode"], d["action_mode"], d["eps"])

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / FILE
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def load(directory: str | Path) -> Normalization | None:
    """The normalisation a checkpoint directory carries (``normalization.json``), None where it has none."""
    path = Path(directory) / FILE
    if not path.exists():
        return None
    try:
        return Normalization.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a normalisation file ({err})") from None


def _step(directory: Path, config: str, registry: str) -> tuple[dict, dict[str, np.ndarray]]:
    """The config and statistics of the ``registry`` step of LeRobot pipeline file ``config``."""
    from safetensors.numpy import load_file  # here, not at the top: the env workers (LIBERO's venv) lack it

    path = directory / config
    if not path.exists():
        raise FileNotFoundError(f"no {config} in {directory} (a LeRobot policy directory has one)")
    steps = json.loads(path.read_text()).get("steps", [])
    step = next((s for s in steps if s.get("registry_name") == registry), None)
    if step is None or "state_file" not in step:
        raise ValueError(f"{path} has no {registry} step with statistics")
    return step.get("config", {}), load_file(str(directory / step["state_file"]))


def from_lerobot(
    directory: str | Path, state_key: str = "observation.state", action_key: str = "action"
) -> Normalization:
    """The normalisation of a LeRobot policy directory: its preprocessor's normaliser (state) and postprocessor's
    unnormaliser (action), with their norm_map's STATE and ACTION modes."""
    d = Path(directory)
    pre_cfg, pre = _step(d, "policy_preprocessor.json", "normalizer_processor")
    post_cfg, post = _step(d, "policy_postprocessor.json", "unnormalizer_processor")

    def stats(flat: dict[str, np.ndarray], key: str) -> dict[str, tuple[float, ...]]:
        return {k[len(key) + 1 :]: tuple(map(float, v.reshape(-1))) for k, v in flat.items() if k.startswith(key + ".")}

    return Normalization(
        state=stats(pre, state_key),
        action=stats(post, action_key),
        state_mode=pre_cfg.get("norm_map", {}).get("STATE", "IDENTITY"),
        action_mode=post_cfg.get("norm_map", {}).get("ACTION", "IDENTITY"),
        eps=float(pre_cfg.get("eps", EPS)),
    )


class NormalizedEnv:
    """An env whose observations carry the normalised state and whose action chunks are unnormalised."""

    def __init__(self, env, norm: Normalization) -> None:
        self.env, self.norm = env, norm

    def __getattr__(self, name: str):  # succeeded, steps, also_result, outcome, ...
        return getattr(self.env, name)

    def _obs(self, obs: dict) -> dict:
        return {**obs, "state": self.norm.state_in(obs["state"])}

    def reset(self, instruction: str | None = None, episode: int | None = None) -> dict:
        return self._obs(self.env.reset(instruction, episode))

    def step_chunk(self, actions: np.ndarray):
        obs, r, term, trunc, info = self.env.step_chunk(self.norm.action_out(actions))
        return self._obs(obs), r, term, trunc, info

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class NormalizedSuite:
    """``suite`` with a policy's normalisation at its boundary (every other member is the suite's)."""

    suite: object
    norm: Normalization

    def __getattr__(self, name: str):  # name, action_dim, state_dim, cameras, tasks, task, goal_swap, python
        if name in ("suite", "norm"):
            raise AttributeError(name)
        return getattr(self.suite, name)

    def make_env(self, spec, seed: int, render: bool) -> NormalizedEnv:
        return NormalizedEnv(self.suite.make_env(spec, seed, render), self.norm)


def normalized(suite, norm: Normalization | None):
    """``suite`` behind ``norm`` (unchanged without one, or with identity on both sides)."""
    if norm is None or (norm.state_mode == "IDENTITY" and norm.action_mode == "IDENTITY"):
        return suite
    return NormalizedSuite(suite, norm)
