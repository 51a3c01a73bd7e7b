"""Built-in VLA speed, measured side by side in one run:

  * per-chunk inference latency (vision + prefix + N = 10 Euler steps of the expert) at batch 1 and 64,
    with the share of text, vision, prefix and expert;
  * one training step (forward + backward + AdamW) on a minibatch of 512 in post-training mode, with
    the same split (vision features cached, as the trainer does).

Usage: .venv/bin/python benchmarks/policy_speed.py [--checkpoint DIR] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import torch


def _median(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main() -> None:
    from mosar.flow.sampling import euler_sample, transition_logprob
    from mosar.policy.builtin import BuiltinVLA
    from mosar.policy.checkpoint import load_policy

    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args()
    policy = load_policy(args.checkpoint) if args.checkpoint else BuiltinVLA()
    cfg = policy.cfg
    print(
        f"built-in VLA, width {cfg.width}, H={cfg.chunk_horizon}, D={cfg.action_dim}, {cfg.image_size}px, torch threads {torch.get_num_threads()}"
    )
    prompts_pool = [f"put the red bbq sauce bottle in crate number {i}" for i in range(20)]
    print(f"{'batch':>6s} {'text ms':>9s} {'vision ms':>10s} {'prefix ms':>10s} {'expert ms':>10s} {'total ms':>9s}")
    for b in (1, 64):
        g = torch.Generator().manual_seed(0)
        images = {
            c: torch.randint(0, 256, (b, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
            for c in cfg.cameras
        }
        state = torch.randn(b, cfg.state_dim, generator=g)
        prompts = [prompts_pool[i % 20] for i in range(b)]
        noise = torch.randn(b, cfg.chunk_horizon, cfg.action_dim, generator=g)
        with torch.no_grad():
            policy.encode_prefix(policy.encode_vision(images), state, prompts)  # warm-up
            t_text = _median(lambda: (policy.text._cache.clear(), policy.text(prompts)), args.repeats)
            t_vis = _median(lambda: policy.encode_vision(images), args.repeats)
            vis = policy.encode_vision(images)
            t_pre = _median(lambda: policy.encode_prefix(vis, state, prompts), args.repeats)  # text from the cache
            pre = policy.encode_prefix(vis, state, prompts)
            t_exp = _median(
                lambda: euler_sample(lambda x, t: policy.velocity(pre, x, t), noise, args.steps), args.repeats
            )
        total = t_text + t_vis + t_pre + t_exp
        print(
            f"{b:6d} {1e3 * t_text:9.1f} {1e3 * t_vis:10.1f} {1e3 * t_pre:10.1f} {1e3 * t_exp:10.1f} {1e3 * total:9.1f}"
        )

    # training step at minibatch 512, post-training mode (LoRA, prefix, expert, value; vision frozen and cached)
    policy.set_mode("posttrain")
    b = 512
    g = torch.Generator().manual_seed(1)
    images = {
        c: torch.randint(0, 256, (b, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
        for c in cfg.cameras
    }
    with torch.no_grad():
        vis = policy.encode_vision(images)
    state = torch.randn(b, cfg.state_dim, generator=g)
    prompts = [prompts_pool[i % 20] for i in range(b)]
    x_t = torch.randn(b, cfg.chunk_horizon, cfg.action_dim, generator=g)
    x_next = torch.randn(b, cfg.chunk_horizon, cfg.action_dim, generator=g)
    t = torch.full((b,), 0.9)
    opt = torch.optim.AdamW([q for q in policy.parameters() if q.requires_grad], lr=1e-6)

    def step():
        t0 = time.perf_counter()
        policy.text(prompts)  # the text encoder alone, timed
        t1 = time.perf_counter()
        pre = policy.encode_prefix(vis, state, prompts)  # encodes the 20 unique prompts again, with grad
        t2 = time.perf_counter()
        logp = transition_logprob(lambda x, tt: policy.velocity(pre, x, tt), x_t, x_next, t, 10, 0.5)
        loss = -logp.mean() * 1e-6 + policy.value(pre).pow(2).mean()
        t3 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        opt.step()
        t4 = time.perf_counter()
        return t1 - t0, (t2 - t1) - (t1 - t0), t3 - t2, t4 - t3

    step()
    runs = [step() for _ in range(max(2, args.repeats // 2))]
    med = [sorted(r[i] for r in runs)[len(runs) // 2] for i in range(4)]
    print(
        f"train step, minibatch {b}: {1e3 * (med[1] + med[0] + med[2] + med[3]):.0f} ms "
        f"(text {1e3 * med[0]:.0f}, prefix {1e3 * max(med[1], 0):.0f}, expert {1e3 * med[2]:.0f}, backward+AdamW {1e3 * med[3]:.0f})"
    )


if __name__ == "__main__":
    main()
