"""``mosar eval``: run protocols on a checkpoint and write episodes.csv, summary.json, report.md."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

from mosar.normalize import normalized
from mosar.envs.suite import Suite, TabletopSuite, check_policy_fits, get_suite
from mosar.envs.vector import SubprocEnvs
from mosar.eval import protocols as P
from mosar.eval.identity import check_identity, checkpoint_digest, eval_identity, prompts_digest
from mosar.eval.rollout import EpisodeResult, run_episodes
from mosar.io import check_writable_dir, exclusive_dir, write_json_atomic
from mosar.eval.summary import markdown, read_episodes, summarise, write_episodes
from mosar.policy.device import resolve_device
from mosar.constants import PAPER_ROBOLAB
from mosar.configs import saved_field
from mosar.envs.tabletop import env_config_for
from mosar.policy.act import executed_steps
from mosar.policy.checkpoint import load_policy, read_metadata, resolve_checkpoint
from mosar.serve import RemotePolicy


WAVE = 48  # envs evaluated at a time


def build_requests(
    protocols: Sequence[str],
    trials: int | None = None,
    reps: int | None = None,
    prompts: str | None = None,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    suite: Suite | None = None,
) -> list:
    """The episode requests of ``protocols`` on ``suite`` (default: the built-in one); ``seeds`` replaces the layout
    seeds of the prompt protocols (7-10) and, by its first entry, the single seed of the others (7). ``tasks`` are
    training tasks (the ``ood`` protocol runs the held-out tasks whatever they are); a bad count or task is named
    here."""
    suite = suite or TabletopSuite()
    for name, v in (("trials", trials), ("reps", reps)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"--{name} must be an integer >= 1, got {v!r}")
    training = suite.tasks("train")
    for t in tasks or ():
        if t not in training:
            raise ValueError(f"unknown training task {t!r} in --tasks; training tasks: {', '.join(training)}")
    reqs = []
    for proto in protocols:
        kw: dict = {"suite": suite}
        if seeds:
            if proto in ("trained", "unseen", "prompts", "teacher"):
                kw["seeds"] = tuple(seeds)
            else:
                kw["seed"] = seeds[0]
        if proto in ("trained", "unseen", "prompts") and reps is not None:
            kw["reps"] = reps
        if proto in ("ood", "goal-swap", "distractors", "teacher") and trials is not None:
            kw["trials"] = trials
        if proto == "prompts":
            kw["path"] = prompts
        if tasks and proto in ("trained", "unseen", "goal-swap", "distractors", "teacher"):
            kw["tasks"] = tuple(tasks)
        reqs += P.build(proto, **kw)
    return reqs


def episode_key(row: dict) -> tuple:
    """What identifies one episode of an evaluation (its request), from its episodes.csv row."""
    return tuple(
        str(row[k])
        for k in ("protocol", "task", "prompt", "prompt_type", "seed", "layout", "distractors", "other_scorer")
    )


def eval_settings(checkpoint: str, policy, num_steps: int | None = None, time_limit: int | None = None):
    """``(N, EnvConfig)`` of an evaluation: N from the argument, else the checkpoint's training
    config, else Table A1; the env's image size from the policy and its time limit from the argument
    or the suite's default."""
    if num_steps is None:
        meta = read_metadata(resolve_checkpoint(checkpoint))
        num_steps = int(saved_field(meta.get("train_config", {}), "num_denoise_steps", PAPER_ROBOLAB.num_denoise_steps))
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    kw = {} if time_limit is None else {"time_limit": time_limit}
    return num_steps, env_config_for(policy, **kw)


def evaluate(
    checkpoint: str,
    protocols: Sequence[str],
    out: str,
    trials: int | None = None,
    reps: int | None = None,
    prompts: str | None = None,
    workers: int | None = None,
    tasks: Sequence[str] | None = None,
    progress: bool = True,
    num_steps: int | None = None,
    time_limit: int | None = None,
    seeds: Sequence[int] | None = None,
    server: str | None = None,
    device: str = "cpu",
    open_loop_steps: int | None = None,
    sampler: str = "euler",
    stochastic_window: int = 3,
    noise_level: float = 0.5,
    env_suite: str = "tabletop",
) -> dict:
    """Evaluate ``checkpoint`` on ``protocols``; everything is validated before any episode runs.
    Results already in ``out/episodes.csv`` for the same checkpoint and protocol are kept (resume).
    ``num_steps`` (the Euler steps N) defaults to the one the checkpoint was post-trained with (its
    metadata), else Table A1's N; ``time_limit`` (control steps) to the suite's default. With
    ``server`` (``ws://HOST:PORT``) the policy is the one behind that openpi-protocol server and
    ``checkpoint`` is only a label (N is the server's). ``device``: auto | cpu | cuda[:i] for the
    policy (bf16 autocast on CUDA). ``open_loop_steps``: steps of each chunk executed before
    re-planning (default: the policy's own, see ``mosar.eval.rollout.executed_steps``). ``sampler``:
    euler (the deterministic sampler every protocol of the paper uses) | hybrid (the rollouts' ODE-SDE
    sampler with ``stochastic_window`` J and ``noise_level`` nu, Table A1's by default: a diagnostic of
    what RL optimises; each episode's draws are its own, so two policies see the same noise). ``env_suite``: the
    benchmark (``mosar.envs.suite.get_suite``: tabletop, or package.module:factory)."""
    from rich.console import Console

    for p in protocols:
        if p not in P.PROTOCOLS:
            raise ValueError(f"unknown protocol {p!r}; protocols: {', '.join(P.PROTOCOLS)}")
    if sampler not in ("euler", "hybrid"):
        raise ValueError(f"unknown sampler {sampler!r}; samplers: euler, hybrid")
    if sampler == "hybrid" and server:
        raise ValueError("sampler 'hybrid' needs a local checkpoint (a server returns Euler chunks)")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"--workers must be an integer >= 0 (0: one per core), got {workers!r}")
    reqs = build_requests(protocols, trials, reps, prompts, tasks, seeds, get_suite(env_suite))
    check_writable_dir(out)
    if server:
        policy = RemotePolicy(server)
        checkpoint = checkpoint or server
        num_steps = int(policy.metadata.get("num_steps", 0))
        env_config = env_config_for(policy, **({} if time_limit is None else {"time_limit": time_limit}))
    else:
        policy = load_policy(checkpoint).to(resolve_device(device))
        num_steps, env_config = eval_settings(checkpoint, policy, num_steps, time_limit)
    k_exec = executed_steps(policy, open_loop_steps)  # a bad value fails here, before any episode
    # the envs, at the policy's camera size and the time limit, behind its state / action normalisation if any
    suite = normalized(get_suite(env_suite, env_config), getattr(policy, "normalization", None))
    check_policy_fits(suite, policy)
    # the identity's suite: the built-in suite's version, as before; another suite's name and version
    suite_label = env_config.suite if env_suite == "tabletop" else f"{env_suite} ({env_config.suite})"
    sde = None
    if sampler == "hybrid":
        if not (1 <= stochastic_window <= num_steps and noise_level > 0):
            raise ValueError(
                f"hybrid sampler: stochastic_window must be in [1, {num_steps}] and noise_level > 0, "
                f"got {stochastic_window}, {noise_level}"
            )
        sde = (stochastic_window, noise_level)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with exclusive_dir(out_dir, "evaluation"):  # a second eval into the same --out fails at once, naming this one
        path = out_dir / "episodes.csv"
        rows = (
            read_episodes(path) if path.exists() else []
        )  # every kept episode stays in the file, other protocols' too
        sampler_label = sampler if sde is None else f"hybrid (J {sde[0]}, nu {sde[1]:g})"
        digest = (
            ("server " + json.dumps(policy.metadata, sort_keys=True))
            if server
            else checkpoint_digest(resolve_checkpoint(checkpoint))
        )
        identity = eval_identity(
            digest, sampler_label, num_steps, k_exec, suite_label, env_config.time_limit, prompts_digest(prompts)
        )
        kept = json.loads((out_dir / "summary.json").read_text()) if (out_dir / "summary.json").exists() else {}
        legacy_match = bool(kept) and (
            kept.get("checkpoint"),
            kept.get("num_steps"),
            kept.get("open_loop_steps"),
            kept.get("sampler", "euler"),
        ) == (checkpoint, num_steps, k_exec, sampler_label)
        check_identity(out_dir, identity, bool(rows), legacy_match)  # refuses another policy's or setting's episodes
        done = {episode_key(r) for r in rows}
        todo = [r for r in reqs if episode_key(EpisodeResult(r, False, 0).row()) not in done]
        before = float(kept.get("seconds", 0.0)) if rows else 0.0  # seconds spent on the kept episodes by earlier calls
        t0 = time.perf_counter()
        backend = None  # one set of env workers for every protocol (reconfigured per wave)
        try:
            for proto in dict.fromkeys(r.protocol for r in todo):
                preqs = [r for r in todo if r.protocol == proto]
                if backend is None:
                    backend = SubprocEnvs([r.env_spec() for r in preqs[:WAVE]], suite, num_workers=workers)
                base_rows = list(rows)
                # written after every wave: an interrupted evaluation (a killed server, Ctrl-C) resumes at that wave
                on_wave = lambda done_results, base_rows=base_rows: write_episodes(
                    path, base_rows + [r.row() for r in done_results]
                )
                results = run_episodes(
                    policy,
                    preqs,
                    suite,
                    num_steps,
                    workers=workers,
                    progress=progress,
                    wave=WAVE,
                    backend=backend,
                    open_loop_steps=k_exec,
                    sde=sde,
                    on_wave=on_wave,
                )
                rows += [r.row() for r in results]
                write_episodes(path, rows)
        finally:
            if backend is not None:
                backend.close()
            if server:
                policy.close()
        summary = {
            "checkpoint": checkpoint,
            "protocols": summarise(rows),
            "episodes": len(rows),
            "seconds": before + time.perf_counter() - t0,
            "num_steps": num_steps,
            "time_limit": env_config.time_limit,
            "open_loop_steps": k_exec,
            "suite": suite_label,
            "sampler": sampler_label,
        }
        write_json_atomic(out_dir / "summary.json", summary)
        (out_dir / "report.md").write_text(markdown(summary["protocols"], f"Evaluation of {checkpoint}"))
        Console().print(
            f"{len(rows)} episodes -> {out_dir}/episodes.csv, summary.json, report.md ({summary['seconds']:.0f} s)"
        )
        return summary
