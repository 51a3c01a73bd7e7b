"""pi0.5 on a GPU: this port against LeRobot's pi05 from the same random weights, then the time of one
MOSAR minibatch at pi0.5 size in bf16. Run by scripts/gpu_check_pi05.sh (which installs LeRobot 0.6.x,
Python >= 3.12); prints one line per check and exits non-zero when a check fails.

  1. LeRobot's ``PI05Pytorch`` (gemma_2b + gemma_300m, fp32) is built with random weights; its state
     dict loads into ``mosar.policy.pi05.Pi05Policy`` through the LeRobot key mapping.
  2. Both sample a 50-step chunk from the same images, token ids and x_1 with 10 Euler steps:
     max |a_lerobot - a_mosar| must be <= 1e-3 (fp32).
  3. One MOSAR minibatch (vision cached; prefix with LoRA, one PPO transition log-prob, one
     distillation loss; backward; AdamW) under bf16 autocast, median of 5, with peak memory.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace

import torch


def main() -> int:
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    from mosar.flow.distill import distillation_loss, sample_distill_time
    from mosar.flow.sampling import euler_sample, transition_logprob
    from mosar.policy.device import autocast
    from mosar.policy.pi05 import PI05, Pi05Policy, load_lerobot_state_dict
    from mosar.policy.pi05.prompt import build_tokenizer

    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--tokens", type=int, default=48)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    dev = torch.device("cuda")
    torch.manual_seed(0)
    lr_cfg = PI05Config(dtype="float32", device="cuda")
    ref = PI05Pytorch(lr_cfg).to(dev).eval()
    tok = build_tokenizer(["a tokenizer for the check only; token ids are fed directly"], tempfile.mkdtemp(), 300)
    cfg = replace(
        PI05,
        action_dim=lr_cfg.max_action_dim,
        state_dim=lr_cfg.max_state_dim,
        image_size=224,
        chunk_horizon=lr_cfg.chunk_size,
        cameras=("base", "wrist"),
    )
    ours = Pi05Policy(cfg, tok)
    report = load_lerobot_state_dict(ours, {f"model.{k}": v for k, v in ref.state_dict().items()})
    ours = ours.to(dev).eval()
    print(
        f"[1] LeRobot PI05Pytorch -> mosar Pi05Policy: {sum(t.numel() for t in ref.parameters()) / 1e9:.2f} B parameters, "
        f"unused LeRobot keys {report['unexpected']}, ours not in LeRobot's: {len(report['missing'])} (LoRA, value head)"
    )

    b = args.batch
    g = torch.Generator(device="cpu").manual_seed(1)
    images_u8 = {
        c: torch.randint(0, 255, (b, 224, 224, 3), dtype=torch.uint8, generator=g).to(dev) for c in cfg.cameras
    }
    images = [images_u8[c].permute(0, 3, 1, 2).float() / 127.5 - 1.0 for c in cfg.cameras]
    img_masks = [torch.ones(b, dtype=torch.bool, device=dev) for _ in cfg.cameras]
    ids = torch.randint(3, cfg.vocab_size, (b, args.tokens), generator=g).to(dev)
    mask = torch.ones(b, args.tokens, dtype=torch.bool, device=dev)
    mask[b // 2 :, args.tokens // 2 :] = False  # some padded prompts
    noise = torch.randn(b, cfg.chunk_horizon, cfg.max_action_dim, generator=g).to(dev)
    with torch.no_grad():
        a_ref = ref.sample_actions(images, img_masks, ids, mask, noise=noise, num_steps=10)
        prefix = ours.prefix_from_embeddings(*ours.embed_tokens(ours.encode_vision(images_u8), ids, mask))
        a_ours = euler_sample(lambda x, t: ours.velocity(prefix, x, t), noise, 10)
    diff = float((a_ref.float() - a_ours.float()).abs().max())
    ok = diff <= 1e-3
    print(
        f"[2] actions, fp32, 10 Euler steps, batch {b}: max |LeRobot - MOSAR| = {diff:.2e} ({'ok' if ok else 'FAIL'}, limit 1e-3)"
    )
    del ref
    torch.cuda.empty_cache()

    ours.train()
    params = [q for q in ours.parameters() if q.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-6)
    with torch.no_grad(), autocast(dev):
        vision = ours.encode_vision(images_u8)  # cached per stored sample in post-training
    x_t = noise[..., : cfg.action_dim] if cfg.action_dim < cfg.max_action_dim else noise
    x_next, t = x_t * 0.9, torch.full((b,), 0.9, device=dev)

    def minibatch():
        with autocast(dev):
            pre = ours.prefix_from_embeddings(*ours.embed_tokens(vision, ids, mask))
            logp = transition_logprob(lambda x, tt: ours.velocity(pre, x, tt), x_t, x_next, t, 10, 0.5)
            tt = sample_distill_time(b, torch.Generator().manual_seed(2)).to(dev)
            dl = distillation_loss(lambda x, s: ours.velocity(pre, x, s), x_next.detach(), torch.randn_like(x_t), tt)
            loss = -logp.float().mean() * 1e-3 + dl.float().mean() + ours.value(pre).float().square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        torch.cuda.synchronize()

    minibatch()
    torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        minibatch()
        times.append(time.perf_counter() - t0)
    med = sorted(times)[len(times) // 2]
    print(
        f"[3] one MOSAR minibatch at pi0.5 size, bf16 autocast, batch {b}, {args.tokens} tokens: {1000 * med:.0f} ms "
        f"(median of {args.repeats}), peak memory {torch.cuda.max_memory_allocated() / 2**30:.1f} GiB, "
        f"trainable {sum(q.numel() for q in params) / 1e6:.0f} M parameters"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
