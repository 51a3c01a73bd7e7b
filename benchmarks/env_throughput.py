"""Control steps per second of the tabletop suite with both 64x64 cameras, measured side by side:

  raw       mj_step over the substeps of one control step + rendering both cameras (no env logic)
  env-step  TabletopEnv.step, rendering both cameras every control step
  env-chunk TabletopEnv.step_chunk of H steps, rendering once per chunk (what rollouts do)
  batched   SubprocEnvs over N envs and W worker processes, per step (H = 1) and per chunk

Each mode for every suite version (default v1 and v2) in one run, with the ratio of the last to the first.

With ``--compare SUITE`` (an env suite, e.g. mosar.envs.libero:libero_object) it instead measures, side by side in
one run, the built-in suite and that one through the same batched workers, with both cameras at the built-in VLA's
64 px and without cameras, and prints the ratio.

Usage: .venv/bin/python benchmarks/env_throughput.py [--task T] [--envs 16] [--workers 2] [--seconds 3] [--suites v1 v2]
       .venv/bin/python benchmarks/env_throughput.py --compare mosar.envs.libero:libero_object [--envs 4]
Target on a 2-core machine: >= 250 control steps/s aggregate with two 64x64 cameras.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _timed(fn, seconds: float) -> float:
    """Calls of ``fn`` (each returning its control steps) per second over about ``seconds``."""
    fn()  # warm-up
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += fn()
    return steps / (time.perf_counter() - t0)


def compare(other: str, n_envs: int, workers: int, chunk: int, seconds: float, suite_version: str) -> None:
    """Control steps/s of the built-in suite and ``other`` through SubprocEnvs, with and without cameras."""
    from mosar.envs.suite import get_suite
    from mosar.envs.tabletop import EnvConfig
    from mosar.envs.vector import EnvSpec, SubprocEnvs

    rng = np.random.default_rng(0)
    limit = 10_000  # no episode ends while timed
    cfg = EnvConfig(image_size=64, time_limit=limit, suite=suite_version)
    suites = {"tabletop " + suite_version: get_suite("tabletop", cfg), other: get_suite(other, cfg)}
    rows: dict[str, dict[str, float]] = {}
    for label, suite in suites.items():
        task = suite.tasks("train")[0]
        for render in (True, False):
            t0 = time.perf_counter()
            venv = SubprocEnvs(
                [EnvSpec(task, i) for i in range(n_envs)], suite, seed=0, render=render, num_workers=workers
            )
            venv.reset()
            start = time.perf_counter() - t0
            small = 0.1 * (suite.action_dim == 7)  # LIBERO's delta actions: small moves; the tabletop's targets: any

            def batched() -> int:
                a = rng.uniform(-1, 1, (n_envs, chunk, suite.action_dim)) * (small or 1.0)
                return int(venv.step_chunk(a).executed.sum())

            key = f"N={n_envs} W={workers} H={chunk}, " + ("two 64 px cameras" if render else "no cameras")
            rows.setdefault(key, {})[label] = _timed(batched, seconds)
            rows.setdefault(f"start-up + reset of {n_envs} envs (s)", {})[label] = start
            venv.close()
    names = list(suites)
    print(f"{'mode':44s}" + "".join(f"{n[:26]:>28s}" for n in names) + f"{'ratio':>8s}")
    for k, r in rows.items():
        print(f"{k:44s}" + "".join(f"{r[n]:28.1f}" for n in names) + f"{r[names[1]] / r[names[0]]:8.3f}")


def main() -> None:
    from mosar.envs.tabletop import EnvConfig, TabletopEnv  # selects the GL backend before mujoco loads
    from mosar.envs.vector import EnvSpec, SubprocEnvs

    import mujoco

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="SauceBottlesCrate")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chunk", type=int, default=15)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--suites", nargs="+", default=["v1", "v2"], help="suite versions measured side by side")
    p.add_argument("--compare", default="", help="an env suite measured beside the built-in one (its first version)")
    args = p.parse_args()
    if args.compare:
        compare(args.compare, args.envs, args.workers, args.chunk, args.seconds, args.suites[0])
        return
    rng = np.random.default_rng(0)

    results: dict[str, dict[str, float]] = {}
    for suite in args.suites:
        cfg = EnvConfig(suite=suite)
        env = TabletopEnv(args.task, cfg, seed=0)
        env.reset()
        m, d = env.model, env.data
        n_sub = env.config.substeps

        def raw() -> int:
            mujoco.mj_step(m, d, nstep=n_sub)
            env.render("external")
            env.render("wrist")
            return 1

        def env_step() -> int:
            if env.steps >= env.config.time_limit - 1 or env.succeeded:
                env.reset()
            env.step(rng.uniform(-1, 1, 5))
            return 1

        def env_chunk() -> int:
            if env.steps >= env.config.time_limit - args.chunk or env.succeeded:
                env.reset()
            _, _, _, _, info = env.step_chunk(rng.uniform(-1, 1, (args.chunk, 5)))
            return info["executed"]

        r = results.setdefault(suite, {})
        r["raw (1 env)"] = _timed(raw, args.seconds)
        r["env-step (1 env)"] = _timed(env_step, args.seconds)
        r[f"env-chunk H={args.chunk} (1 env)"] = _timed(env_chunk, args.seconds)
        env.close()

        specs = [EnvSpec(args.task, i) for i in range(args.envs)]
        venv = SubprocEnvs(specs, cfg, seed=0, num_workers=args.workers)
        for h in (1, args.chunk):
            venv.reset()
            state = {"left": cfg.time_limit}

            def batched() -> int:
                if state["left"] < h:
                    venv.reset()
                    state["left"] = cfg.time_limit
                out = venv.step_chunk(rng.uniform(-1, 1, (args.envs, h, 5)))
                state["left"] -= h
                return int(out.executed.sum())

            r[f"batched N={args.envs} W={args.workers} H={h}"] = _timed(batched, args.seconds)
        venv.close()
        print(
            f"suite {suite}: task {args.task}, two {cfg.image_size}x{cfg.image_size} cameras, physics {cfg.physics_hz} Hz "
            f"({n_sub} substeps per control step), grasp {cfg.grasp}"
        )

    suites = list(results)
    print(
        f"{'mode':34s}"
        + "".join(f"{'steps/s ' + s:>16s}" for s in suites)
        + (f"{suites[-1] + ' / ' + suites[0]:>10s}" if len(suites) > 1 else "")
    )
    for k in results[suites[0]]:
        row = f"{k:34s}" + "".join(f"{results[s][k]:16.0f}" for s in suites)
        if len(suites) > 1:
            row += f"{results[suites[-1]][k] / results[suites[0]][k]:10.2f}"
        print(row)
    agg = results[suites[-1]][f"batched N={args.envs} W={args.workers} H=1"]
    print(
        f"target >= 250 steps/s aggregate ({suites[-1]}), rendering every step: {'met' if agg >= 250 else 'NOT met'} ({agg:.0f})"
    )


if __name__ == "__main__":
    main()
