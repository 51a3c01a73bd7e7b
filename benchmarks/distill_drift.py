"""Does Eq. 2's distillation, on its own, move the students' chunks further than the teacher's chunk is?
An offline check with no rollouts beside the base's and no RL: the study's MOSAR without RL moves its
held targets about +1 cm in x, ten times as far as the frozen teacher's chunk sits from the students'.

At the base's re-planning states (``mosar.diagnostics.chunk_drift.probe_states``: the base acting under
its training prompts on the evaluation layouts), a copy of the base is distilled as the trainer does it — Eq. 2 (or the
velocity loss) on the episode's training prompt, the frozen base's deterministic chunk under a teacher
prompt as a_T (fresh x_1, regenerated every ``--steps-per-iteration`` steps as after every RL step), t ~
Beta(1.5, 1), one AdamW state with Table A1's settings at MOSAR's eta_D, clipped at norm 1, the
post-training groups (LoRA, prefix, expert) — and its deterministic chunks at the same states and x_1
are compared with the base's (signed mean of the executed steps' targets, cm / degrees), every
``--report-every`` steps. Conditions (``--conditions``):

- ``teacher``: a_T under the task's specific (Table A4) instruction — MOSAR's frozen-teacher distillation;
- ``self``: a_T from the frozen base under the student's own prompt — the target is the student's own
  starting chunk: any move is Eq. 2 fitting the field to Euler samples, not a pull towards a teacher;
- ``teacher-velocity``: the velocity loss (``mosar.flow.distill.velocity_distillation_loss``);
- ``teacher-no-decay``: ``teacher`` with AdamW's weight decay 0;
- ``teacher-expert`` / ``teacher-language``: ``teacher`` training the expert only / the LoRA and prefix only.

    python benchmarks/distill_drift.py --episodes 4 --steps 224
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.diagnostics.chunk_drift import CHANNELS, chunks  # noqa: E402
from mosar.diagnostics.distill_drift import CONDITIONS, distill, probe, signed_change, signed_drift  # noqa: E402
from mosar.envs.scenes import TASKS  # noqa: E402
from mosar.eval.run import eval_settings  # noqa: E402
from mosar.policy.checkpoint import load_policy, packaged_base  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default=str(packaged_base()))
    ap.add_argument(
        "--conditions", nargs="+", default=["teacher", "self", "teacher-velocity"], choices=list(CONDITIONS)
    )
    ap.add_argument(
        "--tasks",
        nargs="+",
        default=["SauceBottlesCrate", "MustardInRightBin", "LargerObjectRaisinBoxInBin", "BowlStackingLeftOnRight"],
    )
    ap.add_argument("--episodes", type=int, default=4, help="base episodes per task (layouts 0..N-1 of --seed)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument(
        "--steps", type=int, default=224, help="AdamW steps (MOSAR without RL: about 7 distilling iterations x 32)"
    )
    ap.add_argument(
        "--steps-per-iteration", type=int, default=32, help="teacher targets regenerated this often (E x minibatches)"
    )
    ap.add_argument("--report-every", type=int, default=56)
    ap.add_argument("--lr", type=float, default=1.1e-6, help="eta_D (MOSAR's at the cpu preset's first iterations)")
    args = ap.parse_args()
    for t in args.tasks:
        if t not in TASKS:
            raise SystemExit(f"unknown task {t!r}")
    if args.steps < 1 or args.report_every < 1 or args.steps_per_iteration < 1 or not args.lr > 0:
        raise SystemExit("--steps, --report-every and --steps-per-iteration must be >= 1 and --lr > 0")
    torch.set_num_threads(1)
    base = load_policy(args.base).eval()
    base.requires_grad_(False)
    num_steps, env_cfg = eval_settings(args.base, base)
    states, ref, hold, vision, state, specific = probe(
        base, args.tasks, args.episodes, args.seed, num_steps, env_cfg, log=lambda m: print(m, flush=True)
    )
    obs, prompts, noise = states
    print(
        f"\n{len(hold)} states ({int(hold.sum())} held); signed mean change of the executed steps' targets against the base, "
        f"under the episode's training prompt; lr {args.lr:g}, {args.steps_per_iteration} steps per iteration"
    )
    print(f"{'condition':<22} {'step':>5} {'loss':>7} {'state':<9} " + " ".join(f"{c:>6}" for c in CHANNELS))

    def row(name: str, step: int, loss: float, d: dict) -> None:
        for k, v in d.items():
            print(f"{name:<22} {step:>5} {loss:>7.4f} {k:<9} " + " ".join(f"{x:+6.3f}" for x in v), flush=True)

    teacher_chunks = chunks(base, (obs, specific, noise), num_steps)
    row("(base, teacher prompt)", 0, float("nan"), signed_change(teacher_chunks, ref, hold))
    for name in args.conditions:
        tp, loss, wd, groups = CONDITIONS[name]
        student = copy.deepcopy(base)
        t0 = time.perf_counter()

        def report(step: int, value: float, student=student, name=name) -> None:
            student.eval()
            row(name, step, value, signed_drift(student, states, ref, hold, num_steps))

        distill(
            base,
            student,
            vision,
            state,
            prompts,
            specific if tp == "specific" else prompts,
            loss,
            wd,
            groups,
            args.steps,
            args.steps_per_iteration,
            args.lr,
            num_steps,
            args.seed,
            report,
            args.report_every,
        )
        print(f"  ({name}: {time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
