"""Teachers that only move forward (issue 44, not in the paper): MOSAR's self-teacher replaced by a held copy of
the trainable parameters — a **ratchet** snapshot, replaced by the current policy only when its teacher-prompt
rollouts beat the snapshot's measured success with confidence, or an **EMA** of the policy (mean teacher).

The copy shares every frozen parameter with the policy (the frozen MiniLM, the prefix when ``freeze`` holds it):
the memory it adds is one copy of the trainable parameters (and the small buffers)."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mosar.method.teacher_select import wilson_interval

#: one-sided 95 % Wilson bound: the ratchet moves when the current policy is better with 95 % confidence
RATCHET_Z = 1.645


def shared_copy(policy: nn.Module) -> nn.Module:
    """A deep copy of ``policy`` whose frozen parameters (``requires_grad`` false now) are the policy's own
    tensors, not copies; the trainable ones are fresh tensors with the same values, frozen in the copy."""
    memo = {id(p): p for p in policy.parameters() if not p.requires_grad}
    held = copy.deepcopy(policy, memo)
    for p in held.parameters():
        p.requires_grad_(False)
    held.eval()
    return held


def trainable_pairs(policy: nn.Module, held: nn.Module) -> list[tuple[str, Tensor, Tensor]]:
    """``(name, policy parameter, held copy's parameter)`` for every parameter the copy does not share."""
    mine = dict(held.named_parameters())
    return [(n, p, mine[n]) for n, p in policy.named_parameters() if mine[n] is not p]


@torch.no_grad()
def ema_update_(held: list[Tensor], current: list[Tensor], tau: float) -> None:
    """Mean-teacher average (Tarvainen & Valpola 2017), in place: ``theta_T <- tau theta_T + (1 - tau) theta``."""
    if not 0.0 <= tau < 1.0:
        raise ValueError(f"EMA tau must be in [0, 1), got {tau}")
    for t, p in zip(held, current):
        t.mul_(tau).add_(p.detach().to(t.dtype), alpha=1.0 - tau)


def ratchet_moves(
    successes: float, episodes: float, snapshot_estimate: float | None, z: float = RATCHET_Z
) -> tuple[bool, float]:
    """Whether the current policy replaces the snapshot, and the bound it was judged by: the one-sided Wilson lower
    bound of its teacher-prompt success (``successes`` of ``episodes`` rollouts) above the snapshot's measured
    success. Wilson rather than the normal interval: it keeps its coverage at a few dozen episodes and near 0 or 1,
    where the rollouts of one iteration live. No episodes, or no estimate of the snapshot yet: no move."""
    lower, _ = wilson_interval(successes, episodes, z)
    if episodes <= 0 or snapshot_estimate is None:
        return False, lower
    return lower > snapshot_estimate, lower


@dataclass
class HeldTeacher:
    """The ratchet or EMA teacher of a trainer: ``policy`` relabels; ``observe`` (ratchet) after each iteration's
    rollouts, ``after_iteration`` (EMA) after its update."""

    mode: str  # ratchet | ema
    policy: nn.Module
    tau: float = 0.9
    snapshot_iteration: int = 0  # ratchet: the iteration whose parameters the snapshot holds (0: the base)
    snapshot_estimate: float | None = None  # ratchet: the snapshot's teacher-prompt success when it was taken
    last_bound: float = float("nan")
    owned: tuple[str, ...] = ()  # the copy's parameters that are its own (the rest are the policy's frozen ones)

    @classmethod
    def of(cls, policy: nn.Module, mode: str, tau: float) -> "HeldTeacher":
        if mode not in ("ratchet", "ema"):
            raise ValueError(f"unknown held-teacher mode {mode!r}; choices: ratchet, ema")
        held = shared_copy(policy)
        return cls(mode, held, tau, owned=tuple(n for n, _, _ in trainable_pairs(policy, held)))

    def _copy_from(self, current: nn.Module) -> None:
        with torch.no_grad():
            for _, p, t in trainable_pairs(current, self.policy):
                t.copy_(p)

    def observe(self, iteration: int, successes: float, episodes: float, current: nn.Module) -> None:
        """Ratchet: this iteration's teacher-prompt rollouts were made by ``current``; the first measure the base
        (the snapshot), later ones replace the snapshot when they beat it with confidence."""
        if self.mode != "ratchet" or episodes <= 0:
            return
        if self.snapshot_estimate is None:  # the snapshot is the base, which made these rollouts
            self.snapshot_estimate = successes / episodes
            self.last_bound = wilson_interval(successes, episodes, RATCHET_Z)[0]
            return
        move, self.last_bound = ratchet_moves(successes, episodes, self.snapshot_estimate)
        if move:
            self._copy_from(current)
            self.snapshot_iteration, self.snapshot_estimate = iteration, successes / episodes

    def after_iteration(self, current: nn.Module) -> None:
        """EMA: one average step toward the updated policy."""
        if self.mode == "ema":
            pairs = trainable_pairs(current, self.policy)
            ema_update_([t for _, _, t in pairs], [p for _, p, _ in pairs], self.tau)

    def log(self) -> dict:
        if self.mode == "ema":
            return {"teacher_ema_tau": self.tau}
        return {
            "teacher_snapshot_iteration": self.snapshot_iteration,
            "teacher_snapshot_success": self.snapshot_estimate,
            "teacher_current_lower_bound": self.last_bound,
        }

    def state_dict(self) -> dict:
        """What a checkpoint carries: the copy's own (unshared) parameters and the ratchet's record."""
        owned = set(self.owned)
        params = {n: t.detach().clone() for n, t in self.policy.named_parameters() if n in owned}
        return {
            "mode": self.mode,
            "tau": self.tau,
            "params": params,
            "snapshot_iteration": self.snapshot_iteration,
            "snapshot_estimate": self.snapshot_estimate,
            "last_bound": self.last_bound,
        }

    def load_state_dict(self, state: dict) -> None:
        if state["mode"] != self.mode:
            raise ValueError(f"the checkpoint's held teacher is {state['mode']!r}, this run's {self.mode!r}")
        mine = dict(self.policy.named_parameters())
        if set(state["params"]) != set(self.owned):
            raise ValueError("the checkpoint's held teacher does not match this policy's trainable parameters")
        with torch.no_grad():
            for n, v in state["params"].items():
                mine[n].copy_(v)
        self.tau, self.snapshot_iteration = state["tau"], state["snapshot_iteration"]
        self.snapshot_estimate, self.last_bound = state["snapshot_estimate"], state["last_bound"]
