"""Scale-out measured side by side in one run on this machine (issue 10, part 6):

  envs      control steps/s and chunks/s of SubprocEnvs and RayEnvs (local Ray) at 8, 16 and 32 envs,
            H = 8 chunks with random actions, against raw MuJoCo (mj_step + both cameras, one env)
  learners  one smoke-sized training iteration (the packaged base, the same total envs) with 1 and with
            2 gloo ranks (torchrun), wall time per iteration from its metrics

Usage: .venv/bin/python benchmarks/scaling.py [--seconds 4] [--workers 2] [--skip-learners]
Targets: RayEnvs >= 0.8 x SubprocEnvs on one machine; a 2-rank iteration <= 1.2 x a 1-rank iteration.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np


def _rate(envs, seconds: float, horizon: int = 8) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    envs.reset()
    left, steps, chunks, t0 = 150, 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if left < horizon:
            envs.reset()
            left = 150
        step = envs.step_chunk(rng.uniform(-1, 1, (envs.num_envs, horizon, 5)))
        steps += int(step.executed.sum())
        chunks += envs.num_envs
        left -= horizon
    dt = time.perf_counter() - t0
    return steps / dt, chunks / dt


def _learners(ranks: int, iterations: int = 3) -> float:
    from mosar.policy.checkpoint import packaged_base

    out = tempfile.mkdtemp(prefix=f"scaling_{ranks}r_")
    try:
        cmd = [
            "-m",
            "mosar",
            "train",
            "smoke",
            "--checkpoint",
            str(packaged_base()),
            "--out",
            out,
            "--iterations",
            str(iterations),
            "--threads",
            "1",
            "--envs-per-task",
            "8",
            "--teacher-envs-per-task",
            "4",
            "--student-env-split",
            "2",
            "2",
            "--episode-chunks",
            "6",
        ]
        launcher = (
            [sys.executable]
            if ranks == 1
            else [
                os.path.join(os.path.dirname(sys.executable), "torchrun"),
                "--nproc-per-node",
                str(ranks),
                "--master-port",
                "29633",
            ]
        )
        subprocess.run(launcher + cmd, check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
        return float(np.mean([r["time/total"] for r in rows[1:]]))  # the first iteration warms up
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    from mosar.envs.tabletop import TabletopEnv  # GL backend before mujoco
    from mosar.envs.ray_envs import RayEnvs, connect
    from mosar.envs.vector import EnvSpec, SubprocEnvs

    import mujoco

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-learners", action="store_true")
    args = p.parse_args()
    env = TabletopEnv("SauceBottlesCrate", seed=0)
    env.reset()
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < args.seconds:
        mujoco.mj_step(env.model, env.data, nstep=env.config.substeps)
        env.render("external")
        env.render("wrist")
        n += 1
    raw = n / (time.perf_counter() - t0)
    env.close()
    print(f"raw MuJoCo + 2 cameras, 1 env, 1 core: {raw:.0f} control steps/s")
    connect("local", num_cpus=args.workers)
    print(
        f"{'envs':>5} {'subproc steps/s':>16} {'ray steps/s':>12} {'ray / subproc':>14} {'subproc chunks/s':>17} {'ray chunks/s':>13}"
    )
    for n_envs in (8, 16, 32):
        specs = [EnvSpec("SauceBottlesCrate", i) for i in range(n_envs)]
        res = {}
        for name, backend in (("subproc", SubprocEnvs), ("ray", RayEnvs)):
            envs = backend(specs, seed=0, num_workers=args.workers)
            try:
                res[name] = _rate(envs, args.seconds)
            finally:
                envs.close()
        (s, sc), (r, rc) = res["subproc"], res["ray"]
        print(f"{n_envs:>5} {s:>16.0f} {r:>12.0f} {r / s:>14.2f} {sc:>17.1f} {rc:>13.1f}")
    if not args.skip_learners:
        one, two = _learners(1), _learners(2)
        print(
            f"learners (smoke preset, 2 tasks x 8 envs, the packaged base): 1 rank {one:.1f} s/iteration, "
            f"2 gloo ranks {two:.1f} s/iteration, ratio {two / one:.2f} (target <= 1.2)"
        )


if __name__ == "__main__":
    main()
