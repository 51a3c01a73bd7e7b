"""The built-in small VLA: frozen-in-post-training vision encoder over both cameras, MiniLM with
LoRA, a prefix transformer over image, language and state tokens, an action-expert transformer with
time conditioning that predicts the flow velocity, and a value head on pooled prefix features."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mosar.policy.builtin.config import BuiltinVLAConfig
from mosar.policy.builtin.text import TextEncoder
from mosar.policy.interface import GroupModes, Prefix

ARCHITECTURE = "mosar-builtin-vla/1"


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of K feature maps (a standard keypoint layer for localisation)."""

    def forward(self, x: Tensor) -> Tensor:
        b, k, h, w = x.shape
        attn = F.softmax(x.flatten(2), dim=-1).reshape(b, k, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=-1)  # (B, 2K)


class VisionEncoder(nn.Module):
    """Per camera: a small CNN with coordinate channels -> 16 grid tokens + 1 keypoint token."""

    def __init__(self, cfg: BuiltinVLAConfig) -> None:
        super().__init__()
        c1, c2, c3 = cfg.vision_channels
        self.net = nn.Sequential(
            nn.Conv2d(5, c1, 5, stride=2, padding=2),
            nn.GroupNorm(8, c1),
            nn.GELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.GroupNorm(8, c2),
            nn.GELU(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.GroupNorm(8, c3),
            nn.GELU(),
            nn.Conv2d(c3, c3, 3, stride=1, padding=1),
            nn.GELU(),
        )
        self.keypoint_maps = nn.Conv2d(c3, cfg.keypoints, 1)
        self.softmax = SpatialSoftmax()
        self.grid = nn.AdaptiveAvgPool2d(4)
        self.grid_proj = nn.Linear(c3, cfg.width)
        self.kp_proj = nn.Linear(2 * cfg.keypoints, cfg.width)
        self.grid_pos = nn.Parameter(torch.randn(16, cfg.width) * 0.02)
        self.camera_emb = nn.Parameter(torch.randn(len(cfg.cameras), cfg.width) * 0.02)
        self.cameras = cfg.cameras
        s = cfg.image_size
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)

    def forward(self, images: dict[str, Tensor]) -> Tensor:
        """``images[cam]``: uint8 ``(B, S, S, 3)`` -> tokens ``(B, 17 * cameras, d)``."""
        tokens = []
        for ci, cam in enumerate(self.cameras):
            img = images[cam]
            if img.dim() != 4 or img.shape[-1] != 3:
                raise ValueError(f"camera {cam!r} images must be (B, S, S, 3), got {tuple(img.shape)}")
            x = img.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
            x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], dim=1)
            f = self.net(x)
            grid = self.grid(f).flatten(2).transpose(1, 2)  # (B, 16, c3)
            g = self.grid_proj(grid) + self.grid_pos
            k = self.kp_proj(self.softmax(self.keypoint_maps(f)))[:, None]
            tokens.append(torch.cat([g, k], dim=1) + self.camera_emb[ci])
        return torch.cat(tokens, dim=1)


def sinusoidal(t: Tensor, dim: int) -> Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device) / half)
    ang = t.float()[:, None] * freqs[None] * 100.0
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class ExpertLayer(nn.Module):
    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj1 = nn.Linear(d, d)
        self.q_cross = nn.Linear(d, d)
        self.kv_cross = nn.Linear(d, 2 * d)
        self.ln_prefix = nn.LayerNorm(d)
        self.proj2 = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def _split(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.reshape(b, n, self.heads, d // self.heads).transpose(1, 2)

    def prefix_kv(self, prefix: Tensor) -> tuple[Tensor, Tensor]:
        k, v = self.kv_cross(self.ln_prefix(prefix)).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], attn_mask: Tensor) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).chunk(3, dim=-1)
        h = F.scaled_dot_product_attention(self._split(q), self._split(k), self._split(v))
        x = x + self.proj1(h.transpose(1, 2).reshape(b, n, d))
        q = self._split(self.q_cross(self.ln2(x)))
        h = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=attn_mask)
        x = x + self.proj2(h.transpose(1, 2).reshape(b, n, d))
        return x + self.mlp(self.ln3(x))


class BuiltinVLA(GroupModes, nn.Module):
    """The built-in VLA; implements :class:`mosar.policy.interface.Policy`."""

    def __init__(self, cfg: BuiltinVLAConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or BuiltinVLAConfig()
        d = cfg.width
        self.chunk_horizon, self.action_dim = cfg.chunk_horizon, cfg.action_dim
        self.open_loop_steps = cfg.open_loop_steps or cfg.chunk_horizon  # executed before re-planning
        self.vision = VisionEncoder(cfg)
        self.text = TextEncoder(cfg.lora_rank, cfg.lora_alpha, cfg.max_text_tokens)
        self.text_proj = nn.Linear(self.text.hidden, d)
        self.state_proj = nn.Sequential(nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.type_emb = nn.Parameter(torch.randn(3, d) * 0.02)  # image, language, state
        self.text_pos = nn.Parameter(torch.randn(cfg.max_text_tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d, cfg.heads, 4 * d, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.prefix_encoder = nn.TransformerEncoder(layer, cfg.prefix_layers, enable_nested_tensor=False)
        self.prefix_norm = nn.LayerNorm(d)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.action_time = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, d))
        self.action_pos = nn.Parameter(torch.randn(cfg.chunk_horizon, d) * 0.02)
        self.expert = nn.ModuleList([ExpertLayer(d, cfg.heads) for _ in range(cfg.expert_layers)])
        self.action_out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cfg.action_dim))
        self.value_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.set_mode("pretrain")

    # ---- parameter groups and modes
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        prefix_mods = [self.text_proj, self.state_proj, self.prefix_encoder, self.prefix_norm]
        expert_mods = [self.action_in, self.time_mlp, self.action_time, self.expert, self.action_out]
        return {
            "vision": list(self.vision.parameters()),
            "language_base": self.text.base_parameters(),
            "language_lora": self.text.lora_parameters(),
            "prefix": [p for m in prefix_mods for p in m.parameters()] + [self.type_emb, self.text_pos],
            "expert": [p for m in expert_mods for p in m.parameters()] + [self.action_pos],
            "value": list(self.value_head.parameters()),
        }

    #: ``pretrain``: vision, prefix and expert train (MiniLM and its inert LoRA frozen); ``pretrain-language``:
    #: the same and the LoRA (``mosar pretrain --train-language-lora``: the language pathway adapts to the
    #: pretraining instructions, as a VLM fine-tuned on robot data does); ``posttrain``: LoRA, prefix, expert
    #: and value head train, vision and MiniLM frozen (``GroupModes.set_mode``).
    TRAINABLE = {
        "pretrain": ("vision", "prefix", "expert"),
        "pretrain-language": ("vision", "language_lora", "prefix", "expert"),
        "posttrain": ("language_lora", "prefix", "expert", "value"),
    }

    # ---- the policy interface
    def encode_vision(self, images: dict[str, Tensor]) -> Tensor:
        """Vision tokens ``(B, 34, d)``; cache them per stored sample in post-training."""
        return self.vision(images)

    def encode_prefix(self, vision: Tensor, state: Tensor, prompts: list[str]) -> Prefix:
        b = vision.shape[0]
        if state.shape != (b, self.cfg.state_dim):
            raise ValueError(f"state must be (B={b}, {self.cfg.state_dim}), got {tuple(state.shape)}")
        if len(prompts) != b:
            raise ValueError(f"need one prompt per sample ({b}), got {len(prompts)}")
        feats, tmask = self.text(prompts)
        lang = self.text_proj(feats) + self.text_pos[: feats.shape[1]] + self.type_emb[1]
        img = vision + self.type_emb[0]
        st = self.state_proj(state.float())[:, None] + self.type_emb[2]
        tokens = torch.cat([img, lang, st], dim=1)
        valid = torch.cat(
            [
                torch.ones(b, img.shape[1], dtype=torch.bool, device=tokens.device),
                tmask,
                torch.ones(b, 1, dtype=torch.bool, device=tokens.device),
            ],
            dim=1,
        )
        h = self.prefix_norm(self.prefix_encoder(tokens, src_key_padding_mask=~valid))
        w = valid.float()[..., None]
        pooled = (h * w).sum(1) / w.sum(1)
        return Prefix(h, valid, pooled)

    def velocity(self, prefix: Prefix, x_t: Tensor, t: Tensor) -> Tensor:
        b, hz, dim = x_t.shape
        if (hz, dim) != (self.chunk_horizon, self.action_dim):
            raise ValueError(f"x_t must be (B, {self.chunk_horizon}, {self.action_dim}), got {tuple(x_t.shape)}")
        if "kv" not in prefix.cache:
            prefix.cache["kv"] = [layer.prefix_kv(prefix.tokens) for layer in self.expert]
            prefix.cache["mask"] = prefix.mask[:, None, None, :]
        temb = self.time_mlp(sinusoidal(t.reshape(b), self.cfg.width))
        a = self.action_in(x_t.float())
        x = self.action_time(torch.cat([a, temb[:, None].expand(-1, hz, -1)], dim=-1)) + self.action_pos
        for layer, kv in zip(self.expert, prefix.cache["kv"]):
            x = layer(x, kv, prefix.cache["mask"])
        return self.action_out(x)

    def value(self, prefix: Prefix) -> Tensor:
        return self.value_head(prefix.pooled).squeeze(-1)


def at_resolution(policy: BuiltinVLA, image_size: int) -> BuiltinVLA:
    """The same weights acting on ``image_size``-pixel cameras. Every weight is independent of the
    resolution: the CNN is convolutional, its grid pooling adaptive and its spatial softmax returns
    normalised coordinates; only the coordinate channels (a buffer) are rebuilt. A base fine-tuned this
    way starts from what it learned at its old resolution."""
    moved = BuiltinVLA(BuiltinVLAConfig(**{**policy.cfg.to_dict(), "image_size": image_size}))
    moved.load_state_dict(policy.state_dict())
    return moved.to(next(policy.parameters()).device)
