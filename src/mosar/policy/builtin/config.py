"""Configuration of the built-in small VLA."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from mosar.suites import LEGACY_SUITE, SUITE, check_suite


#: the cameras the tabletop suite renders
CAMERAS = ("external", "wrist")
#: what a config may ask for: beyond these a checkpoint is damaged or hand-edited, and building it would run for
#: minutes (image_size 8000) or fail deep inside torch
BOUNDS = {
    "chunk_horizon": (1, 256),
    "action_dim": (1, 64),
    "state_dim": (1, 256),
    "image_size": (8, 512),
    "width": (8, 4096),
    "heads": (1, 64),
    "prefix_layers": (1, 48),
    "expert_layers": (1, 48),
    "keypoints": (1, 1024),
    "max_text_tokens": (3, 512),
    "lora_rank": (1, 256),
    "lora_alpha": (1e-6, 1e6),
    "open_loop_steps": (0, 256),
}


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
        self._check_types()
        check_suite(self.suite)
        for name, (lo, hi) in BOUNDS.items():
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if (
            not self.cameras
            or any(c not in CAMERAS for c in self.cameras)
            or len(set(self.cameras)) < len(self.cameras)
        ):
            raise ValueError(f"cameras must be distinct names among {', '.join(CAMERAS)}, got {self.cameras!r}")
        if not self.vision_channels or any(not 1 <= c <= 1024 for c in self.vision_channels):
            raise ValueError(f"vision_channels must be 1 to 1024 each, got {self.vision_channels!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        for name in ("chunk_horizon", "action_dim", "state_dim", "prefix_layers", "expert_layers", "lora_rank"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.open_loop_steps <= self.chunk_horizon:
            raise ValueError(
                f"open_loop_steps must be in [1, H={self.chunk_horizon}] (or 0 for H), got {self.open_loop_steps}"
            )
        if self.image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.image_size}")

    def _check_types(self) -> None:
        """Each field of the type it is declared with (a bool is no int; an int is a float), named when not."""
        for name, kind in (("int", int), ("float", float), ("str", str)):
            for f in [f for f in self.__dataclass_fields__.values() if f.type == name]:
                v = getattr(self, f.name)
                ok = (
                    isinstance(v, (int, float)) and not isinstance(v, bool)
                    if kind is float
                    else isinstance(v, kind) and not isinstance(v, bool)
                )
                if not ok:
                    raise ValueError(
                        f"{f.name} must be {'an' if name == 'int' else 'a'} {name}, got {type(v).__name__} {v!r}"[:200]
                    )
        for name, item in (("cameras", str), ("vision_channels", int)):
            v = getattr(self, name)
            if not isinstance(v, tuple) or not all(isinstance(x, item) and not isinstance(x, bool) for x in v):
                raise ValueError(f"{name} must be a list of {item.__name__}s, got {v!r}"[:200])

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
            if k in known and isinstance(known[k], list):
                known[k] = tuple(known[k])
        return cls(**known)
