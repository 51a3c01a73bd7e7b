"""pi0.5 on transformers' stock SigLIP, PaliGemma and Gemma modules, as a MOSAR policy.

Anatomy (openpi's ``PI0Pytorch(pi05=True)``, LeRobot's ``PI05Pytorch``): the prefix is SigLIP image
tokens (projected to the VLM width, not rescaled) and the Gemma-embedded prompt (scaled by
sqrt(width), which transformers' Gemma embedding does itself), attending bidirectionally among
themselves. The suffix is the H noisy action tokens, embedded by ``action_in_proj``; the flow time
enters only through adaRMS: a sinusoidal embedding, an MLP with SiLU, and in every expert norm a dense
layer giving scale, shift and a residual gate. Each layer attends jointly: a prefix token sees the
valid prefix, an action token sees the valid prefix and every action token. Positions count valid
tokens only.

Here that joint attention is split the way sampling needs it: :meth:`Pi05Policy.encode_prefix` runs
the prefix through the VLM once and keeps every layer's rotated keys and values (the KV cache);
:meth:`Pi05Policy.velocity` runs only the action expert against that cache, with gradients, as many
times as the sampler asks. :meth:`Pi05Policy.joint_velocity` is the uncached joint forward both are
tested against. The module tree and parameter names follow LeRobot's, so its checkpoints load through
:mod:`mosar.policy.pi05.keys`.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from peft import LoraConfig, inject_adapter_in_model
from torch import Tensor, nn
from transformers import GemmaConfig, PaliGemmaConfig
from transformers.models.gemma.modeling_gemma import GemmaModel, apply_rotary_pos_emb
from transformers.models.paligemma.modeling_paligemma import PaliGemmaModel

from mosar.policy.interface import GroupModes, Prefix
from mosar.policy.pi05.config import Pi05Config
from mosar.policy.pi05.prompt import TOKENIZER_FILE, discretize_state, format_prompt, load_tokenizer

ARCHITECTURE = "mosar-pi05/1"
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


def time_embedding(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """Sine-cosine embedding of the flow time ``(B,) -> (B, dim)`` with periods spaced
    geometrically from ``min_period`` to ``max_period`` (openpi's ``create_sinusoidal_pos_embedding``)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.to(torch.float64)[:, None] * (2.0 * math.pi / period)[None]
    return torch.cat([angle.sin(), angle.cos()], dim=-1).float()


def joint_attention_mask(pad: Tensor, block: Tensor) -> Tensor:
    """``(B, T, T)`` bool: token i sees token j when j is valid and ``cumsum(block)_j <=
    cumsum(block)_i`` (big_vision's prefix-LM rule; block 0 = prefix, 1 at the first action token)."""
    c = torch.cumsum(block.long(), dim=1)
    return (c[:, None, :] <= c[:, :, None]) & pad[:, None, :] & pad[:, :, None]


class AdaRMSNorm(nn.Module):
    """pi0.5's adaptive RMSNorm: ``y = rms(x) * (1 + scale) + shift`` with ``(scale, shift, gate) =
    dense(cond)``; returns ``(y, gate)`` for the gated residual ``x + f(y) * gate``. ``dense`` starts
    at zero weight, so an untrained norm is a plain RMSNorm plus its bias."""

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)

    def forward(self, x: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        xf = x.float()
        normed = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        scale, shift, gate = self.dense(cond)[:, None].chunk(3, dim=-1)
        return (normed * (1.0 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def _vlm_norm(norm: nn.Module, x: Tensor, cond: Tensor | None) -> tuple[Tensor, Tensor | None]:
    return norm(x), None


def _expert_norm(norm: AdaRMSNorm, x: Tensor, cond: Tensor | None) -> tuple[Tensor, Tensor | None]:
    return norm(x, cond)


def _residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else x + y * gate


class _Stream:
    """One token stream through one decoder layer: its norms and projections, before and after attention."""

    def __init__(self, layer: nn.Module, norm, hidden: Tensor, cond: Tensor | None, cos: Tensor, sin: Tensor) -> None:
        self.layer, self.norm, self.hidden, self.cond = layer, norm, hidden, cond
        attn = layer.self_attn
        h, self.gate = norm(layer.input_layernorm, hidden, cond)
        b, n, _ = h.shape
        shape = (b, n, -1, attn.head_dim)
        q = attn.q_proj(h).view(shape).transpose(1, 2)
        k = attn.k_proj(h).view(shape).transpose(1, 2)
        self.v = attn.v_proj(h).view(shape).transpose(1, 2)
        self.q, self.k = apply_rotary_pos_emb(q, k, cos, sin)

    def finish(self, attended: Tensor) -> Tensor:
        """``attended``: ``(B, heads, n, head_dim)`` -> the layer's output hidden states."""
        b, _, n, _ = attended.shape
        out = self.layer.self_attn.o_proj(attended.transpose(1, 2).reshape(b, n, -1).to(self.hidden.dtype))
        h = _residual(self.hidden, out, self.gate)
        y, gate = self.norm(self.layer.post_attention_layernorm, h, self.cond)
        return _residual(h, self.layer.mlp(y), gate)


def _attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, scale: float) -> Tensor:
    """Grouped-query attention; ``mask`` ``(B, Tq, Tk)`` bool (True: may attend)."""
    rep = q.shape[1] // k.shape[1]
    if rep > 1:
        k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
    return F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask[:, None], scale=scale)


class _Wrapper(nn.Module):
    """Holds a stock model under ``.model`` so parameter names match LeRobot's (``paligemma.model.*``)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model


class _PaliGemmaWithExpert(nn.Module):
    def __init__(self, cfg: Pi05Config) -> None:
        super().__init__()
        text = dict(
            hidden_size=cfg.vlm_width,
            intermediate_size=cfg.vlm_mlp_dim,
            num_hidden_layers=cfg.depth,
            num_attention_heads=cfg.num_heads,
            num_key_value_heads=cfg.num_kv_heads,
            head_dim=cfg.head_dim,
            vocab_size=cfg.vocab_size,
            hidden_activation="gelu_pytorch_tanh",
            rms_norm_eps=cfg.rms_norm_eps,
        )
        vision = dict(
            hidden_size=cfg.vision_width,
            intermediate_size=cfg.vision_mlp_dim,
            num_hidden_layers=cfg.vision_layers,
            num_attention_heads=cfg.vision_heads,
            patch_size=cfg.patch_size,
            image_size=cfg.vision_image_size,
            projection_dim=cfg.vlm_width,
            vision_use_head=False,
        )
        pg = PaliGemmaConfig(
            text_config=text,
            vision_config=vision,
            projection_dim=cfg.vlm_width,
            vocab_size=cfg.vocab_size,
            image_token_index=cfg.vocab_size - 1,
        )
        pg.text_config._attn_implementation = "sdpa"
        self.paligemma = _Wrapper(PaliGemmaModel(pg))
        expert = GemmaModel(
            GemmaConfig(**{**text, "hidden_size": cfg.expert_width, "intermediate_size": cfg.expert_mlp_dim})
        )
        expert.embed_tokens = None  # the expert reads action tokens, never words
        for layer in expert.layers:
            layer.input_layernorm = AdaRMSNorm(cfg.expert_width, cfg.expert_width, cfg.rms_norm_eps)
            layer.post_attention_layernorm = AdaRMSNorm(cfg.expert_width, cfg.expert_width, cfg.rms_norm_eps)
        expert.norm = AdaRMSNorm(cfg.expert_width, cfg.expert_width, cfg.rms_norm_eps)
        self.gemma_expert = _Wrapper(expert)

    @property
    def vlm(self) -> GemmaModel:
        return self.paligemma.model.language_model

    @property
    def expert(self) -> GemmaModel:
        return self.gemma_expert.model


class _Pi05Core(nn.Module):
    """The parameters LeRobot keeps under ``model.``."""

    def __init__(self, cfg: Pi05Config) -> None:
        super().__init__()
        self.paligemma_with_expert = _PaliGemmaWithExpert(cfg)
        w = cfg.expert_width
        self.action_in_proj = nn.Linear(cfg.max_action_dim, w)
        self.action_out_proj = nn.Linear(w, cfg.max_action_dim)
        self.time_mlp_in = nn.Linear(w, w)
        self.time_mlp_out = nn.Linear(w, w)


class Pi05Policy(GroupModes, nn.Module):
    """pi0.5 implementing :class:`mosar.policy.interface.Policy`. ``tokenizer``: a directory or file
    holding ``tokenizer.json`` (PaliGemma's for real weights)."""

    architecture = ARCHITECTURE

    def __init__(self, cfg: Pi05Config, tokenizer: str | Path) -> None:
        super().__init__()
        self.cfg = cfg
        self.tokenizer_path = Path(tokenizer)
        self.tokenizer = load_tokenizer(tokenizer)
        self.chunk_horizon, self.action_dim = cfg.chunk_horizon, cfg.action_dim
        self.open_loop_steps = cfg.open_loop_steps or cfg.chunk_horizon
        self.model = _Pi05Core(cfg)
        inject_adapter_in_model(
            LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_alpha, lora_dropout=0.0, target_modules=list(LORA_TARGETS)),
            self.model.paligemma_with_expert.vlm,
        )
        self.value_head = nn.Sequential(
            nn.LayerNorm(cfg.vlm_width),
            nn.Linear(cfg.vlm_width, cfg.value_hidden),
            nn.GELU(),
            nn.Linear(cfg.value_hidden, 1),
        )
        self.set_mode("posttrain")

    # ---- parameter groups and modes (Table A1)
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        pwe = self.model.paligemma_with_expert
        pg = pwe.paligemma.model
        vlm = [(n, p) for n, p in pwe.vlm.named_parameters()]
        expert_mods = [
            pwe.gemma_expert,
            self.model.action_in_proj,
            self.model.action_out_proj,
            self.model.time_mlp_in,
            self.model.time_mlp_out,
        ]
        return {
            "vision": [*pg.vision_tower.parameters(), *pg.multi_modal_projector.parameters()],
            "language_base": [p for n, p in vlm if "lora_" not in n],
            "language_lora": [p for n, p in vlm if "lora_" in n],
            "prefix": [],  # pi0.5's VLM body is adapted by LoRA only
            "expert": [p for m in expert_mods for p in m.parameters()],
            "value": list(self.value_head.parameters()),
        }

    TRAINABLE = {
        "pretrain": ("vision", "language_base", "expert"),  # openpi's full fine-tuning
        "posttrain": ("language_lora", "expert", "value"),  # Table A1: vision frozen, VLM LoRA, expert full
    }

    # ---- inputs
    def encode_vision(self, images: dict[str, Tensor]) -> Tensor:
        """uint8 ``(B, S, S, 3)`` per camera -> SigLIP tokens projected to the VLM width,
        ``(B, cameras * patches, W)``; images are resized to the SigLIP size and scaled to [-1, 1]."""
        pg = self.model.paligemma_with_expert.paligemma.model
        dtype = pg.vision_tower.embeddings.patch_embedding.weight.dtype
        size = self.cfg.vision_image_size
        out = []
        for cam in self.cfg.cameras:
            if cam not in images:
                raise ValueError(f"missing camera {cam!r}; this policy reads {list(self.cfg.cameras)}")
            img = images[cam]
            if img.dim() != 4 or img.shape[-1] != 3:
                raise ValueError(f"camera {cam!r} images must be (B, S, S, 3), got {tuple(img.shape)}")
            x = img.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
            if x.shape[-2:] != (size, size):
                x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
            feats = pg.vision_tower(pixel_values=x.to(dtype)).last_hidden_state
            out.append(pg.multi_modal_projector(feats))
        return torch.cat(out, dim=1)

    def tokenize(self, state: Tensor, prompts: list[str]) -> tuple[Tensor, Tensor]:
        """Token ids and validity ``(B, T)`` of the pi0.5 prompts (state discretised into the text)."""
        bins = discretize_state(state.detach().float().cpu().numpy(), self.cfg.state_bins, self.cfg.max_state_dim)
        texts = [format_prompt(p, b) for p, b in zip(prompts, bins)]
        enc = self.tokenizer(
            texts, padding="longest", truncation=True, max_length=self.cfg.max_token_len, return_tensors="pt"
        )
        ids = enc["input_ids"]
        if int(ids.max()) >= self.cfg.vocab_size:
            raise ValueError(f"tokenizer id {int(ids.max())} is outside the model's vocabulary ({self.cfg.vocab_size})")
        return ids, enc["attention_mask"].bool()

    def _prefix_embeddings(self, vision: Tensor, state: Tensor, prompts: list[str]) -> tuple[Tensor, Tensor]:
        b = vision.shape[0]
        if state.shape != (b, self.cfg.state_dim):
            raise ValueError(f"state must be (B={b}, {self.cfg.state_dim}), got {tuple(state.shape)}")
        if len(prompts) != b:
            raise ValueError(f"need one prompt per sample ({b}), got {len(prompts)}")
        ids, mask = self.tokenize(state, prompts)
        return self.embed_tokens(vision, ids.to(vision.device), mask.to(vision.device))

    def embed_tokens(self, vision: Tensor, ids: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Prefix embeddings and validity from vision tokens and ready token ids ``(B, T)``."""
        lang = self.model.paligemma_with_expert.vlm.embed_tokens(ids)  # scaled by sqrt(width) in transformers' Gemma
        tokens = torch.cat([vision.to(lang.dtype), lang], dim=1)
        pad = torch.cat([torch.ones(vision.shape[:2], dtype=torch.bool, device=vision.device), mask.bool()], dim=1)
        return tokens, pad

    def _suffix(self, x_t: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Action tokens and the adaRMS condition."""
        b, hz, dim = x_t.shape
        if (hz, dim) != (self.chunk_horizon, self.action_dim):
            raise ValueError(f"x_t must be (B, {self.chunk_horizon}, {self.action_dim}), got {tuple(x_t.shape)}")
        m = self.model
        x = F.pad(x_t, (0, self.cfg.max_action_dim - dim)).to(m.action_in_proj.weight.dtype)
        temb = time_embedding(t.reshape(b), self.cfg.expert_width, self.cfg.min_period, self.cfg.max_period)
        cond = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(temb.to(m.time_mlp_in.weight.dtype)))))
        return m.action_in_proj(x), cond

    def _actions_out(self, h: Tensor) -> Tensor:
        return self.model.action_out_proj(h.float().to(self.model.action_out_proj.weight.dtype)).float()[
            ..., : self.action_dim
        ]

    # ---- the policy interface
    def encode_prefix(self, vision: Tensor, state: Tensor, prompts: list[str]) -> Prefix:
        """The prefix through the VLM once: every layer's rotated keys / values are cached for the
        expert; the final-normed output's mean over valid tokens feeds the value head."""
        return self.prefix_from_embeddings(*self._prefix_embeddings(vision, state, prompts))

    def prefix_from_embeddings(self, tokens: Tensor, pad: Tensor) -> Prefix:
        """:meth:`encode_prefix` after tokenisation (also for ready token ids, via :meth:`embed_tokens`)."""
        vlm = self.model.paligemma_with_expert.vlm
        pos = torch.cumsum(pad.long(), dim=1) - 1
        cos, sin = vlm.rotary_emb(tokens, pos)
        mask = joint_attention_mask(pad, torch.zeros_like(pad))
        h, kv = tokens, []
        for layer in vlm.layers:
            s = _Stream(layer, _vlm_norm, h, None, cos, sin)
            kv.append((s.k, s.v))
            h = s.finish(_attend(s.q, s.k, s.v, mask, layer.self_attn.scaling))
        h = vlm.norm(h)
        w = pad.to(h.dtype)[..., None]
        pooled = (h * w).sum(1) / w.sum(1)
        return Prefix(h, pad, pooled, {"kv": kv, "n_valid": pad.sum(1)})

    def velocity(self, prefix: Prefix, x_t: Tensor, t: Tensor) -> Tensor:
        """The action expert over the cached prefix, with gradients: ``v(x_t, t | prefix)`` ``(B, H, D)``."""
        if "kv" not in prefix.cache:
            raise ValueError("this prefix carries no KV cache; build it with Pi05Policy.encode_prefix")
        x, cond = self._suffix(x_t, t)
        expert, vlm = self.model.paligemma_with_expert.expert, self.model.paligemma_with_expert.vlm
        b, hz = x.shape[:2]
        pos = prefix.cache["n_valid"][:, None] + torch.arange(hz, device=x.device)[None]
        cos, sin = vlm.rotary_emb(x, pos)
        mask = torch.cat(
            [prefix.mask[:, None, :].expand(b, hz, -1), torch.ones(b, hz, hz, dtype=torch.bool, device=x.device)], dim=2
        )
        for layer, (pk, pv) in zip(expert.layers, prefix.cache["kv"]):
            s = _Stream(layer, _expert_norm, x, cond, cos, sin)
            k, v = torch.cat([pk.to(s.k.dtype), s.k], dim=2), torch.cat([pv.to(s.v.dtype), s.v], dim=2)
            x = s.finish(_attend(s.q, k, v, mask, layer.self_attn.scaling))
        return self._actions_out(expert.norm(x, cond)[0])

    def joint_velocity(self, vision: Tensor, state: Tensor, prompts: list[str], x_t: Tensor, t: Tensor) -> Tensor:
        """The uncached forward of LeRobot / openpi training: prefix and action tokens through both
        transformers layer by layer with one joint attention. Equals ``velocity(encode_prefix(...))``."""
        tokens, pad = self._prefix_embeddings(vision, state, prompts)
        x, cond = self._suffix(x_t, t)
        pwe = self.model.paligemma_with_expert
        b, tp, hz = tokens.shape[0], tokens.shape[1], x.shape[1]
        full_pad = torch.cat([pad, torch.ones(b, hz, dtype=torch.bool, device=x.device)], dim=1)
        block = torch.zeros_like(full_pad)
        block[:, tp] = True  # the first action token opens the second block
        mask = joint_attention_mask(full_pad, block)
        pos = torch.cumsum(full_pad.long(), dim=1) - 1
        cos, sin = pwe.vlm.rotary_emb(tokens, pos)
        h = [tokens, x]
        for vl, el in zip(pwe.vlm.layers, pwe.expert.layers):
            streams = [
                _Stream(vl, _vlm_norm, h[0], None, cos[:, :tp], sin[:, :tp]),
                _Stream(el, _expert_norm, h[1], cond, cos[:, tp:], sin[:, tp:]),
            ]
            q = torch.cat([s.q for s in streams], dim=2)
            k = torch.cat([s.k.to(q.dtype) for s in streams], dim=2)
            v = torch.cat([s.v.to(q.dtype) for s in streams], dim=2)
            att = _attend(q, k, v, mask, vl.self_attn.scaling)
            h = [streams[0].finish(att[:, :, :tp]), streams[1].finish(att[:, :, tp:])]
        return self._actions_out(pwe.expert.norm(h[1], cond)[0])

    def value(self, prefix: Prefix) -> Tensor:
        """A value head on the prefix output averaged over valid prefix tokens (RLinf's choice)."""
        return self.value_head(prefix.pooled.float().to(self.value_head[1].weight.dtype)).squeeze(-1).float()

    def extra_files(self) -> dict[str, bytes]:
        """Files a checkpoint carries besides weights and config: the tokenizer, so it is self-contained."""
        f = self.tokenizer_path / TOKENIZER_FILE if self.tokenizer_path.is_dir() else self.tokenizer_path
        return {TOKENIZER_FILE: f.read_bytes()}
