"""The ``mosar`` command line (tyro). ``mosar --help`` lists the subcommands that exist."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mosar.method.config import PRESETS, RUN_LABELS, TrainConfig, train_preset
from mosar.pretrain import PretrainConfig
from mosar.policy.bases import PACKAGED_BASES
from mosar.suites import SUITE


def constants(preset: Literal["paper-robolab", "paper-realm"] = "paper-robolab", json_out: bool = False) -> int:
    """Print the paper's constants (Table A1, or the REALM deltas of App. A.6)."""
    from mosar.constants import get_preset  # startup

    c = get_preset(preset)
    data = asdict(c) | {
        "rollout_batch": c.rollout_batch,
        "optimizer_steps_per_iteration": c.optimizer_steps_per_iteration,
    }
    if json_out:
        print(json.dumps(data, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{preset} constants")
    table.add_column("field")
    table.add_column("value")
    for key, value in data.items():
        table.add_row(key, str(value))
    Console().print(table)
    return 0


def tau_lo(episodes: int = 16, success_rate: float = 0.5, alpha_ema: float = 0.5) -> int:
    """Derive the gate threshold tau_lo from the rollout budget (App. A.2)."""
    from mosar.method.gate import gap_standard_error, tau_lo_from_budget  # startup

    se = gap_standard_error(episodes, success_rate, alpha_ema)
    raw = gap_standard_error(episodes, success_rate, None)
    tau = tau_lo_from_budget(episodes, success_rate, alpha_ema)
    print(f"episodes per condition: {episodes}, p = {success_rate}, alpha_ema = {alpha_ema}")
    print(f"SE of one gap measurement: {raw:.4f}; SE of the smoothed gap: {se:.4f}")
    print(f"tau_lo = {tau:.2f} (0.05 grid), tau_hi = 3 tau_lo = {3 * tau:.2f}")
    return 0


def _selfcheck(samples: int = 100_000, steps: int = 100, seed: int = 0) -> int:
    """Verify the paper's maths numerically: SDE vs ODE marginals, hybrid sampler, tau_lo."""
    from mosar.selfcheck import selfcheck  # startup

    return selfcheck(samples, steps, seed)


def expert(
    episodes: int = 20,
    tasks: tuple[str, ...] = (),
    seed: int = 0,
    workers: int = 0,
    distractors: bool = True,
    out: str | None = None,
    suite: str = SUITE,
) -> int:
    """Run the scripted expert on the tabletop suite (real MuJoCo) and print its success per task (--suite v1|v2|v3)."""
    from rich.console import Console
    from rich.table import Table

    from mosar.envs.scenes import TASKS, get_task  # startup
    from mosar.envs.tabletop import EnvConfig  # startup
    from mosar.envs.tools import cells_to_dict, evaluate_expert  # startup
    from mosar.io import check_writable_dir, write_json_atomic  # startup

    if out:
        check_writable_dir(Path(out).parent, "--out's directory")  # before the episodes, not after them
    names = list(tasks) or list(TASKS)
    for t in names:
        get_task(t)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    import time

    t0 = time.perf_counter()
    config = EnvConfig(suite=suite)  # an unknown suite fails here
    cells = evaluate_expert(
        names, episodes, seed=seed, workers=workers or None, distractor_variants=distractors, config=config
    )
    table = Table(
        title=f"scripted expert, suite {suite}, {episodes} episodes per cell, seed {seed} ({time.perf_counter() - t0:.0f} s)"
    )
    for col in ("task", "split", "distractors", "success", "mean steps"):
        table.add_column(col)
    for c in cells:
        table.add_row(
            c.task,
            TASKS[c.task].split,
            "yes" if c.distractors else "no",
            f"{c.successes}/{c.episodes} ({100 * c.rate:.0f}%)",
            f"{c.mean_steps:.0f}",
        )
    Console().print(table)
    if out:
        write_json_atomic(out, cells_to_dict(cells))
        print(f"wrote {out}")
    return 0


def record(
    task: str,
    out: str = "rollout.gif",
    seed: int = 0,
    env_index: int = 0,
    distractors: bool = False,
    size: int = 160,
    instruction: str | None = None,
    checkpoint: str | None = None,
    env_suite: str = "tabletop",
) -> int:
    """Record an episode of the scripted expert, or of a policy with --checkpoint (external | wrist camera), to a GIF or MP4.
    --env-suite mosar.envs.libero:libero_object (...): LIBERO's scripted expert at stored layout --env-index."""
    from mosar.io import check_writable_dir  # startup

    if Path(out).suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"recording needs a .gif or .mp4 path, got {out!r}")
    if env_suite != "tabletop":
        from mosar.envs.libero import LiberoSuite, record_expert  # startup
        from mosar.envs.suite import get_suite  # startup

        suite = get_suite(env_suite)
        if not isinstance(suite, LiberoSuite) or checkpoint or distractors or instruction:
            raise ValueError(
                f"--env-suite {env_suite!r}: recording takes the tabletop suite or LIBERO's scripted expert "
                "(no --checkpoint, --distractors or --instruction there)"
            )
        check_writable_dir(Path(out).parent, "--out's directory")
        success, steps, path = record_expert(suite, task, out, env_index, size)
    else:
        from mosar.envs.scenes import get_task  # startup
        from mosar.envs.tools import record_episode  # startup

        get_task(task)
        check_writable_dir(Path(out).parent, "--out's directory")  # before the episode, not after it
        success, steps, path = record_episode(
            task, out, seed, env_index, distractors, size, instruction, checkpoint=checkpoint
        )
    print(f"{task}: {'success' if success else 'failure'} after {steps} control steps -> {path}")
    return 0


def _pretrain(cfg: Annotated[PretrainConfig, tyro.conf.arg(name="")]) -> int:
    """Collect expert demonstrations and pretrain the built-in VLA (flow-matching BC) -> out/base."""
    from mosar.pretrain import pretrain  # startup

    pretrain(cfg)
    return 0


def calibrate(
    checkpoint: str = "base",
    trials: int = 40,
    workers: int = 0,
    out: str | None = None,
    open_loop_steps: int | None = None,
    suite: str = "",
    env_suite: str = "tabletop",
) -> int:
    """Check a base checkpoint against the paper's premise (teacher strong, paraphrases weaker and uneven).
    --open-loop-steps: steps of each chunk executed before re-planning (default: the checkpoint's own);
    --suite: the suite version to run on (default: the checkpoint's own; v2 and v3 render alike);
    --env-suite tabletop|package.module:factory: the benchmark (docs/envs.md)."""
    from mosar.eval.calibrate import calibrate as run  # startup

    run(checkpoint, trials, workers or None, out, open_loop_steps, suite, env_suite)
    return 0


Protocol = Literal["trained", "unseen", "ood", "goal-swap", "distractors", "teacher", "prompts"]


@dataclass(frozen=True)
class EvalEpisodes:
    """Which episodes: the protocols, their prompts and tasks, how many of each."""

    protocols: tuple[Protocol, ...] = ("unseen",)
    """the paper's protocols (docs/evaluation.md); prompts: your own file (--prompts)"""
    prompts: str | None = None
    """a prompt file ({task: [{text, type}]}, YAML or JSON); adds the prompts protocol"""
    tasks: tuple[str, ...] = ()
    """training tasks to evaluate (default: all of the suite's)"""
    trials: int | None = None
    """episodes per task of the ood / goal-swap / distractors / teacher protocols (default: each protocol's)"""
    reps: int | None = None
    """repetitions of each prompt of the trained / unseen / prompts protocols (default: each protocol's)"""
    time_limit: int | None = None
    """control steps per episode (default: the suite's)"""


@dataclass(frozen=True)
class EvalActing:
    """How the policy acts: its sampler, denoising steps, open-loop horizon and device."""

    sampler: Literal["euler", "hybrid"] = "euler"
    """euler: the deterministic sampler (the paper's evaluation) | hybrid: the rollouts' ODE-SDE one (J 3, nu 0.5)"""
    num_steps: int | None = None
    """Euler steps (default: the checkpoint's training N, else 10)"""
    open_loop_steps: int | None = None
    """steps of each chunk executed before re-planning (default: the policy's own)"""
    device: str = "cpu"
    """auto | cpu | cuda[:i] (bf16 autocast on CUDA)"""


@dataclass(frozen=True)
class EvalCommand:
    """``mosar eval``: what to evaluate, on which benchmark, where the results go; which episodes; how the policy
    acts."""

    checkpoint: str = "base"
    """a run (its latest iteration), a policy directory or a packaged base's name (`mosar bases`; base: the packaged
    base)"""
    server: str = ""
    """ws://HOST:PORT: evaluate the policy behind an openpi-protocol server instead of a checkpoint"""
    out: str = "runs/eval"
    """evaluation directory (episodes.csv, summary.json, report.md); an interrupted evaluation resumes there"""
    env_suite: str = "tabletop"
    """the benchmark: tabletop | package.module:factory (docs/envs.md)"""
    workers: int = 0
    """env worker processes (0: one per core)"""
    episodes: Annotated[EvalEpisodes, tyro.conf.OmitArgPrefixes] = EvalEpisodes()
    acting: Annotated[EvalActing, tyro.conf.OmitArgPrefixes] = EvalActing()


def eval_cmd(config: Annotated[EvalCommand, tyro.conf.arg(name="")] = EvalCommand()) -> int:
    """Evaluate a checkpoint, or a policy behind a server, on the paper's protocols (trained, unseen, ood, goal-swap,
    distractors, teacher, prompts); paired statistics come from `mosar report`."""
    from mosar.eval.run import evaluate  # startup

    c, e, act = config, config.episodes, config.acting
    checkpoint, server, protocols, tasks, prompts = c.checkpoint, c.server, e.protocols, e.tasks, e.prompts
    if not checkpoint and not server:
        raise ValueError("pass --checkpoint RUN_OR_DIR_OR_BASE or --server ws://HOST:PORT")
    if server:
        checkpoint = ""  # the served policy is evaluated, not the default base

    if tasks and "ood" in protocols:
        raise ValueError(
            "--tasks names training tasks; the ood protocol runs the held-out tasks: evaluate it without --tasks"
        )
    if prompts and "prompts" not in protocols:
        protocols = (*protocols, "prompts")
    evaluate(
        checkpoint,
        protocols,
        c.out,
        e.trials,
        e.reps,
        prompts,
        c.workers or None,
        tasks or None,
        num_steps=act.num_steps,
        time_limit=e.time_limit,
        server=server or None,
        device=act.device,
        open_loop_steps=act.open_loop_steps,
        sampler=act.sampler,
        env_suite=c.env_suite,
    )
    return 0


def serve_cmd(
    checkpoint: str = "base",
    host: str = "127.0.0.1",
    port: int = 8000,
    num_steps: int | None = None,
    max_message_mb: float = 4.0,
    seed: int = 0,
    device: str = "cpu",
    max_connections: int = 64,
    idle_timeout: float = 300.0,
    text_cache: int = 1024,
) -> int:
    """Serve a policy over openpi's websocket protocol (openpi_client.WebsocketClientPolicy drives it; GET /healthz).
    --checkpoint: a run, a policy directory or a packaged base's name (default: base, the packaged base);
    --num-steps: Euler steps (default: the checkpoint's training N, else 10); --device auto|cpu|cuda[:i];
    --max-connections: clients served at once (more are refused with close code 1013); --idle-timeout: seconds
    a client may stay silent before it is disconnected; --text-cache: prompts whose features are kept (LRU)."""
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {port}")
    if not 0.001 <= max_message_mb <= 4096:  # inf and nan fail here too
        raise ValueError(f"--max-message-mb must be in [0.001, 4096], got {max_message_mb}")
    from mosar.eval.run import eval_settings  # startup
    from mosar.policy.checkpoint import load_policy  # startup
    from mosar.policy.device import resolve_device  # startup
    from mosar.serve import PolicyServer  # startup

    policy = load_policy(checkpoint).to(resolve_device(device))
    n, _ = eval_settings(checkpoint, policy, num_steps)
    try:
        server = PolicyServer(
            policy,
            checkpoint,
            host,
            port,
            n,
            int(max_message_mb * (1 << 20)),
            seed,
            max_connections=max_connections,
            idle_timeout=idle_timeout,
            text_cache=text_cache,
        )
    except OSError as e:
        raise ValueError(f"cannot listen on {host}:{port} ({e})") from None
    print(
        f"serving {checkpoint} at {server.uri} (H={policy.chunk_horizon}, D={policy.action_dim}, N={n}); Ctrl-C stops",
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


def report_cmd(
    runs: tuple[str, ...], out: str = "runs/report", train_logs: tuple[str, ...] = (), labels: tuple[str, ...] = ()
) -> int:
    """Compare evaluation directories at the prompt level and write report.md with plots."""
    from mosar.eval.report import report  # startup

    path = report(runs, out, train_logs, labels)
    print(f"report: {path}")
    return 0


def demo_cmd(
    out: str = "runs/demo",
    base: str | None = None,
    iterations: int | None = None,
    workers: int = 0,
    fresh_base: bool = False,
) -> int:
    """The end-to-end main job: base (packaged, or pretrained) -> MOSAR (cpu preset) -> eval base and
    MOSAR on unseen and trained prompts -> report."""
    from mosar.demo import demo  # startup

    demo(out, base, iterations, workers or None, fresh_base)
    return 0


def study_cmd(
    out: str = "results/study",
    size: Literal["quick", "cpu", "paper"] = "cpu",
    methods: tuple[str, ...] = ("core",),
    base: str | None = None,
    prompts: str | None = None,
    workers: int = 0,
    report_only: bool = False,
    device: str = "cpu",
    extra_seeds: tuple[int, ...] = (),
    tasks: tuple[str, ...] = (),
    seeds: tuple[int, ...] = (),
) -> int:
    """Every method at one budget and several training seeds, evaluated on the same episodes: Tables 1-4 and 7,
    paired statistics against base and MOSAR, outcomes, plots (--methods core | all | NAME ...; --report-only
    rebuilds study.json and study.md from the episode files; --extra-seeds 0 1: training seeds of the
    non-core methods instead of the size's; --seeds 2 3: those of the core methods (base, PPO, OPSD-S,
    MOSAR); --tasks A B: train, and evaluate the trained / unseen prompts, on
    these training tasks instead of the size's)."""
    from mosar.study import study  # startup

    study(
        out,
        size,
        methods,
        base,
        prompts,
        workers or None,
        report_only,
        device=device,
        extra_seeds=extra_seeds or None,
        tasks=tasks or None,
        seeds=seeds or None,
    )
    return 0


def pi05_cmd(
    out: str,
    tokenizer: str,
    size: Literal["pi05", "tiny"] = "pi05",
    lerobot: str = "",
    seed: int = 0,
    action_dim: int | None = None,
    state_dim: int | None = None,
    image_size: int | None = None,
    open_loop_steps: int | None = None,
    chunk_horizon: int | None = None,
) -> int:
    """Make a MOSAR pi0.5 checkpoint: --lerobot DIR imports LeRobot's pi05 model.safetensors (+ config.json);
    without it the weights are random (CPU checks of the pipeline with --size tiny). --tokenizer DIR holds
    tokenizer.json (PaliGemma's for real weights). The env-facing sizes default to the embedded suite's (64 px; tiny: 32)."""
    from mosar.policy.pi05.convert import make_pi05_checkpoint  # startup

    given = dict(
        action_dim=action_dim,
        state_dim=state_dim,
        image_size=image_size,
        open_loop_steps=open_loop_steps,
        chunk_horizon=chunk_horizon,
    )
    kw = {k: v for k, v in given.items() if v is not None}  # the rest: the size's own
    d = make_pi05_checkpoint(out, tokenizer, size, lerobot or None, seed, **kw)
    print(f"pi0.5 checkpoint ({size}, {'LeRobot weights' if lerobot else 'random'}) -> {d}")
    return 0


def bases_cmd() -> int:
    """List the packaged bases (--checkpoint NAME takes any name or alias; 'base' is the current one)."""
    for b in PACKAGED_BASES:
        names = ", ".join((b.name, *b.aliases))
        print(f"{names:20s} suite {b.suite}  {b.made}\n{'':20s} {b.path}")
    return 0


def _train_placeholder() -> int:
    """Post-train with MOSAR or a baseline: mosar train [--preset cpu|smoke|paper-robolab] [--method ...] (see mosar train --help)."""
    return 0


COMMANDS = {
    "selfcheck": _selfcheck,
    "constants": constants,
    "tau-lo": tau_lo,
    "expert": expert,
    "record": record,
    "pretrain": _pretrain,
    "calibrate": calibrate,
    "pi05": pi05_cmd,
    "bases": bases_cmd,
    "train": _train_placeholder,
    "eval": eval_cmd,
    "serve": serve_cmd,
    "report": report_cmd,
    "demo": demo_cmd,
    "study": study_cmd,
}


def _pi05_train_config(cfg, tokenizer: str, size: str):
    """``--policy pi05``: a MOSAR pi0.5 checkpoint is used as it is; a LeRobot pi05 directory is
    imported once into ``OUT/pi05_base`` (with ``--tokenizer``) and training starts from there."""
    from mosar.policy.pi05 import ARCHITECTURE as PI05_ARCHITECTURE  # startup
    from mosar.policy.pi05.convert import is_mosar_checkpoint, make_pi05_checkpoint  # startup

    if is_mosar_checkpoint(cfg.checkpoint):
        arch = json.loads((Path(cfg.checkpoint) / "config.json").read_text()).get("architecture")
        if arch != PI05_ARCHITECTURE:  # e.g. the built-in VLA: it would train without a word about --policy
            raise ValueError(
                f"--policy pi05 but --checkpoint {cfg.checkpoint!r} holds a {arch!r} policy, not "
                f"{PI05_ARCHITECTURE!r}; drop --policy pi05 to post-train it, or pass a pi0.5 checkpoint"
            )
        return cfg
    if not tokenizer:
        raise ValueError(
            f"--checkpoint {cfg.checkpoint!r} is not a MOSAR checkpoint; importing LeRobot pi05 weights needs --tokenizer DIR"
        )
    target = Path(cfg.out) / "pi05_base"
    if not is_mosar_checkpoint(target):
        make_pi05_checkpoint(target, tokenizer, size, cfg.checkpoint)
    return replace(cfg, checkpoint=str(target))


@dataclass(frozen=True)
class TrainCommand:
    """``mosar train``: the trainer's settings (TrainConfig, flattened: --method, --iterations, ...) and the policy
    kind ``--checkpoint`` holds."""

    config: Annotated[TrainConfig, tyro.conf.arg(name="")]
    policy: Literal["builtin", "pi05"] = "builtin"
    """builtin (the built-in VLA) | pi05 (a MOSAR pi0.5 checkpoint, or LeRobot pi05 weights in --checkpoint, imported
    once into OUT/pi05_base)"""
    tokenizer: str = ""
    """--policy pi05 with LeRobot weights: the PaliGemma tokenizer directory"""
    pi05_size: Literal["pi05", "tiny"] = "pi05"
    """--policy pi05 with LeRobot weights: the architecture size they were made at"""


PRESET_HELP = {
    "paper-robolab": "Table A1 as printed (4 B300 GPUs in the paper; far too slow on a CPU)",
    "cpu": "scaled for a 2-core CPU, each change from Table A1 measured (docs/training.md#presets); the default",
    "smoke": "seconds per iteration, for tests",
}


def train_presets() -> dict[str, TrainCommand]:
    """Every named configuration ``mosar train`` starts from: each size preset (``cpu``, ``smoke``, ``paper-robolab``)
    alone and with each run label (``cpu:mosar-anchor``: the preset with that label's method, ablation and overrides,
    ``RUN_LABELS``)."""
    names = [*PRESETS, *(f"{size}:{label}" for size in PRESETS for label in RUN_LABELS)]
    return {name: TrainCommand(config=train_preset(name)) for name in names}


def parse_train_args(argv: list[str]) -> TrainCommand:
    """``mosar train [PRESET[:LABEL]] [--FIELD VALUE ...]``: the named configuration (default ``cpu``) sets the
    defaults, every TrainConfig field is overridable (tyro's subcommands from defaults, as openpi's
    ``overridable_config_cli``)."""
    if "--preset" in argv:  # the option this replaced: say how it is written now, before any parsing
        value = argv[argv.index("--preset") + 1] if argv.index("--preset") + 1 < len(argv) else "NAME"
        raise ValueError(
            f"--preset is gone: name the configuration first, as in 'mosar train {value} [--FIELD VALUE ...]'"
        )
    presets = train_presets()
    descriptions = {
        name: (
            PRESET_HELP[name]
            if name in PRESETS
            else f"the {name.partition(':')[0]} preset, run label {name.partition(':')[2]}"
        )
        for name in presets
    }
    return tyro.cli(
        tyro.extras.subcommand_type_from_defaults(presets, descriptions),
        default=presets["cpu"],
        args=argv,
        prog="mosar train",
        description="Post-train a policy with MOSAR or a baseline: name a configuration (default cpu; SIZE:LABEL adds a "
        "run label's method, ablation and overrides), then override any field.",
        config=(tyro.conf.CascadeSubcommandArgs,),  # fields without a configuration name apply to the default
    )


def train_main(argv: list[str]) -> int:
    command = parse_train_args(argv)
    cfg, policy_kind, tokenizer, pi05_size = command.config, command.policy, command.tokenizer, command.pi05_size
    if policy_kind == "pi05":
        cfg = _pi05_train_config(cfg, tokenizer, pi05_size)
    from mosar.envs.vector import RestartBudgetExhausted  # startup
    from mosar.method.checkpointing import TrainingInterrupted  # startup
    from mosar.method.trainer import NonFiniteLoss, Trainer  # startup
    from mosar.policy.checkpoint import read_pointer  # startup

    try:  # start-up writes too (the run directory, config.json): a full disk there is one line as well
        trainer = Trainer(cfg)
    except OSError as err:
        print(f"mosar train: could not start: {err.strerror or err} ({err.filename or cfg.out})", file=sys.stderr)
        return 5
    try:
        trainer.run()
    except NonFiniteLoss as err:
        print(f"mosar train: stopped: {err}; the last good checkpoint is {cfg.out}/latest", file=sys.stderr)
        return 3
    except RestartBudgetExhausted as err:
        kept = read_pointer(trainer.out / "latest") or "none"
        print(
            f"mosar train: stopped during iteration {trainer.iteration}: {err}; the last checkpoint ({kept}) is intact, "
            f"continue with --resume",
            file=sys.stderr,
        )
        return 4
    except (
        OSError
    ) as err:  # disk full, quota, a vanished mount: the checkpoints are written atomically, the last one stands
        kept = read_pointer(trainer.out / "latest") or "none"
        print(
            f"mosar train: stopped during iteration {trainer.iteration}: {err.strerror or err} "
            f"({err.filename or 'writing the run'}); the last checkpoint ({kept}) is intact, free the space and "
            f"continue with --resume",
            file=sys.stderr,
        )
        return 5
    except TrainingInterrupted as err:
        kept = read_pointer(trainer.out / "latest") or "none"
        print(
            f"mosar train: interrupted by {err} during iteration {trainer.iteration}; that iteration was dropped, "
            f"the last checkpoint ({kept}) kept; continue with --resume",
            file=sys.stderr,
        )
        return err.exit_code
    finally:
        trainer.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] == "train":
            return train_main(argv[1:])
        code = tyro.extras.subcommand_cli_from_dict(
            COMMANDS, args=argv, prog="mosar", description="MOSAR: prompt-robust post-training of flow-matching VLAs."
        )
    except (ValueError, FileNotFoundError, ConnectionError) as err:  # bad input: one clear line, no traceback
        print(f"mosar: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C in eval, demo, calibrate...: what was written is kept (waves, checkpoints)
        print("mosar: interrupted; what was written is kept: run the same command again to resume", file=sys.stderr)
        return 130
    except Exception as err:
        ckpt = sys.modules.get("mosar.method.checkpointing")  # loaded whenever a trainer ran (mosar demo)
        if ckpt is not None and isinstance(err, ckpt.TrainingInterrupted):
            print(
                f"mosar: interrupted by {err}; the last checkpoint is kept: run the same command again to resume",
                file=sys.stderr,
            )
            return err.exit_code
        raise
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
