"""The built-in VLA on a GPU, side by side with the CPU in one run (scripts/gpu_check.sh runs it):

  1. per-chunk inference (vision + prefix + N = 10 Euler steps) at batch 1 and 64, CPU vs the device;
  2. host <-> device synchronisations per rollout chunk of the trainer (torch's sync debug mode counts
     them; the rollout loop is meant to have one transfer in and one out per chunk);
  3. two smoke iterations of MOSAR on the device (real envs), then 20 evaluation episodes there.

``--device cpu`` runs the same checks on the CPU (a dry run of the script itself).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings

import torch


def _timed(fn, device, repeats=5):
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main() -> int:
    from mosar.demo import packaged_base
    from mosar.eval.run import evaluate
    from mosar.flow.sampling import euler_sample
    from mosar.method.config import SMOKE_TRAIN
    from mosar.method.trainer import Trainer
    from mosar.policy.checkpoint import load_policy
    from mosar.policy.device import autocast, resolve_device

    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    args = p.parse_args()
    dev = resolve_device(args.device)
    base = str(packaged_base())
    print(
        f"device {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'CPU'}), torch {torch.__version__}"
    )

    # 1. inference, CPU vs device
    print(f"[1] {'batch':>5s} {'cpu ms':>8s} {str(dev) + ' ms':>10s} {'ratio':>6s}")
    pols = {"cpu": load_policy(base).eval(), "dev": load_policy(base).to(dev).eval()}
    for b in (1, 64):
        g = torch.Generator().manual_seed(0)
        cfg = pols["cpu"].cfg
        images = {
            c: torch.randint(0, 256, (b, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
            for c in cfg.cameras
        }
        state, noise = (
            torch.randn(b, cfg.state_dim, generator=g),
            torch.randn(b, cfg.chunk_horizon, cfg.action_dim, generator=g),
        )
        prompts = ["put the bbq sauce in the crate"] * b
        ms = {}
        for key, pol in pols.items():
            d = torch.device("cpu") if key == "cpu" else dev

            @torch.no_grad()
            def chunk(pol=pol, d=d):
                with autocast(d):
                    pre = pol.encode_prefix(
                        pol.encode_vision({c: v.to(d) for c, v in images.items()}), state.to(d), prompts
                    )
                    return euler_sample(lambda x, t: pol.velocity(pre, x, t), noise.to(d), 10).float().cpu()

            chunk()
            ms[key] = 1e3 * _timed(chunk, d)
        print(f"[1] {b:5d} {ms['cpu']:8.1f} {ms['dev']:10.1f} {ms['cpu'] / ms['dev']:6.2f}x")

    # 2 + 3. a smoke training on the device, counting synchronisations in its rollout
    out = tempfile.mkdtemp()
    tr = Trainer(SMOKE_TRAIN.override(checkpoint=base, out=f"{out}/run", device=str(dev), iterations=2), progress=False)
    try:
        plans = tr.plan()[0]
        if dev.type == "cuda":
            torch.cuda.set_sync_debug_mode("warn")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            raw = tr.rollout(plans)
        if dev.type == "cuda":
            torch.cuda.set_sync_debug_mode(0)
        chunks = int(raw["valid"].sum())
        syncs = sum("synchroniz" in str(w.message) for w in caught)
        print(
            f"[2] rollout: {chunks} env-chunks, {raw['valid'].shape[0]} policy calls, {syncs} synchronising calls "
            f"({syncs / max(raw['valid'].shape[0], 1):.1f} per policy call)"
        )
        t0 = time.perf_counter()
        history = tr.run()
    finally:
        tr.close()
    finite = all(torch.isfinite(q).all() for q in tr.policy.parameters())
    print(
        f"[3] smoke MOSAR on {dev}: {len(history)} iterations in {time.perf_counter() - t0:.1f} s, rollout success "
        f"{[round(m['success'], 2) for m in history]}, parameters finite: {finite}"
    )
    s = evaluate(
        f"{out}/run",
        ["trained"],
        f"{out}/eval",
        trials=1,
        reps=1,
        tasks=["SauceBottlesCrate", "MustardInRightBin"],
        seeds=(7,),
        progress=False,
        device=str(dev),
    )
    print(f"[3] evaluation on {dev}: {s['episodes']} episodes in {s['seconds']:.1f} s")
    return 0 if finite else 1


if __name__ == "__main__":
    raise SystemExit(main())
