"""How well a base fits the expert where the expert went: underfitting or compounding error?

The base's deterministic chunk (teacher instruction, the checkpoint's Euler steps) against the expert's chunk
at frames the *expert* visited, on two splits: frames of its own training demonstrations, and frames of
fresh clean demonstrations on the evaluation's layouts (seed 7, never trained on); and at the states the
*policy* visits on those layouts, acting under the teacher instruction, each labelled with the chunk the
expert resumed there would run (DAgger's label, ``mosar.pretrain.dagger``). Per split and task: the
error of the executed part of the chunk's TCP target (x-y in cm: median and 90th percentile over frames; z;
and over x, y, z and yaw as a share of the expert actions' own spread: 1 - R^2), and how often the gripper command has the wrong sign. A base
that fits the expert's states but not its own suffers compounding error; one with a large error on the training frames underfits; one that fits the training frames only
does not generalise over layouts.

    python benchmarks/bc_fit.py --checkpoint runs/base_v7f/base --demos runs/base_v7f/demos.npz
    python benchmarks/bc_fit.py --checkpoint src/mosar/data/base     # training layouts re-collected (seed 1000)
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.envs.scenes import TASKS  # noqa: E402
from mosar.pretrain.dagger import collect_dagger_job  # noqa: E402
from mosar.diagnostics.bc_fit import fit  # noqa: E402
from mosar.eval.run import eval_settings  # noqa: E402
from mosar.policy.act import executed_steps  # noqa: E402
from mosar.policy.checkpoint import load_policy  # noqa: E402
from mosar.pretrain import PretrainConfig, collect_demos  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument(
        "--demos",
        default="",
        help="the base's training demonstrations (OUT/demos.npz of mosar pretrain); "
        "default: fresh clean expert episodes on the demonstrations' layouts (seed 1000, env indices 0..N-1)",
    )
    ap.add_argument("--frames", type=int, default=300, help="frames per task and split")
    ap.add_argument(
        "--heldout-episodes", type=int, default=4, help="clean expert episodes per task on each split's layouts"
    )
    ap.add_argument("--heldout-seed", type=int, default=7, help="their layout seed (7: the calibration's first)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.demos and not Path(a.demos).exists():
        raise SystemExit(f"no demonstrations at {a.demos!r} (expected OUT/demos.npz of mosar pretrain)")
    torch.set_num_threads(2)
    policy = load_policy(a.checkpoint).eval()
    num_steps, _ = eval_settings(a.checkpoint, policy)
    tasks = list(TASKS)
    with tempfile.TemporaryDirectory() as tmp:
        run = PretrainConfig().override(
            out=tmp,
            suite=policy.cfg.suite,
            image_size=policy.cfg.image_size,
            workers=2,
            chunk_horizon=policy.chunk_horizon,
            episodes_per_task=a.heldout_episodes,
            noise_fraction=0.0,
        )
        clean = lambda seed: collect_demos(
            run.override(demo_seed=seed), Path(tmp) / f"clean_{seed}.npz", progress=False
        )  # noqa: E731
        if a.demos:
            with np.load(a.demos) as z:
                train = {key: z[key] for key in ("external", "wrist", "state", "action", "lengths", "episode_task")}
            if train["external"].shape[1] != policy.cfg.image_size:
                raise SystemExit(
                    f"{a.demos} holds {train['external'].shape[1]}-px frames; {a.checkpoint} sees {policy.cfg.image_size} px"
                )
        else:
            train = clean(PretrainConfig().demos.demo_seed)
        held = clean(a.heldout_seed)
        # the policy acts; at each re-plan the expert, resumed there, labels its chunk
        own = collect_demos(
            run.override(dagger_policy=a.checkpoint, dagger_seed=a.heldout_seed),
            Path(tmp) / "own.npz",
            False,
            collect_dagger_job,
            a.heldout_episodes,
        )
        own["episode_dagger"] = np.ones(len(own["lengths"]), dtype=bool)  # each frame carries its own expert chunk
    splits = {
        "training " + ("frames" if a.demos else "layouts (seed 1000)"): fit(
            policy, train, tasks, a.frames, num_steps, a.seed
        ),
        f"held-out layouts (seed {a.heldout_seed})": fit(policy, held, tasks, a.frames, num_steps, a.seed),
        f"the policy's own states (seed {a.heldout_seed})": fit(policy, own, tasks, a.frames, num_steps, a.seed),
    }
    print(
        f"{a.checkpoint}: the executed {executed_steps(policy)} steps of its teacher-prompt chunk against the expert's"
    )
    print(
        "| task | split | frames | target error x-y, median / 90th pct (cm) | z median (cm) | 1 - R^2 (x, y, z, yaw) | gripper sign wrong |"
    )
    print("|---|---|---|---|---|---|---|")
    for split, res in splits.items():
        for task, r in res.items():
            print(
                f"| {task} | {split} | {r['frames']} | {100 * r['xy_median']:.1f} / {100 * r['xy_p90']:.1f} | "
                f"{100 * r['z_median']:.1f} | {r['unexplained']:.3f} | {100 * r['gripper_wrong']:.1f} % |"
            )


if __name__ == "__main__":
    main()
