"""LeRobot's pi05 state-dict names <-> this port's.

LeRobot's ``PI05Policy`` keeps the model under ``model.``, the SigLIP encoder under
``vision_tower.vision_model.`` in its published files (recent transformers flatten it to
``vision_tower.``, as LeRobot's model then holds it; both load) and plain linear weights where this port has peft's LoRA wrappers
(``q_proj.base_layer.weight``). Its ``lm_head`` weights are copies of the token embedding (PaliGemma)
or unused (the expert) and are not needed. The value head is MOSAR's own and not in LeRobot's files.

Import starts LoRA fresh (B = 0, so the outputs are the checkpoint's); export merges LoRA into the
base weights (``W + scaling * B A``), so a MOSAR-post-trained pi0.5 loads back into LeRobot.
"""

from __future__ import annotations

import torch
from torch import Tensor

_VISION_OURS, _VISION_LEROBOT = ".vision_tower.", ".vision_tower.vision_model."
IGNORED_SUFFIXES = ("paligemma.lm_head.weight", "gemma_expert.lm_head.weight", "gemma_expert.model.embed_tokens.weight")
_EMBED = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
_LM_HEAD = "model.paligemma_with_expert.paligemma.lm_head.weight"


def to_lerobot_name(ours: str, flat_vision: bool = False) -> str:
    """Our parameter name -> LeRobot's (LoRA factors have none: they are merged on export).
    ``flat_vision``: SigLIP under ``vision_tower.`` as LeRobot's model holds it on recent transformers,
    instead of the ``vision_tower.vision_model.`` of its published files."""
    name = ours.replace(".base_layer.", ".")
    return name if flat_vision else name.replace(_VISION_OURS, _VISION_LEROBOT)


def lerobot_state_dict(policy, flat_vision: bool = False) -> dict[str, Tensor]:
    """The policy's weights under LeRobot's names, LoRA merged, without the value head."""
    state = policy.state_dict()
    scaling = policy.cfg.lora_alpha / policy.cfg.lora_rank
    out: dict[str, Tensor] = {}
    for name, value in state.items():
        if not name.startswith("model.") or ".lora_" in name:
            continue
        value = value.detach().cpu().clone()
        if name.endswith(".base_layer.weight"):
            stem = name[: -len(".base_layer.weight")]
            a, b = state[f"{stem}.lora_A.default.weight"], state[f"{stem}.lora_B.default.weight"]
            value = (value.float() + scaling * (b.float() @ a.float())).to(value.dtype)
        out[to_lerobot_name(name, flat_vision)] = value.contiguous()
    return out


def load_lerobot_state_dict(policy, state: dict[str, Tensor], strict: bool = True) -> dict[str, list[str]]:
    """Load LeRobot-named weights into the policy. Returns the names that were ``missing`` (ours, not in
    the file: LoRA factors and the value head are expected) and ``unexpected`` (the file's, unused);
    with ``strict`` any other missing name, unexpected name or shape mismatch raises, naming it."""
    state = dict(state)
    if _EMBED not in state and _LM_HEAD in state:  # checkpoints that store only the tied lm_head
        state[_EMBED] = state[_LM_HEAD]
    ours = policy.state_dict()
    by_lerobot = {to_lerobot_name(n, flat_vision=True): n for n in ours if n.startswith("model.") and ".lora_" not in n}
    load, unexpected, bad_shape = {}, [], []
    for name, value in state.items():
        target = by_lerobot.get(name.replace(_VISION_LEROBOT, _VISION_OURS))  # either SigLIP naming
        if target is None:
            if not name.endswith(IGNORED_SUFFIXES):
                unexpected.append(name)
            continue
        if tuple(value.shape) != tuple(ours[target].shape):
            bad_shape.append(f"{name} {tuple(value.shape)} != {tuple(ours[target].shape)}")
            continue
        load[target] = value
    missing = sorted(set(ours) - set(load))
    expected_missing = [n for n in missing if ".lora_" in n or n.startswith("value_head.")]
    other_missing = sorted(set(missing) - set(expected_missing))
    if strict and (other_missing or unexpected or bad_shape):
        raise ValueError(
            f"LeRobot pi05 weights do not match this configuration: missing {other_missing[:5]}, "
            f"unexpected {sorted(unexpected)[:5]}, wrong shape {bad_shape[:5]}"
        )
    with torch.no_grad():
        for target, value in load.items():
            ours[target].copy_(value.to(ours[target].dtype))
        for name in missing:  # LoRA starts fresh: B = 0 keeps the checkpoint's function
            if ".lora_B." in name:
                ours[name].zero_()
    return {"missing": missing, "unexpected": sorted(unexpected)}
