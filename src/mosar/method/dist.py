"""Data-parallel learners (``torchrun --nproc-per-node P -m mosar train ...``): gloo on the CPU, NCCL on
GPUs. Every rank owns a disjoint share of the envs and holds the same parameters: gradients are
averaged before each optimizer step (both AdamW states), and whatever steers the run -- the gate's
success counts, the advantage normalisation over B, the controller's signal, whether a distillation
step happens -- is reduced over all ranks, so every rank takes the same decision. With one process
every function here is the identity, so single-process runs are unchanged."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from mosar.rl.advantages import normalize_advantages


def init_from_env() -> tuple[int, int]:
    """Join the process group torchrun describes (WORLD_SIZE > 1); returns (rank, world size)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and os.environ.get("MOSAR_DIST_BACKEND") != "gloo" else "gloo"
        dist.init_process_group(backend)
    return rank(), world_size()


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """Sum of ``values`` over ranks (a float64 copy; the input is left alone)."""
    out = values.detach().to(torch.float64).clone()
    if world_size() > 1:
        dist.all_reduce(out)
    return out


def all_reduce_max(flag: bool) -> bool:
    """True when any rank passes True."""
    if world_size() == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def all_reduce_min(value: float) -> float:
    """The smallest ``value`` over ranks."""
    if world_size() == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return float(t.item())


def mean_over_ranks(metrics: dict[str, float]) -> dict[str, float]:
    """Each float metric averaged over ranks (keys must agree across ranks)."""
    if world_size() == 1:
        return metrics
    keys = sorted(k for k, v in metrics.items() if isinstance(v, float))
    vals = all_reduce_sum(torch.tensor([metrics[k] for k in keys], dtype=torch.float64)) / world_size()
    return metrics | dict(zip(keys, vals.tolist()))


def average_gradients(params: list[torch.nn.Parameter]) -> None:
    """Replace every gradient by its mean over ranks (a missing gradient counts as zero), in one
    all-reduce of a flat buffer."""
    if world_size() == 1:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    flat /= world_size()
    offset = 0
    for p in params:
        n = p.numel()
        p.grad.copy_(flat[offset : offset + n].view_as(p))
        offset += n


def normalize_over_ranks(advantages: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``(A - mean) / (std + eps)`` with the mean and unbiased std of B over every rank's samples
    (the single-process ``normalize_advantages`` when there is one rank)."""
    if world_size() == 1:
        return normalize_advantages(advantages, eps)
    a = advantages.to(torch.float64)
    n, s, s2 = all_reduce_sum(torch.tensor([float(a.numel()), float(a.sum()), float((a * a).sum())])).tolist()
    if n < 2:
        return torch.zeros_like(advantages, dtype=torch.float32)
    mean = s / n
    std = max((s2 - n * mean * mean) / (n - 1), 0.0) ** 0.5
    return ((a - mean) / (std + eps)).to(torch.float32)


def barrier() -> None:
    if world_size() > 1:
        dist.barrier()
