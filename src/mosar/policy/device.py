"""``--device auto|cpu|cuda[:i]``: which device a policy runs on, refused clearly when absent."""

from __future__ import annotations

import contextlib

import torch


def resolve_device(spec: str = "auto") -> torch.device:
    """``auto``: the first CUDA device when torch sees one, else the CPU; ``cpu``; ``cuda`` / ``cuda:i``
    (an error naming the request when CUDA is unavailable or the index is out of range)."""
    s = str(spec).strip().lower()
    if s == "auto":
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    if s == "cpu":
        return torch.device("cpu")
    if s == "cuda" or s.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {spec!r}: torch {torch.__version__} sees no CUDA device (a CPU build, or no GPU); "
                f"use --device cpu or auto"
            )
        index = 0 if s == "cuda" else s.split(":", 1)[1]
        if not str(index).isdigit() or int(index) >= torch.cuda.device_count():
            raise ValueError(f"--device {spec!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return torch.device(f"cuda:{int(index)}")
    raise ValueError(f"unknown device {spec!r}; use auto, cpu, cuda or cuda:INDEX")


def policy_device(policy) -> torch.device:
    """The device of a policy's parameters (CPU for a remote policy or one without parameters)."""
    params = getattr(policy, "parameters", None)
    if params is None:
        return torch.device("cpu")
    return next(iter(params()), torch.zeros(())).device


def to_device(images: dict, *tensors: torch.Tensor, device: torch.device) -> tuple:
    """Camera images (a dict) and further tensors on ``device``: one non-blocking transfer each, nothing
    at all on the CPU. Returns ``(images, *tensors)``."""
    if device.type == "cpu":
        return (images, *tensors)
    return (
        {c: v.to(device, non_blocking=True) for c, v in images.items()},
        *(t.to(device, non_blocking=True) for t in tensors),
    )


def autocast(device: torch.device):
    """bf16 autocast on CUDA (App. B.3: log-probabilities and losses are computed in fp32 after it);
    nothing on the CPU, so CPU runs stay bit-identical."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
