"""Make a MOSAR pi0.5 checkpoint: from LeRobot's pi05 files (``model.safetensors`` + its
``config.json``), or randomly initialised at a named size (CPU checks of the whole pipeline).

The result is an ordinary MOSAR policy directory (weights, config, tokenizer), so ``mosar train
--checkpoint``, ``mosar eval`` and ``mosar serve`` take it like the built-in VLA."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch

from mosar.policy.pi05.config import SIZES, Pi05Config
from mosar.normalize import from_lerobot
from mosar.policy.pi05.keys import load_lerobot_state_dict
from mosar.policy.pi05.modeling import Pi05Policy

LEROBOT_WEIGHTS, LEROBOT_CONFIG = "model.safetensors", "config.json"


def is_mosar_checkpoint(directory: str | Path) -> bool:
    """A MOSAR policy directory (its config.json names an architecture), not LeRobot's."""
    f = Path(directory) / "config.json"
    try:
        return f.is_file() and "architecture" in json.loads(f.read_text())
    except json.JSONDecodeError:
        return False


def config_from_lerobot(base: Pi05Config, lerobot_config: dict) -> Pi05Config:
    """The sizes LeRobot's pi05 config.json states (chunk, padded dims, prompt length, image size)."""
    variants = (
        lerobot_config.get("paligemma_variant", "gemma_2b"),
        lerobot_config.get("action_expert_variant", "gemma_300m"),
    )
    if variants != ("gemma_2b", "gemma_300m"):
        raise ValueError(
            f"LeRobot config names variants {variants}; this port maps gemma_2b / gemma_300m (pass --size for others)"
        )
    kw = {}
    for ours, theirs in (
        ("chunk_horizon", "chunk_size"),
        ("max_action_dim", "max_action_dim"),
        ("max_state_dim", "max_state_dim"),
        ("max_token_len", "tokenizer_max_length"),
    ):
        if theirs in lerobot_config:
            kw[ours] = int(lerobot_config[theirs])
    if "image_resolution" in lerobot_config:
        kw["vision_image_size"] = int(lerobot_config["image_resolution"][0])
    return replace(base, **kw)


def make_pi05_checkpoint(
    out: str | Path,
    tokenizer: str | Path,
    size: str = "pi05",
    lerobot: str | Path | None = None,
    seed: int = 0,
    **overrides,
) -> Path:
    """Write a MOSAR pi0.5 checkpoint to ``out``. ``size``: a key of ``SIZES``; ``lerobot``: a
    directory with LeRobot's pi05 ``model.safetensors`` (and optionally its ``config.json``);
    ``overrides``: Pi05Config fields (e.g. ``action_dim``, ``open_loop_steps``). Everything is
    checked before the model is built."""
    from safetensors.torch import load_file

    from mosar.policy.checkpoint import save_policy  # cycle

    if size not in SIZES:
        raise ValueError(f"unknown pi0.5 size {size!r}; sizes: {', '.join(SIZES)}")
    cfg = SIZES[size]
    weights = None
    if lerobot is not None:
        d = Path(lerobot)
        weights = d / LEROBOT_WEIGHTS if d.is_dir() else d
        if not weights.is_file():
            raise FileNotFoundError(f"no LeRobot pi05 weights at {str(weights)!r} (expected {LEROBOT_WEIGHTS})")
        if d.is_dir() and (d / LEROBOT_CONFIG).is_file():
            cfg = config_from_lerobot(cfg, json.loads((d / LEROBOT_CONFIG).read_text()))
    cfg = replace(cfg, **overrides)
    torch.manual_seed(seed)
    policy = Pi05Policy(cfg, tokenizer)
    meta: dict = {"kind": "base", "source": "random init" if weights is None else str(weights), "size": size}
    if weights is not None:
        report = load_lerobot_state_dict(policy, load_file(str(weights)))
        meta["lerobot_import"] = {"missing (LoRA, value head)": len(report["missing"]), "unused": report["unexpected"]}
        if d.is_dir() and (d / "policy_preprocessor.json").is_file():  # its dataset statistics, applied as LeRobot does
            policy.normalization = from_lerobot(d)
            meta["normalization"] = {
                "state": policy.normalization.state_mode,
                "action": policy.normalization.action_mode,
            }
    return save_policy(out, policy, meta)
