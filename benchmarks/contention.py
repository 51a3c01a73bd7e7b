"""How much slower is one training iteration beside a competing CPU-bound process, and which thread setting helps?

One ``cpu``-preset iteration (``--method``, default grpo) from the packaged base, each in a fresh subprocess:
alone, then beside ``--competitors`` busy processes (``--competitor``: pure-Python loops, one core each, or torch
matmul loops at torch's default threads, as another training job), under each thread
setting: torch's default threads with OpenMP's default wait policy, ``OMP_WAIT_POLICY=PASSIVE`` (idle OpenMP
threads sleep instead of spinning), and one torch thread. Prints each iteration's time and its ratio to the idle
default, side by side in one run (the machine is noisy: compare ratios within a run, not across runs).

    python benchmarks/contention.py                  # ~10 min on 2 cores
    python benchmarks/contention.py --method mosar --competitors 1
    python benchmarks/contention.py --competitor torch   # beside another torch job (OpenMP threads on both sides)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, os, sys, time
from dataclasses import replace
os.environ.setdefault("MUJOCO_GL", "egl"); os.environ.setdefault("HF_HUB_OFFLINE", "1")
import torch
from mosar.method.config import CPU_TRAIN
from mosar.method.trainer import Trainer
from mosar.policy.checkpoint import packaged_base
method, out, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
groups = dict(grpo_group_size=8) if method == "grpo" else {}
cfg = replace(CPU_TRAIN, method=method, checkpoint=str(packaged_base()), out=out, iterations=1, tensorboard=False,
              threads=threads, **groups)
tr = Trainer(cfg, progress=False)
try:
    m = tr.iteration_step()
finally:
    tr.close()
print(json.dumps({k: m[k] for k in ("time/total", "time/rollout", "time/rl", "time/teacher_targets", "time/distill")}
                 | {"torch_threads": torch.get_num_threads()}))
"""

COMPETITORS = {
    "python": "while True: pass",  # one core, no threads
    "torch": "import torch\na = torch.randn(768, 768)\nwhile True:\n    a @ a",  # another torch job: default threads
}

# "default": OpenMP's own wait policy (mosar sets PASSIVE unless told not to); "passive": what mosar now sets
SETTINGS = {
    "default": ({"MOSAR_OMP_DEFAULT": "1"}, 0),
    "passive": ({"OMP_WAIT_POLICY": "PASSIVE"}, 0),
    "1 thread": ({"MOSAR_OMP_DEFAULT": "1"}, 1),
}


def one_iteration(method: str, env: dict, threads: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="contention_") as out:
        res = subprocess.run(
            [sys.executable, "-c", CHILD, method, os.path.join(out, "run"), str(threads)],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            check=True,
        )
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="grpo", choices=["grpo", "ppo", "mosar"])
    ap.add_argument("--competitors", type=int, default=1, help="busy processes beside the contended runs")
    ap.add_argument(
        "--competitor",
        default="python",
        choices=list(COMPETITORS),
        help="python: a pure-Python loop (one core); torch: matmuls at torch's default threads, as another training job",
    )
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    a = ap.parse_args()
    rows = [("alone", s, one_iteration(a.method, *SETTINGS[s])) for s in ("default",)]
    busy = [subprocess.Popen([sys.executable, "-c", COMPETITORS[a.competitor]]) for _ in range(a.competitors)]
    try:
        time.sleep(1.0)
        rows += [
            (f"beside {a.competitors} {a.competitor}", s, one_iteration(a.method, *SETTINGS[s])) for s in a.settings
        ]
    finally:
        for p in busy:
            p.kill()
    idle = rows[0][2]["time/total"]
    print(f"one cpu-preset {a.method} iteration, {os.cpu_count()} cores")
    print("| load | threads | torch threads | iteration s | rollout s | update s | ratio to idle |")
    print("|---|---|---|---|---|---|---|")
    for load, setting, r in rows:
        update = r["time/total"] - r["time/rollout"]
        print(
            f"| {load} | {setting} | {r['torch_threads']} | {r['time/total']:.1f} | {r['time/rollout']:.1f} | {update:.1f} | "
            f"{r['time/total'] / idle:.2f} |"
        )


if __name__ == "__main__":
    main()
