"""Configuration of the built-in small VLA."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from mosar.suites import LEGACY_SUITE, SUITE, check_suite


@dataclass(frozen=True)
class BuiltinVLAConfig:
    """Architecture of the built-in VLA (a small stand-in with pi0.5's anatomy)."""

    chunk_horizon: int = 8  # H: control steps per action chunk
    action_dim: int = 5  # D: x, y, z, yaw, gripper
    state_dim: int = 6
    image_size: int = 64
    cameras: tuple[str, ...] = ("external", "wrist")
    width: int = 128  # model width d
    heads: int = 4
    prefix_layers: int = 2  # transformer layers over image, language and state tokens
    expert_layers: int = 3  # action-expert layers (self-attention, cross-attention to the prefix, MLP)
    vision_channels: tuple[int, ...] = (32, 64, 64)
    keypoints: int = 32  # spatial-softmax keypoints per camera
    max_text_tokens: int = 40
    lora_rank: int = 16  # LoRA on the language model's attention and MLP projections
    lora_alpha: float = 16.0  # scale alpha / rank = 1 (Table A1: scale 1)
    text_model: str = "all-MiniLM-L6-v2"
    #: steps of a chunk executed before re-planning (the paper's open-loop horizon; 0: all H). Not
    #: architecture: it decides how rollouts and evaluation run the policy.
    open_loop_steps: int = 0
    #: the tabletop suite version it was trained on (``mosar.suites``); rollouts and evaluation run it there
    suite: str = SUITE

    def __post_init__(self) -> None:
        check_suite(self.suite)
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        for name in ("chunk_horizon", "action_dim", "state_dim", "prefix_layers", "expert_layers", "lora_rank"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.open_loop_steps <= self.chunk_horizon:
            raise ValueError(f"open_loop_steps must be in [1, H={self.chunk_horizon}] (or 0 for H), got {self.open_loop_steps}")
        if self.image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.image_size}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "BuiltinVLAConfig":
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown built-in VLA config fields {unknown}")
        known.setdefault("suite", LEGACY_SUITE)  # a checkpoint from before suite versions ran on v1
        for k in ("cameras", "vision_channels"):
            if k in known:
                known[k] = tuple(known[k])
        return cls(**known)
