"""LeRobot's pi05 (its source, prepared by run.sh) against mosar.policy.pi05 from the same random weights,
at a tiny size on the CPU: state-dict names (which LeRobot tensors load, which are skipped by the
ignore list), 10-step Euler action chunks, and the export.

Prints three lines and exits non-zero when actions differ by more than 1e-5."""

from __future__ import annotations

import sys
import tempfile
from dataclasses import replace

import torch
import transformers.utils.import_utils as iu
from transformers import CONFIG_MAPPING, PaliGemmaConfig, SiglipVisionConfig

# torchvision is stubbed for LeRobot's imports (run.sh); transformers must not think it is installed
_available = iu._is_package_available
iu._is_package_available = lambda name, *a, **k: (False, "N/A") if name == "torchvision" else _available(name, *a, **k)
iu.is_torchvision_available.cache_clear()

import lerobot.policies.pi05.modeling_pi05 as M  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402

from mosar.flow.sampling import euler_sample  # noqa: E402
from mosar.policy.pi05 import PI05, Pi05Policy, lerobot_state_dict, load_lerobot_state_dict  # noqa: E402
from mosar.policy.pi05.prompt import build_tokenizer  # noqa: E402
from mosar.policy.pi05.keys import IGNORED_SUFFIXES  # noqa: E402

W, E, DEPTH, HEAD = 64, 32, 2, 8  # LeRobot's attention hard-codes 8 heads
M.get_gemma_config = lambda v: M.GemmaConfig(
    width=W if v == "gemma_2b" else E,
    depth=DEPTH,
    mlp_dim=128 if v == "gemma_2b" else 64,
    num_heads=8,
    num_kv_heads=1,
    head_dim=HEAD,
)
_setattr = SiglipVisionConfig.__setattr__
SiglipVisionConfig.__setattr__ = lambda self, k, v: (
    None if (k, v) in (("intermediate_size", 4304), ("projection_dim", 2048)) else _setattr(self, k, v)
)
M.CONFIG_MAPPING = {
    "gemma": CONFIG_MAPPING["gemma"],
    "paligemma": lambda: PaliGemmaConfig(
        text_config={"hidden_size": W},
        projection_dim=W,
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            patch_size=8,
            image_size=32,
            projection_dim=W,
            vision_use_head=False,
        ),
    ),
}


def main() -> int:
    torch.manual_seed(0)
    ref = M.PI05Pytorch(PI05Config(dtype="float32", device="cpu", image_resolution=(32, 32))).eval()
    with torch.no_grad():  # adaRMS starts at zero weight: randomise it so the time conditioning is compared too
        for n, p in ref.named_parameters():
            if "dense.weight" in n:
                p.normal_(0, 0.05)
    cfg = replace(
        PI05,
        vlm_width=W,
        vlm_mlp_dim=128,
        depth=DEPTH,
        num_heads=8,
        num_kv_heads=1,
        head_dim=HEAD,
        expert_width=E,
        expert_mlp_dim=64,
        vision_width=32,
        vision_mlp_dim=64,
        vision_layers=1,
        vision_heads=2,
        patch_size=8,
        vision_image_size=32,
        action_dim=32,
        state_dim=32,
        image_size=32,
        cameras=("base", "wrist"),
    )
    ours = Pi05Policy(cfg, build_tokenizer(["parity"], tempfile.mkdtemp(), 300))
    theirs = {f"model.{k}": v for k, v in ref.state_dict().items()}
    report = load_lerobot_state_dict(ours, theirs)
    ours.eval()
    skipped = sorted(k for k in theirs if k.endswith(IGNORED_SUFFIXES))
    print(
        f"state dict: {len(theirs) - len(skipped)} of LeRobot's {len(theirs)} tensors loaded, skipped by the ignore list "
        f"{skipped}, unused {report['unexpected']}, ours not in LeRobot's {len(report['missing'])} (LoRA factors, value head)"
    )
    b, n = 3, 20
    g = torch.Generator().manual_seed(1)
    u8 = {c: torch.randint(0, 255, (b, 32, 32, 3), dtype=torch.uint8, generator=g) for c in cfg.cameras}
    images = [u8[c].permute(0, 3, 1, 2).float() / 127.5 - 1.0 for c in cfg.cameras]
    img_masks = [torch.ones(b, dtype=torch.bool) for _ in cfg.cameras]
    ids = torch.randint(3, cfg.vocab_size, (b, n), generator=g)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[1:, 12:] = False  # padded prompts
    noise = torch.randn(b, 50, 32, generator=g)
    with torch.no_grad():
        a_ref = ref.sample_actions(images, img_masks, ids, mask, noise=noise, num_steps=10)
        prefix = ours.prefix_from_embeddings(*ours.embed_tokens(ours.encode_vision(u8), ids, mask))
        a_ours = euler_sample(lambda x, t: ours.velocity(prefix, x, t), noise, 10)
    diff = float((a_ref - a_ours).abs().max())
    print(
        f"actions (10 Euler steps, fp32, batch {b}): max |LeRobot - MOSAR| = {diff:.2e} (mean |a| {float(a_ref.abs().mean()):.2f})"
    )
    back = lerobot_state_dict(ours, flat_vision=True)
    same = back.keys() == {k for k in theirs if not k.endswith("lm_head.weight")} and all(
        torch.equal(back[k], theirs[k]) for k in back
    )
    print(f"export: our LeRobot-named state dict equals LeRobot's tensor for tensor: {same}")
    return 0 if diff <= 1e-5 and same else 1


if __name__ == "__main__":
    sys.exit(main())
