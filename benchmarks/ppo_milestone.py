"""The RL step's milestone: does PPO alone improve the policy on what it is trained on, beyond a control?

PPO on one training task, its rollouts under the task's 10 training prompts (``--prompts train``, one per
iteration as App. A.5) or its teacher prompt (``--prompts teacher``), once with the true advantages and
once with each control (random / negated advantages, which must not help; with ``--method grpo``,
``shuffle``: each group's advantages permuted among its episodes), every run from the same base
and layouts, at every seed of ``--seeds``; then the base and every run evaluated on the same episodes of
those prompts (deterministic sampler) and paired per episode, pooled over the seeds. The milestone: the
true-advantage run >= 15 points above the base within <= 30 iterations and >= 10 above the random
control (pooled, t >= 3). The RL batch options (``--rollouts-per-state``, ``--drop-uniform-groups``,
``--value-warmup``) are TrainConfig's. ``--hybrid-eval`` evaluates the base and every run a second time
with the rollouts' ODE-SDE sampler (``OUT/eval_hybrid``): the stochastic policy PPO optimises, beside
the deterministic chunk the paper evaluates. Every stage resumes; ``--report-only`` re-prints the table from the
evaluations (which carry their training logs) alone, e.g. from the committed ``results/ppo_milestone/``; a run
whose evaluation is there whole (copied under ``--out``, say) is kept, not retrained.

    python benchmarks/ppo_milestone.py --task MustardInRightBin --envs 256 --rollouts-per-state 8 --drop-uniform-groups
    python benchmarks/ppo_milestone.py --method grpo --envs 128 --rollouts-per-state 8 --drop-uniform-groups --controls shuffle
    python benchmarks/ppo_milestone.py --prompts teacher --envs 32 --seeds 0      # the earlier, smaller form
    python benchmarks/ppo_milestone.py --out results/ppo_milestone/v7 --report-only
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.io import write_json_atomic  # noqa: E402
from mosar.policy.checkpoint import packaged_base  # noqa: E402
from mosar.eval.run import evaluate  # noqa: E402
from mosar.eval.stats import PairedComparison, compare  # noqa: E402
from mosar.eval.summary import read_episodes  # noqa: E402
from mosar.method.config import CPU_TRAIN  # noqa: E402
from mosar.diagnostics.options import add_choice_arg, add_exploration_args, exploration_fields  # noqa: E402
from mosar.method.trainer import train_to_end  # noqa: E402
from mosar.diagnostics.milestone import (  # noqa: E402
    base_on_iteration_prompts,
    evaluated_run,
    milestone_summary,
    milestone_verdict,
    pooled,
    prompt_trend,
    protocol_rates,
    rollout_success,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="MustardInRightBin")
    ap.add_argument(
        "--prompts",
        default="train",
        choices=["train", "teacher", "mixed"],
        help="PPO's prompts (mixed: every training prompt in every wave, one per group) and the evaluation's (mixed: the training prompts)",
    )
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--envs", type=int, default=256, help="episodes per iteration")
    ap.add_argument(
        "--method",
        default="ppo",
        choices=["ppo", "grpo"],
        help="grpo: group-standardised episode success as the advantage, groups of --rollouts-per-state (no value head)",
    )
    ap.add_argument("--rollouts-per-state", type=int, default=1)
    ap.add_argument("--drop-uniform-groups", action="store_true")
    ap.add_argument("--value-warmup", type=int, default=0)
    ap.add_argument(
        "--drift-cap",
        type=float,
        default=CPU_TRAIN.step.drift_cap,
        help="an update moving the probe's Euler chunk by more than this is scaled back (0: none)",
    )
    ap.add_argument(
        "--probe-per-cell",
        type=int,
        default=CPU_TRAIN.diagnostics.probe_per_cell,
        help="observations of the drift probe (the drift controller's and the cap's measure)",
    )
    ap.add_argument(
        "--value-crossfit",
        action="store_true",
        help="ppo: GAE's values from the value head fitted on the other half of the batch's groups (needs --value-fit-steps)",
    )
    ap.add_argument(
        "--value-fit-steps",
        type=int,
        default=CPU_TRAIN.critic.value_fit_steps,
        help="ppo: Adam steps fitting the value head to each batch's Monte-Carlo returns after its update (0: none)",
    )
    ap.add_argument(
        "--grasp-bonus",
        type=float,
        default=0.0,
        help="RL score of a failure that held a picked object (0: success only)",
    )
    add_exploration_args(ap)
    ap.add_argument(
        "--rollout-waves",
        type=int,
        default=1,
        help="rollout waves per update: --envs x waves episodes per actor update",
    )
    add_choice_arg(ap, "logp_steps", "the ratio's log-prob over all H chunk steps or the executed ones")
    add_choice_arg(
        ap,
        "rl_objective",
        "the ratio's likelihood: the stochastic denoising step's density (chain) or FPO's flow-matching loss of the executed chunk (flow)",
    )
    ap.add_argument("--flow-draws", type=int, default=CPU_TRAIN.rl.flow_draws, help="flow: (t, eps) draws per sample")
    add_choice_arg(
        ap,
        "flow_loss",
        "flow: the loss over the chunk's entries (sum: FPO's squared norm, the clip bounds the ratio; mean: Eq. 2's scale)",
    )
    add_choice_arg(
        ap,
        "actor_weighting",
        "episode: GRPO's per-episode mean (every episode the same total weight) instead of the mean over samples",
    )
    add_choice_arg(ap, "actor_advantages", "positive: max(A, 0), the failures' chunks not pushed away")
    add_choice_arg(
        ap,
        "rollout_sampler",
        "the rollouts' sampler (euler: the evaluation's deterministic chunk, x_1 the only randomness; needs flow)",
    )
    ap.add_argument("--epochs", type=int, default=CPU_TRAIN.rl.epochs)
    ap.add_argument("--num-minibatches", type=int, default=CPU_TRAIN.rl.num_minibatches)
    ap.add_argument(
        "--baseline-controller",
        action="store_true",
        help="the step size s x --lr, s set by the drift controller (a trust region; no cosine under it)",
    )
    ap.add_argument(
        "--drift-target",
        type=float,
        default=CPU_TRAIN.step.drift_target,
        help="the controller's target drift per iteration",
    )
    ap.add_argument("--scale-max", type=float, default=CPU_TRAIN.step.scale_max, help="the controller's largest s")
    ap.add_argument("--lr", type=float, default=4e-6, help="PPO's AdamW rate (cosine over the run)")
    ap.add_argument(
        "--controls",
        nargs="*",
        default=["random"],
        help="advantage controls run beside the true one (random | negate | constant; grpo also shuffle)",
    )
    ap.add_argument("--anchor", type=float, default=0.0, help="rl_anchor beta (KL to the frozen base; 0: none)")
    ap.add_argument(
        "--expert-only", action="store_true", help="the RL step trains the action expert only (rl_freeze language_lora)"
    )
    ap.add_argument(
        "--reps", type=int, default=3, help="evaluation episodes per prompt and layout seed (--prompts train)"
    )
    ap.add_argument("--trials", type=int, default=100, help="teacher-prompt evaluation episodes (--prompts teacher)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--checkpoint", default=None, help="base (default: the packaged one)")
    ap.add_argument("--out", default="runs/ppo_milestone")
    ap.add_argument(
        "--hybrid-eval",
        action="store_true",
        help="also evaluate the base and every run with the rollouts' ODE-SDE sampler (OUT/eval_hybrid): the policy PPO optimises",
    )
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--report-only", action="store_true", help="print the table from OUT's episode files and training logs alone"
    )
    a = ap.parse_args()
    base = a.checkpoint or str(packaged_base())
    extra = {"rl_freeze": ("language_lora",)} if a.expert_only else {}
    if a.anchor:
        extra |= {"rl_anchor": a.anchor, "anchor_scope": "expert" if a.expert_only else "all"}
    root = Path(a.out)
    controls = ["none", *a.controls]
    groups = (
        dict(rollouts_per_state=a.rollouts_per_state)
        if a.method == "ppo"
        else dict(rollouts_per_state=1, grpo_group_size=a.rollouts_per_state)
    )  # GRPO's groups: k rollouts of one initial state
    cfgs = {
        (s, c): CPU_TRAIN.override(
            method=a.method,
            tasks=(a.task,),
            envs_per_task=a.envs,
            rl_prompts=a.prompts,
            iterations=a.iterations,
            baseline_lr=a.lr,
            advantage_control=c,
            seed=s,
            checkpoint=base,
            out=str(root / f"s{s}" / c),
            tensorboard=False,
            drop_uniform_groups=a.drop_uniform_groups,
            value_warmup=a.value_warmup,
            value_fit_steps=a.value_fit_steps,
            value_crossfit=a.value_crossfit,
            drift_cap=a.drift_cap,
            probe_per_cell=a.probe_per_cell,
            rollout_waves=a.rollout_waves,
            logp_steps=a.logp_steps,
            rl_objective=a.rl_objective,
            flow_draws=a.flow_draws,
            rollout_sampler=a.rollout_sampler,
            flow_loss=a.flow_loss,
            actor_advantages=a.actor_advantages,
            actor_weighting=a.actor_weighting,
            epochs=a.epochs,
            num_minibatches=a.num_minibatches,
            baseline_controller=a.baseline_controller,
            drift_target=a.drift_target,
            scale_max=a.scale_max,
            grasp_bonus=a.grasp_bonus,
            **exploration_fields(a),
            **groups,
            **extra,
        )
        for s in a.seeds
        for c in controls
    }  # every config validated before any training
    protocol = "teacher" if a.prompts == "teacher" else "trained"
    kw = dict(reps=a.reps, trials=a.trials, tasks=(a.task,), progress=not a.no_progress)
    samplers = {
        "eval": dict(sampler="euler"),
        "eval_hybrid": dict(
            sampler="hybrid", stochastic_window=CPU_TRAIN.rollout.stochastic_window, noise_level=a.noise_level
        ),
    }
    samplers = {k: v for k, v in samplers.items() if k == "eval" or a.hybrid_eval}
    if a.report_only and not (root / "eval" / "base" / "episodes.csv").exists():
        raise SystemExit(f"--report-only: {root} holds no evaluation (no {root / 'eval' / 'base' / 'episodes.csv'})")
    if not a.report_only:
        for name, smp in samplers.items():
            evaluate(
                base, [protocol], str(root / name / "base"), num_steps=CPU_TRAIN.rollout.num_denoise_steps, **kw, **smp
            )
        for (s, c), cfg in cfgs.items():
            if all(evaluated_run(root / name / f"s{s}" / c, a.iterations) for name in samplers):
                print(f"s{s}/{c}: trained and evaluated before ({root / 'eval' / f's{s}' / c}): kept")
                continue  # e.g. a committed run copied under --out, whose checkpoints are not kept
            train_to_end(cfg, not a.no_progress)
            for name, smp in samplers.items():
                evaluate(cfg.out, [protocol], str(root / name / f"s{s}" / c), **kw, **smp)
                shutil.copyfile(
                    Path(cfg.out) / "metrics.jsonl", root / name / f"s{s}" / c / "train_metrics.jsonl"
                )  # the log travels with it
    print(
        f"\n{a.method.upper()} on {a.task}, {a.prompts} prompts, {a.iterations} iterations x {a.envs} envs (k={a.rollouts_per_state}"
        f"{', uniform groups dropped' if a.drop_uniform_groups else ''}, value warm-up {a.value_warmup}"
        f"{f', critic fit {a.value_fit_steps} steps' if a.value_fit_steps else ''}"
        f"{' (cross-fitted in the batch)' if a.value_crossfit else ''}"
        f"{f', drift cap {a.drift_cap:g}' if a.drift_cap else ''}"
        f"{f', probe of {a.probe_per_cell}' if a.probe_per_cell != CPU_TRAIN.diagnostics.probe_per_cell else ''}, "
        f"grasp bonus {a.grasp_bonus:g}, noisy chunks {a.noisy_chunks or 'all'}{', x_1 shared in a group' if a.shared_noise else ''}, nu {a.noise_level:g}), "
        f"ratio {a.rl_objective}{f' ({a.flow_draws} draws, {a.flow_loss})' if a.rl_objective == 'flow' else ''} over {a.logp_steps} steps, "
        f"{a.actor_advantages} advantages, {a.actor_weighting} weighting, "
        f"{a.rollout_sampler} rollouts, lr {a.lr:g}, "
        f"anchor {a.anchor:g}, {'expert only' if a.expert_only else 'LoRA + expert'}, seeds {a.seeds}"
    )
    curves = {
        c: {
            seed: rollout_success(root / "eval" / f"s{seed}" / c)
            for seed in a.seeds
            if evaluated_run(root / "eval" / f"s{seed}" / c, 1)
        }
        for c in controls
    }  # read once: tables and plot (a control trained at some seeds only, e.g. added later: those)
    for name in [
        n for n in ("eval", "eval_hybrid") if (root / n / "base").exists()
    ]:  # what was evaluated, now or before
        print(
            f"\nevaluation sampler: {'deterministic (Euler, the paper protocols)' if name == 'eval' else 'hybrid ODE-SDE (the rollouts)'}"
        )
        evaluated = {
            c: [s for s in a.seeds if s in curves[c] and (root / name / f"s{s}" / c / "episodes.csv").exists()]
            for c in controls
        }
        seeds = evaluated["none"]
        for c in controls:  # e.g. --hybrid-eval given for some seeds' runs only: each table says what it pools
            if evaluated[c] != a.seeds:
                print(
                    f"({'true' if c == 'none' else c}: seeds {sorted(set(a.seeds) - set(evaluated[c]))} lack this evaluation)"
                )
        per_control = {c: [s for s in evaluated[c] if s in seeds] for c in controls}
        if not seeds or not all(per_control.values()):
            continue
        pooled_curves = {c: [curves[c][s] for s in per_control[c]] for c in controls}
        vs_base, vs_controls = table(root / name, protocol, controls, a.controls, per_control, pooled_curves)
        if name == "eval":  # the milestone is judged on the deterministic chunk the paper evaluates
            ran = max(
                len(c) for c in pooled_curves["none"]
            )  # iterations the true runs' logs hold, whatever the flag says now
            fewest = min(len(set(v)) for v in per_control.values())  # the seeds pooled by every comparison
            met, lines = milestone_verdict(vs_base, vs_controls, fewest, ran)
            print(f"milestone {'MET' if met else 'not met'}:", *lines, sep="\n")
            settings = {
                k: v for k, v in vars(a).items() if k not in ("out", "report_only", "no_progress", "checkpoint")
            }
            summary = milestone_summary(vs_base, vs_controls, seeds, ran, met, settings, per_control)
            write_json_atomic(root / "summary.json", summary)
            print(f"summary: {root / 'summary.json'}")
    base_rows = read_episodes(root / "eval" / "base" / "episodes.csv") if (root / "eval" / "base").exists() else []
    reference = [
        base_on_iteration_prompts(root / "eval" / f"s{seed}" / "none", base_rows)
        for seed in a.seeds
        if base_rows and (root / "eval" / f"s{seed}" / "none" / "train_metrics.jsonl").exists()
    ]
    plot_rollouts(
        {c: list(per.values()) for c, per in curves.items()},
        root / "rollout_success.png",
        f"{a.task}, {a.prompts} prompts, {a.envs * a.rollout_waves} episodes per update ({a.rollout_waves} wave(s))",
        a.rollout_sampler,
        reference,
    )


def table(
    ev: Path,
    protocol: str,
    controls: list[str],
    ctl_names: list[str],
    seeds: dict[str, list[int]],
    curves: dict[str, list[list[float]]],
) -> tuple[PairedComparison, dict[str, PairedComparison]]:
    """Each run's evaluation against the base's (paired per episode, pooled over its ``seeds``) and the true run's
    against each control (pooled over the control's seeds, the true run's at those same seeds); returns the true
    run's comparisons (with the base, with each control)."""
    b = protocol_rates(ev / "base", protocol)
    rates = {(s, c): protocol_rates(ev / f"s{s}" / c, protocol) for c in controls for s in seeds[c]}
    runs = {c: pooled([rates[s, c] for s in seeds[c]]) for c in controls}
    vs_base = {c: compare(b, runs[c]) for c in controls}
    vs_controls = {
        ctl: compare(runs[ctl], pooled([rates[s, "none"] for s in seeds[ctl]])) for ctl in ctl_names
    }  # the true run against each control, at the control's seeds
    print(
        f"{'advantages':<10} {'rollout it 0-4':>15} {'last 5':>8} | {'eval %':>7} {'vs base':>8} {'t':>6}"
        + "".join(f" | vs {c:<6} {'t':>6}" for c in ctl_names)
    )
    print(f"{'base':<10} {'':>15} {'':>8} | {100 * np.mean(list(b.values())):>7.1f}")
    for c in controls:
        per = curves[c]
        first, last = np.mean([p[:5] for p in per]), np.mean([p[-5:] for p in per])
        d = vs_base[c]
        line = (
            f"{'true' if c == 'none' else c:<10} {first:>15.2f} {last:>8.2f} | {100 * np.mean(list(runs[c].values())):>7.1f} "
            f"{100 * d.mean_difference:>+8.1f} {d.t_statistic:>6.2f}"
        )
        if c == "none":
            line += "".join(
                f" | {100 * dc.mean_difference:>+9.1f} {dc.t_statistic:>6.2f}" for dc in vs_controls.values()
            )
        print(line)
    pools = sorted({tuple(v) for v in seeds.values()})
    print(
        f"({len(b)} {protocol} episodes, paired per episode with the base; runs pooled over seeds "
        + (f"{seeds['none']})" if len(pools) == 1 else ", ".join(f"{c}: {v}" for c, v in seeds.items()) + ")")
    )
    for c in controls:  # the rollouts' change within each prompt, last draw - first, over the seeds' runs
        deltas = [x for s in seeds[c] for x in prompt_trend(ev / f"s{s}" / c)]
        if len(deltas) >= 2:
            print(
                f"rollout success within a prompt, last draw - first ({'true' if c == 'none' else c}): "
                f"{np.mean(deltas):+.3f} +- {np.std(deltas, ddof=1) / np.sqrt(len(deltas)):.3f} over {len(deltas)} prompt-runs"
            )
    return vs_base["none"], vs_controls


def plot_rollouts(
    curves: dict[str, list[list[float]]],
    path: Path,
    title: str,
    sampler: str = "hybrid",
    reference: list[list[float]] | None = None,
) -> None:
    """Rollout success per iteration of each advantage control (one line per seed): the runs side by side; with
    ``reference`` (per seed), the base's evaluation on each iteration's prompts, dashed."""
    matplotlib.use("Agg")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, ys in enumerate(reference or []):
        label = "base's evaluation on the iteration's prompts" if i == 0 else None
        ax.plot(range(len(ys)), ys, "--", color="0.6", alpha=1.0 if i == 0 else 0.5, label=label)
    for (c, per_seed), color in zip(curves.items(), ("k", "tab:orange", "tab:red")):
        for i, ys in enumerate(per_seed):
            ax.plot(
                range(len(ys)),
                ys,
                "-o",
                ms=3,
                color=color,
                alpha=1.0 if i == 0 else 0.5,
                label=("true" if c == "none" else c) if i == 0 else None,
            )
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"rollout success ({'Euler' if sampler == 'euler' else 'hybrid'} sampler)")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"plot: {path}")


if __name__ == "__main__":
    main()
