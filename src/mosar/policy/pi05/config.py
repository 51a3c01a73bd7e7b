"""Sizes of the pi0.5 port: the published model (PaliGemma = SigLIP So400m/14 + Gemma 2B, action
expert Gemma 300M) and small random configurations for CPU tests. Every size is a field, so a
checkpoint's config.json says exactly what was built."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from mosar.suites import LEGACY_SUITE, SUITE


@dataclass(frozen=True)
class Pi05Config:
    """pi0.5 as LeRobot's ``PI05Policy`` / openpi's ``PI0Pytorch(pi05=True)`` build it."""

    # VLM body (Gemma 2B); the action expert shares its depth, heads and head dim (joint attention)
    vlm_width: int = 2048
    vlm_mlp_dim: int = 16_384
    depth: int = 18
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    vocab_size: int = 257_152
    # action expert (Gemma 300M)
    expert_width: int = 1024
    expert_mlp_dim: int = 4096
    # vision (SigLIP So400m/14 at 224 px)
    vision_width: int = 1152
    vision_mlp_dim: int = 4304
    vision_layers: int = 27
    vision_heads: int = 16
    patch_size: int = 14
    vision_image_size: int = 224  # what SigLIP sees; camera images are resized to it
    # flow head
    chunk_horizon: int = 50  # H
    max_action_dim: int = 32  # the model's action width (actions are zero-padded to it)
    max_state_dim: int = 32  # the state is zero-padded to it before it is discretised into the prompt
    state_bins: int = 256
    max_token_len: int = 200
    min_period: float = 4e-3  # sinusoidal time embedding
    max_period: float = 4.0
    rms_norm_eps: float = 1e-6
    # the environment this policy acts in (MOSAR's interface)
    action_dim: int = 5  # D: the first D of the max_action_dim outputs
    state_dim: int = 6
    image_size: int = 64  # camera images as the env renders them (resized to vision_image_size)
    cameras: tuple[str, ...] = ("external", "wrist")
    open_loop_steps: int = 0  # steps of a chunk executed before re-planning (0: all H)
    suite: str = SUITE  # the tabletop suite version it acts in (mosar.suites)
    # post-training (Table A1): LoRA on the VLM body, value head on the prefix output
    lora_rank: int = 32
    lora_alpha: float = 32.0  # scale alpha / rank = 1
    value_hidden: int = 512

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int) and not isinstance(v, bool) and f.name != "open_loop_steps" and v < 1:
                raise ValueError(f"pi0.5 config: {f.name} must be >= 1, got {v}")
        if self.action_dim > self.max_action_dim:
            raise ValueError(f"action_dim {self.action_dim} exceeds max_action_dim {self.max_action_dim}")
        if self.state_dim > self.max_state_dim:
            raise ValueError(f"state_dim {self.state_dim} exceeds max_state_dim {self.max_state_dim}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads {self.num_heads} must be a multiple of num_kv_heads {self.num_kv_heads}")
        if self.vision_image_size % self.patch_size:
            raise ValueError(
                f"vision_image_size {self.vision_image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if self.expert_width % 2:
            raise ValueError(f"expert_width {self.expert_width} must be even (sinusoidal time embedding)")
        if not 0 <= self.open_loop_steps <= self.chunk_horizon:
            raise ValueError(
                f"open_loop_steps must be in [1, H={self.chunk_horizon}] (or 0 for H), got {self.open_loop_steps}"
            )
        if not self.cameras:
            raise ValueError("pi0.5 config: at least one camera")

    @property
    def image_tokens(self) -> int:
        return (self.vision_image_size // self.patch_size) ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Pi05Config":
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown pi0.5 config fields {unknown}")
        kw = dict(data)
        kw.setdefault("suite", LEGACY_SUITE)
        if "cameras" in kw:
            kw["cameras"] = tuple(kw["cameras"])
        return cls(**kw)


#: The published pi0.5 (about 3.6 B parameters with the full vocabulary).
PI05 = Pi05Config()

#: A random pi0.5 small enough for CPU tests (widths 64 / 32, depth 2, one-layer SigLIP at 32 px).
PI05_TINY = replace(
    PI05,
    vlm_width=64,
    vlm_mlp_dim=128,
    depth=2,
    num_heads=2,
    num_kv_heads=1,
    head_dim=16,
    vocab_size=512,
    expert_width=32,
    expert_mlp_dim=64,
    vision_width=32,
    vision_mlp_dim=64,
    vision_layers=1,
    vision_heads=2,
    patch_size=8,
    vision_image_size=32,
    chunk_horizon=8,
    max_action_dim=8,
    max_state_dim=8,
    max_token_len=96,
    lora_rank=4,
    lora_alpha=4.0,
    value_hidden=32,
    image_size=32,
)

SIZES = {"pi05": PI05, "tiny": PI05_TINY}
