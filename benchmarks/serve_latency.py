"""Round-trip latency of `mosar serve` against in-process inference, measured side by side in one run
(the packaged base, one observation per request, the deterministic sampler with N Euler steps):

  in-process   policy_actions(...) on one observation (what `mosar eval` does per env)
  1 client     openpi_client.WebsocketClientPolicy.infer, one client
  8 clients    the same, 8 clients in threads at once (inference is serialised on the server)

Usage: .venv/bin/python benchmarks/serve_latency.py [--requests 60] [--num-steps 10] [--threads 1]
Target (issue 11): server overhead (1 client p50 / in-process p50 - 1) <= 20 % at batch 1.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import torch


def _obs(policy, i: int) -> dict:
    r = np.random.default_rng(i)
    s = policy.cfg.image_size
    return {
        "external": r.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "wrist": r.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "state": r.uniform(-1, 1, 6).astype(np.float32),
        "prompt": "Put the red bbq sauce bottle in the crate",
        "noise": r.normal(size=(policy.chunk_horizon, policy.action_dim)).astype(np.float32),
    }


def _pct(ms: list[float]) -> str:
    return f"p50 {np.percentile(ms, 50):7.1f} ms   p99 {np.percentile(ms, 99):7.1f} ms"


def main() -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from mosar.policy.checkpoint import packaged_base
    from mosar.policy.act import policy_actions
    from mosar.policy.checkpoint import load_policy
    from mosar.serve import PolicyServer

    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=60)
    ap.add_argument("--num-steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = load_policy(packaged_base()).eval()
    obs = [_obs(policy, i) for i in range(args.requests)]

    def local(o):
        batch = {k: o[k][None] for k in ("external", "wrist", "state")}
        return policy_actions(
            policy, batch, [o["prompt"]], None, args.num_steps, noise=torch.from_numpy(o["noise"])[None]
        )

    rows = {}
    with PolicyServer(policy, "packaged base", port=0, num_steps=args.num_steps) as server:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        for o in obs[:5]:  # warm-up of both paths
            local(o), client.infer(o)
        inproc, remote = [], []
        for o in obs:  # interleaved, so drift of the machine's load hits both alike
            t0 = time.perf_counter()
            local(o)
            inproc.append(1000 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            client.infer(o)
            remote.append(1000 * (time.perf_counter() - t0))
        rows["in-process"], rows["1 client"] = inproc, remote
        many: list[float] = []
        lock = threading.Lock()

        def work(k: int) -> None:
            c = WebsocketClientPolicy("127.0.0.1", server.port)
            for o in obs[k::8]:
                t0 = time.perf_counter()
                c.infer(o)
                with lock:
                    many.append(1000 * (time.perf_counter() - t0))

        threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        rows["8 clients"] = many
    print(f"packaged base, N={args.num_steps}, {args.requests} requests, torch threads {args.threads}")
    for name, ms in rows.items():
        print(f"  {name:11s} {_pct(ms)}")
    over = np.percentile(rows["1 client"], 50) / np.percentile(rows["in-process"], 50) - 1
    print(
        f"  8 clients: {len(rows['8 clients']) / wall:.1f} requests/s aggregate "
        f"(1 client serial: {1000 / np.mean(rows['1 client']):.1f}/s)"
    )
    print(f"server overhead at batch 1 (p50): {100 * over:+.1f} %  (target <= 20 %)")


if __name__ == "__main__":
    main()
