"""``mosar pretrain``: scripted-expert demonstrations -> flow-matching behaviour cloning of the
built-in VLA on all ten tasks -> a base checkpoint. Seeded, deterministic, resumable.

Instruction mix (``docs/base.md``): clean expert demonstrations are labelled with the task's specific
instruction (share ``specific_share``) or a phrasing of its pool; *sloppy* demonstrations
(``sloppy_episodes_per_task``: the expert's actions plus temporally correlated noise, the noisy actions
are the labels, failures kept, as unfiltered teleoperation would be) only with the pool. A policy so
trained acts at its best under the detailed instruction, as one trained mostly on carefully collected,
detailed-instruction data does; none of the paper's prompts is in any pool."""

from __future__ import annotations

import json
import math
import os
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from mosar.configs import check_at_least, flatten, groups_of, override
from mosar.envs.pretrain_instructions import POOLS, Pool, pretrain_instructions
from mosar.io import check_writable_dir, exclusive_dir
from mosar.envs.scenes import TASKS
from mosar.suites import SUITE, check_suite
from mosar.policy.checkpoint import (
    WEIGHTS,
    load_policy,
    policy_state,
    read_metadata,
    resolve_checkpoint,
    save_policy,
    sha256_file,
)
from mosar.policy.device import autocast, resolve_device, to_device
from mosar.pretrain.dagger import collect_dagger_job
from mosar.pretrain.recovery import collect_recovery_job
from mosar.pretrain.self_imitation import collect_self_job
from mosar.flow.distill import distillation_loss, sample_distill_time
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig, at_resolution


@dataclass(frozen=True)
class DemoConfig:
    """Expert demonstrations: how many per task, their layouts, the noise on their executed actions."""

    episodes_per_task: int = 60
    """expert demonstrations per task"""
    demo_seed: int = 1000
    """layout seed of the demonstrations (evaluation uses seeds 7-10)"""
    noise_fraction: float = 0.5
    """share of demos whose executed actions get noise (labels stay clean)"""
    noise_std: float = 0.04
    """std of that noise on the normalised x, y, z targets"""
    time_limit: int = 150
    """control steps per demo episode"""

    def __post_init__(self) -> None:
        check_at_least(self, ("episodes_per_task", "time_limit"))
        if not 0.0 <= self.noise_fraction <= 1.0:
            raise ValueError(f"noise_fraction must be in [0, 1], got {self.noise_fraction}")


@dataclass(frozen=True)
class LabelConfig:
    """The instructions the samples are labelled with."""

    specific_share: float = 0.0
    """share of samples labelled with the task's specific instruction (rest: uniform pool)"""
    instruction_pool: Pool = "all"
    """the pool: all (Table A4's three + our own phrasings) | table-a4 (the three alone)"""

    def __post_init__(self) -> None:
        if not 0.0 <= self.specific_share <= 1.0:
            raise ValueError(f"specific_share must be in [0, 1], got {self.specific_share}")
        if self.instruction_pool not in POOLS:
            raise ValueError(f"unknown instruction_pool {self.instruction_pool!r}; pools: {', '.join(POOLS)}")


@dataclass(frozen=True)
class BCConfig:
    """The behaviour-cloning steps (flow matching on the demonstrations, Eq. 2)."""

    steps: int = 3000
    """optimizer steps"""
    batch_size: int = 128
    """samples per BC step"""
    lr: float = 3e-4
    """AdamW rate of the BC steps (after warm-up)"""
    weight_decay: float = 0.01
    """AdamW weight decay"""
    warmup: int = 100
    """linear warm-up steps of the rate"""
    augment_shift: int = 3
    """random image shift (pixels), DrQ-style"""
    flow_samples: int = 1
    """(noise, time) draws per observation: the action expert is trained K times per prefix"""
    train_language_lora: bool = False
    """also train the text encoder's LoRA (default: MiniLM as shipped, LoRA inert)"""
    checkpoint_every: int = 250
    """steps between resumable training-state saves"""

    def __post_init__(self) -> None:
        check_at_least(self, ("steps", "batch_size", "checkpoint_every", "flow_samples"))
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive number, got {self.lr}")


@dataclass(frozen=True)
class VLAShapeConfig:
    """The policy's camera resolution and chunk length: a fresh built-in VLA is made at them, an --init base moved to the
    resolution."""

    image_size: int = 64
    """camera resolution of the built-in VLA (pixels, square)"""
    chunk_horizon: int = 8
    """H: control steps per action chunk of the built-in VLA"""

    def __post_init__(self) -> None:
        check_at_least(self, ("chunk_horizon",))


@dataclass(frozen=True)
class PretrainInfraConfig:
    """Where it runs: demo-collection workers, torch threads and device."""

    workers: int = 0
    """demo-collection processes (0: one per core)"""
    threads: int = 0
    """torch threads (0: leave torch's default)"""
    device: str = "cpu"
    """auto | cpu | cuda[:i] for the policy's training steps (bf16 autocast on CUDA, loss in fp32)"""


@dataclass(frozen=True)
class RecoveryConfig:
    """Recovery demonstrations: a policy acts first, then the expert takes over (mosar.pretrain.recovery)."""

    recovery_episodes_per_task: int = 0
    """recovery demonstrations per task (policy first, then the expert; mosar.pretrain.recovery)"""
    recovery_policy: str = ""
    """the policy that acts before the expert takes over (default: init)"""
    recovery_seed: int = 2000
    """layout seed of the recovery episodes"""
    recovery_max_takeover: int = 90
    """the expert takes over at a control step drawn from 0..this"""
    recovery_num_steps: int = 10
    """Euler steps of that policy"""

    def __post_init__(self) -> None:
        check_at_least(self, ("recovery_episodes_per_task",), low=0)
        if self.recovery_policy and not (resolve_checkpoint(self.recovery_policy) / "config.json").exists():
            raise FileNotFoundError(
                f"recovery policy {self.recovery_policy!r} not found (expected a checkpoint directory)"
            )


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger: the policy acts, the expert labels its chunk at every re-plan (mosar.pretrain.dagger)."""

    dagger_episodes_per_task: int = 0
    """DAgger episodes per task: the policy acts, the expert labels its chunk at every re-plan"""
    dagger_policy: str = ""
    """the policy DAgger rolls out (default: init)"""
    dagger_seed: int = 4000
    """layout seed of the DAgger episodes"""
    dagger_data: tuple[str, ...] = ()
    """earlier rounds' dagger.npz files, aggregated with this run's (DAgger's data set)"""
    dagger_share: float = 0.0
    """share of each batch drawn from the DAgger frames (0: every frame alike)"""

    def __post_init__(self) -> None:
        if not 0.0 <= self.dagger_share < 1.0:
            raise ValueError(f"dagger_share must be in [0, 1), got {self.dagger_share}")
        for f in self.dagger_data:
            if not Path(f).is_file():
                raise FileNotFoundError(f"dagger_data file {f!r} not found (expected an earlier run's dagger.npz)")
        if self.dagger_share and not (self.dagger_episodes_per_task or self.dagger_data):
            raise ValueError(
                f"dagger_share {self.dagger_share} needs DAgger frames: --dagger-episodes-per-task or --dagger-data"
            )


@dataclass(frozen=True)
class SelfImitationConfig:
    """Self-imitation: the policy explores, its successful episodes are kept (mosar.pretrain.self_imitation)."""

    self_episodes_per_task: int = 0
    """self-imitation rollouts per task: the policy explores, its successful episodes are kept (mosar.pretrain.self_imitation)"""
    self_policy: str = ""
    """the policy those rollouts are drawn from (default: init)"""
    self_seed: int = 5000
    """layout seed of the self-imitation rollouts"""
    self_noise: float = 0.5
    """noise level nu of their hybrid ODE-SDE sampler (0: the deterministic sampler)"""
    self_window: int = 3
    """its stochastic-step window J (of recovery_num_steps Euler steps)"""

    def __post_init__(self) -> None:
        check_at_least(self, ("self_episodes_per_task",), low=0)
        if self.self_episodes_per_task and not (self.self_noise >= 0 and math.isfinite(self.self_noise)):
            raise ValueError(f"self_noise must be a finite number >= 0, got {self.self_noise}")
        if self.self_policy and not (resolve_checkpoint(self.self_policy) / "config.json").exists():
            raise FileNotFoundError(f"self policy {self.self_policy!r} not found (expected a checkpoint directory)")


@dataclass(frozen=True)
class SloppyConfig:
    """A sloppy operator's demonstrations (AR(1) noise on the expert's targets), labelled with pool phrasings only."""

    sloppy_episodes_per_task: int = 0
    """demonstrations of a sloppy operator, labelled with pool phrasings only"""
    sloppy_std: float = 0.05
    """std of its AR(1) noise on the normalised x, y, z targets (gripper: 3x)"""
    sloppy_rho: float = 0.9
    """AR(1) coefficient of that noise (per control step)"""
    sloppy_seed: int = 3000
    """layout seed of the sloppy demonstrations"""

    def __post_init__(self) -> None:
        if self.sloppy_episodes_per_task < 0 or self.sloppy_std < 0 or not 0 <= self.sloppy_rho < 1:
            raise ValueError(
                f"sloppy demonstrations: episodes >= 0, std >= 0 and rho in [0, 1) expected, got "
                f"{self.sloppy_episodes_per_task}, {self.sloppy_std}, {self.sloppy_rho}"
            )


@dataclass(frozen=True)
class PretrainConfig:
    """Settings of ``mosar pretrain`` (every field overridable from the CLI by its own flag; ``--help`` lists them by
    group); in code a field is read through its group (``cfg.bc.steps``) and changed by its name alone
    (``PretrainConfig().override(steps=10, recovery_seed=1)``)."""

    out: str = "runs/base"
    """run directory: demos, resumable state, and the base checkpoint in out/base"""
    suite: str = SUITE
    """tabletop suite version the demonstrations are collected on (mosar.suites)"""
    tasks: tuple[str, ...] = tuple(TASKS)
    """tasks the demonstrations cover (default: all ten)"""
    seed: int = 0
    """training seed"""
    init: str = ""
    """start from this base checkpoint instead of a fresh network (fine-tuning a base)"""
    demos: Annotated[DemoConfig, tyro.conf.OmitArgPrefixes] = DemoConfig()
    labels: Annotated[LabelConfig, tyro.conf.OmitArgPrefixes] = LabelConfig()
    bc: Annotated[BCConfig, tyro.conf.OmitArgPrefixes] = BCConfig()
    vla: Annotated[VLAShapeConfig, tyro.conf.OmitArgPrefixes] = VLAShapeConfig()
    infra: Annotated[PretrainInfraConfig, tyro.conf.OmitArgPrefixes] = PretrainInfraConfig()
    recovery: Annotated[RecoveryConfig, tyro.conf.OmitArgPrefixes] = RecoveryConfig()
    dagger: Annotated[DaggerConfig, tyro.conf.OmitArgPrefixes] = DaggerConfig()
    self_imitation: Annotated[SelfImitationConfig, tyro.conf.OmitArgPrefixes] = SelfImitationConfig()
    sloppy: Annotated[SloppyConfig, tyro.conf.OmitArgPrefixes] = SloppyConfig()

    def override(self, **changes) -> PretrainConfig:
        """This configuration with ``changes`` made, each named by its field alone wherever it lives."""
        return override(self, PRETRAIN_GROUPS, **changes)

    def __post_init__(self) -> None:
        """Each group checked its own fields when it was made; here, what spans groups."""
        check_suite(self.suite)
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"unknown task {t!r}; known tasks: {', '.join(TASKS)}")
        if self.init and not (resolve_checkpoint(self.init) / "config.json").exists():
            raise FileNotFoundError(
                f"init checkpoint {self.init!r} not found (expected a base directory with config.json)"
            )
        if self.recovery.recovery_episodes_per_task and not (self.recovery.recovery_policy or self.init):
            raise ValueError("recovery demonstrations need a policy: pass --recovery-policy or --init")
        if self.dagger.dagger_episodes_per_task < 0 or (
            self.dagger.dagger_episodes_per_task and not (self.dagger.dagger_policy or self.init)
        ):
            raise ValueError("DAgger needs episodes >= 0 and a policy: pass --dagger-policy or --init")
        if self.self_imitation.self_episodes_per_task and not (self.self_imitation.self_policy or self.init):
            raise ValueError("self-imitation needs a policy: pass --self-policy or --init")
        if self.self_imitation.self_episodes_per_task and not (
            1 <= self.self_imitation.self_window <= self.recovery.recovery_num_steps
        ):
            raise ValueError(
                f"self_window must be in [1, recovery_num_steps={self.recovery.recovery_num_steps}], got "
                f"{self.self_imitation.self_window}"
            )

    def to_dict(self) -> dict:
        """The configuration as saved (nested by group)."""
        return asdict(self)


#: PretrainConfig's groups by attribute name, read from its fields (one per data source beside the BC steps and the
#: network); every field name is unique across them, and keeps its flag (``--recovery-seed``).
PRETRAIN_GROUPS: dict[str, type] = groups_of(PretrainConfig)


def flat_pretrain_config(saved: dict) -> dict:
    """A saved pretraining configuration (a resumable state, a base's metadata) as one flat dict: nested by group,
    or flat as written before the groups."""
    return flatten(saved, PRETRAIN_GROUPS)


# ------------------------------------------------------------------------------ demonstrations
def sloppy_drift(prev: np.ndarray, rng: np.random.Generator, std: float, rho: float) -> np.ndarray:
    """One step of the sloppy operator's AR(1) drift: ``rho prev + sqrt(1 - rho^2) std eps`` (stationary
    std ``std``) on (x, y, z, gripper)."""
    return rho * prev + math.sqrt(1.0 - rho * rho) * rng.normal(0.0, std, prev.shape)


def apply_drift(action: np.ndarray, drift: np.ndarray) -> np.ndarray:
    """The expert's normalised action with the drift added to x, y, z and 3x to the gripper, clipped."""
    out = action.copy()
    out[:3] = np.clip(out[:3] + drift[:3], -1.0, 1.0)
    out[4] = np.clip(out[4] + 3.0 * drift[3], -1.0, 1.0)
    return out


def _collect_job(args) -> dict:
    task, indices, cfg = args[:3]
    sloppy = len(args) > 3 and bool(args[3])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from mosar.envs.expert import ScriptedExpert  # startup: MuJoCo loads in the demo workers, not with the CLI
    from mosar.envs.tabletop import EnvConfig, TabletopEnv  # startup

    env_cfg = EnvConfig(image_size=cfg.vla.image_size, time_limit=cfg.demos.time_limit, suite=cfg.suite)
    frames: dict[str, list] = {"external": [], "wrist": [], "state": [], "action": []}
    lengths, kept, tried = [], [], 0
    seed = cfg.sloppy.sloppy_seed if sloppy else cfg.demos.demo_seed
    for i in indices:
        env = TabletopEnv(task, env_cfg, seed=seed, env_index=i)
        rng = np.random.default_rng([seed, i, 7])
        noisy = rng.random() < cfg.demos.noise_fraction
        obs = env.reset()
        expert = ScriptedExpert(env)
        ep: dict[str, list] = {k: [] for k in frames}
        done = False
        drift = np.zeros(4)
        while not done:
            a = expert.act()
            ep["external"].append(obs["external"])
            ep["wrist"].append(obs["wrist"])
            ep["state"].append(obs["state"])
            executed = a.copy()
            if sloppy:  # the operator's own noisy action is what was recorded
                drift = sloppy_drift(drift, rng, cfg.sloppy.sloppy_std, cfg.sloppy.sloppy_rho)
                executed = apply_drift(executed, drift)
                ep["action"].append(executed.astype(np.float32))
            else:  # the expert's clean label; the executed action may carry noise
                ep["action"].append(a.astype(np.float32))
                if noisy:
                    executed[:3] = np.clip(executed[:3] + rng.normal(0, cfg.demos.noise_std, 3), -1, 1)
            obs, _, term, trunc, _ = env.step(executed)
            done = term or trunc
        tried += 1
        env.close()
        if env.succeeded or sloppy:  # sloppy demonstrations are unfiltered: failures kept
            for k in frames:
                frames[k].extend(ep[k])
            lengths.append(len(ep["action"]))
            kept.append(i)
    out = {k: np.stack(v) if v else np.zeros((0,)) for k, v in frames.items()}
    out.update(task=task, lengths=np.asarray(lengths, dtype=np.int64), tried=tried)
    return out


def collect_demos(
    cfg: PretrainConfig,
    path: Path,
    progress: bool = True,
    job=_collect_job,
    episodes: int | None = None,
    label: str = "collecting expert demonstrations",
    extra: tuple = (),
) -> dict:
    """Collect (or load, when ``path`` exists) the demonstrations; written atomically as .npz.
    ``job`` collects one worker's share (``_collect_job``; ``mosar.pretrain.recovery.collect_recovery_job``) of
    ``(task, env indices, cfg, *extra)``."""
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        check_demos_match(data, cfg, f"{str(path)!r}, kept from an earlier run,", "; remove it or pick another --out")
        return data
    from rich.progress import Progress

    episodes = cfg.demos.episodes_per_task if episodes is None else episodes
    per_job = max(1, episodes // 4)
    jobs = [
        (t, list(range(a, min(a + per_job, episodes))), cfg, *extra)
        for t in cfg.tasks
        for a in range(0, episodes, per_job)
    ]
    parts: list[dict] = []
    with Progress(disable=not progress, transient=True) as bar:
        tid = bar.add_task(label, total=len(cfg.tasks) * episodes)
        with ProcessPoolExecutor(
            max_workers=cfg.infra.workers or os.cpu_count() or 1, mp_context=get_context("spawn")
        ) as pool:
            for part in pool.map(job, jobs):
                parts.append(part)
                bar.advance(tid, part["tried"])
    task_ids = {t: i for i, t in enumerate(cfg.tasks)}
    if not any(len(p["lengths"]) for p in parts):
        raise RuntimeError(f"{label}: no successful episode in {sum(p['tried'] for p in parts)} tries")
    keys = ("external", "wrist", "state", "action") + (("dagger_chunk",) if "dagger_chunk" in parts[0] else ())
    data = {
        **{k: np.concatenate([p[k] for p in parts if len(p["lengths"])]) for k in keys},
        "lengths": np.concatenate([p["lengths"] for p in parts]),
        "episode_task": np.concatenate([np.full(len(p["lengths"]), task_ids[p["task"]]) for p in parts]),
        "tried": np.asarray(sum(p["tried"] for p in parts)),
        "tasks": np.asarray(cfg.tasks),
        "suite": np.asarray(cfg.suite),  # what episode_task indexes; where it was collected
    }
    if "episode_success" in parts[0]:  # DAgger, self-imitation: whether each policy episode succeeded, and its task
        data["episode_success"] = np.concatenate([p["episode_success"] for p in parts])
        data["success_task"] = np.concatenate([np.full(len(p["episode_success"]), task_ids[p["task"]]) for p in parts])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **data)
    os.replace(tmp, path)
    return data


def check_demos_match(
    meta: dict, cfg: PretrainConfig, what: str, advice: str = "", image_hw: tuple[int, int] | None = None
) -> None:
    """Demonstrations (a resumed run's file, an earlier round's ``--dagger-data``) must have been collected
    for this run's tasks, in order, suite and image size (``image_hw``, else ``meta["external"]``'s; keys a
    file lacks are not checked); else ValueError beginning with ``what`` and ending with ``advice``."""
    if "tasks" in meta and tuple(str(t) for t in meta["tasks"]) != tuple(cfg.tasks):
        raise ValueError(
            f"{what} was collected for tasks {[str(t) for t in meta['tasks']]}; this run's "
            f"--tasks are {list(cfg.tasks)} (the same tasks in the same order needed){advice}"
        )
    if "suite" in meta and str(meta["suite"]) != cfg.suite:
        raise ValueError(f"{what} was collected on suite {str(meta['suite'])}; this run is on {cfg.suite}{advice}")
    if image_hw is None and "external" in meta:
        image_hw = tuple(meta["external"].shape[1:3])
    if image_hw is not None and tuple(image_hw) != (cfg.vla.image_size, cfg.vla.image_size):
        raise ValueError(
            f"{what} has {image_hw[0]} x {image_hw[1]} images; this run's --image-size is {cfg.vla.image_size}{advice}"
        )


EPISODE_FLAGS = ("episode_recovery", "episode_sloppy", "episode_dagger", "episode_self")


def merge_demos(demos: dict, more: dict, flag: str = "episode_recovery") -> dict:
    """Demonstrations followed by more (recovery, sloppy or DAgger) demonstrations, flagged per episode
    (``flag``: ``episode_recovery`` | ``episode_sloppy`` | ``episode_dagger`` | ``episode_self``); DAgger frames bring their
    own chunk labels (``dagger_chunk``, in frame order)."""
    out = {
        k: np.concatenate([demos[k], more[k]])
        for k in ("external", "wrist", "state", "action", "lengths", "episode_task")
    }
    out["tried"] = np.asarray(int(demos["tried"]) + int(more["tried"]))
    for f in EPISODE_FLAGS:
        mine = demos.get(f, np.zeros(len(demos["lengths"]), dtype=bool))
        out[f] = np.concatenate([mine, np.full(len(more["lengths"]), f == flag)])
    chunks = [d["dagger_chunk"] for d in (demos, more) if "dagger_chunk" in d]
    if chunks:
        out["dagger_chunk"] = np.concatenate(chunks)
    return out


def npz_header(path: str | Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of one array of an ``.npz`` without reading it (its ``.npy`` header only)."""
    with zipfile.ZipFile(path) as zf, zf.open(f"{key}.npy") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
    return shape, dtype


def check_dagger_data(cfg: PretrainConfig) -> None:
    """Every ``--dagger-data`` file is an earlier round's ``dagger.npz`` this run can aggregate: a chunk label
    per frame, at least this run's horizon, the same image size, tasks (in order) and suite; none listed twice,
    and not this run's own. Read from the files' headers before any collection starts."""
    own = (Path(cfg.out) / "dagger.npz").resolve()
    seen = set()
    for f in cfg.dagger.dagger_data:
        where = Path(f).resolve()
        if where == own:
            raise ValueError(f"--dagger-data {f!r} is this run's own dagger.npz (it is aggregated already)")
        if where in seen:
            raise ValueError(f"--dagger-data lists {f!r} twice")
        seen.add(where)
        try:
            with np.load(f, allow_pickle=False) as z:
                names = set(z.files)
                meta = {k: z[k] for k in ("lengths", "tasks", "suite") if k in names}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise ValueError(f"--dagger-data {f!r} is not a readable .npz ({e})") from None
        if "dagger_chunk" not in names or "lengths" not in names:
            raise ValueError(
                f"--dagger-data {f!r} has no DAgger chunk labels (keys: {sorted(names)}); pass a dagger.npz"
            )
        (frames, horizon, _), _ = npz_header(f, "dagger_chunk")
        (n_img, h, w, _), _ = npz_header(f, "external")
        if frames != int(meta["lengths"].sum()) or n_img != frames:
            raise ValueError(
                f"--dagger-data {f!r}: {frames} chunk labels and {n_img} frames for {int(meta['lengths'].sum())} "
                "states; the file is damaged"
            )
        if horizon < cfg.vla.chunk_horizon:
            raise ValueError(
                f"--dagger-data {f!r} has chunks of {horizon} steps; this run needs {cfg.vla.chunk_horizon}"
            )
        check_demos_match(meta, cfg, f"--dagger-data {f!r}", image_hw=(h, w))  # the header's size: no image is read


def check_acting_policies(cfg: PretrainConfig) -> None:
    """The policies that act in this run's episodes (recovery, DAgger, self-imitation; each defaults to ``--init``)
    see images of this run's ``--image-size``; read from their config.json before any collection starts."""
    acting = (
        ("recovery", cfg.recovery.recovery_episodes_per_task, cfg.recovery.recovery_policy),
        ("dagger", cfg.dagger.dagger_episodes_per_task, cfg.dagger.dagger_policy),
        ("self", cfg.self_imitation.self_episodes_per_task, cfg.self_imitation.self_policy),
    )
    for source, episodes, path in acting:
        if not episodes:
            continue
        where = resolve_checkpoint(path or cfg.init)
        size = json.loads((where / "config.json").read_text()).get("config", {}).get("image_size")
        if size is not None and size != cfg.vla.image_size:
            raise ValueError(
                f"the {source} policy {path or cfg.init!r} sees {size}-px images; this run's --image-size is "
                f"{cfg.vla.image_size}: collect at --image-size {size} or pass a policy made at {cfg.vla.image_size}"
            )


class ChunkDataset:
    """Frames with their next-H expert action chunk (padded with the episode's last action)."""

    def __init__(self, demos: dict, horizon: int) -> None:
        self.d = demos
        lengths = demos["lengths"]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.frame_episode = np.repeat(np.arange(len(lengths)), lengths)
        self.frame_end = np.repeat(starts + lengths, lengths)  # exclusive end of each frame's episode
        self.frame_task = np.repeat(demos["episode_task"], lengths)
        recovery = demos.get("episode_recovery", np.zeros(len(lengths), dtype=bool))
        self.frame_recovery = np.repeat(recovery, lengths)  # recovery frames: always the specific instruction
        sloppy = demos.get("episode_sloppy", np.zeros(len(lengths), dtype=bool))
        self.frame_sloppy = np.repeat(sloppy, lengths)  # sloppy frames: never the specific instruction
        dagger = demos.get("episode_dagger", np.zeros(len(lengths), dtype=bool))
        self.frame_dagger = np.repeat(dagger, lengths)  # DAgger frames: their own chunk label, the specific instruction
        self.dagger_pos = np.cumsum(self.frame_dagger) - 1  # a DAgger frame's row of dagger_chunk
        own = demos.get("episode_self", np.zeros(len(lengths), dtype=bool))
        self.frame_self = np.repeat(
            own, lengths
        )  # self-imitation frames: the policy's own actions, the specific instruction
        self.horizon = horizon
        self.n = int(lengths.sum())

    def chunk(self, idx: np.ndarray) -> np.ndarray:
        offs = idx[:, None] + np.arange(self.horizon)[None]
        offs = np.minimum(offs, self.frame_end[idx, None] - 1)
        out = self.d["action"][offs]
        own = self.frame_dagger[idx]
        if own.any():
            out[own] = self.d["dagger_chunk"][self.dagger_pos[idx[own]], : self.horizon]
        return out


def sample_frames(ds: ChunkDataset, batch: int, dagger_share: float, gen: torch.Generator) -> np.ndarray:
    """A batch of frame indices: uniform over every frame when ``dagger_share`` is 0, else each sample a
    DAgger frame with probability ``dagger_share`` (uniform among them) and another frame otherwise."""
    if not dagger_share:
        return torch.randint(0, ds.n, (batch,), generator=gen).numpy()
    dag, rest = np.flatnonzero(ds.frame_dagger), np.flatnonzero(~ds.frame_dagger)
    if not len(dag) or not len(rest):
        raise ValueError(
            f"dagger_share {dagger_share} needs both DAgger and other frames ({len(dag)} and {len(rest)} here)"
        )
    use = (torch.rand(batch, generator=gen) < dagger_share).numpy()
    pick_dag = dag[torch.randint(0, len(dag), (batch,), generator=gen).numpy()]
    pick_rest = rest[torch.randint(0, len(rest), (batch,), generator=gen).numpy()]
    return np.where(use, pick_dag, pick_rest)


def policy_rollout_success(dag: dict, tasks: tuple[str, ...]) -> dict[str, float]:
    """Per task, the share of a policy's rollouts (DAgger or self-imitation, under the specific instruction)
    that succeeded (``success_task`` names each rollout's task; files without it have one per episode)."""
    ok = np.asarray(dag["episode_success"], dtype=float)
    task = np.asarray(dag.get("success_task", dag["episode_task"]))
    return {t: float(ok[task == i].mean()) for i, t in enumerate(tasks) if (task == i).any()}


def batch_prompts(
    ds: ChunkDataset,
    idx: np.ndarray,
    pick: np.ndarray,
    use_specific: np.ndarray,
    pools: list[tuple[str, ...]],
    specific: list[str],
) -> list[str]:
    """The instruction of each sampled frame: its task's specific instruction where ``use_specific``
    or for a recovery, DAgger or self-imitation frame (those were collected under it), never for a sloppy frame, else ``pick``'s
    entry of the task's pool."""
    out = []
    for i, k, sp in zip(
        idx,
        pick,
        (use_specific | ds.frame_recovery[idx] | ds.frame_dagger[idx] | ds.frame_self[idx]) & ~ds.frame_sloppy[idx],
    ):
        task = ds.frame_task[i]
        out.append(specific[task] if sp else pools[task][k % len(pools[task])])
    return out


def _shift(img: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """Random translation of ``(B, H, W, 3)`` uint8 images by up to ``pad`` pixels per sample
    (replicate padding, then a random crop; DrQ-style augmentation)."""
    if pad <= 0:
        return img
    b, h, w, _ = img.shape
    x = torch.nn.functional.pad(img.permute(0, 3, 1, 2), (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=gen).tolist()
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=gen).tolist()
    return (
        torch.stack([x[i, :, oy[i] : oy[i] + h, ox[i] : ox[i] + w] for i in range(b)]).permute(0, 2, 3, 1).contiguous()
    )


# ------------------------------------------------------------------------------------ training
def pretrain(cfg: PretrainConfig, progress: bool = True) -> Path:
    """Run (or resume) pretraining; returns the base checkpoint directory ``out/base``. One process at a time
    per ``out`` (a second one is refused, naming the first's pid)."""
    with exclusive_dir(check_writable_dir(cfg.out), "pretraining run"):
        return _pretrain(cfg, progress)


def resume_state(cfg: PretrainConfig, state_path: Path, init_dir: Path | None, init_sha: str, dev) -> dict | None:
    """The state an interrupted run resumes from (None for a new run), refused with ValueError when it was
    written with another configuration (``out``, ``workers``, ``threads``, ``steps``, ``checkpoint_every`` and
    ``device`` may change) or started from other ``--init`` weights than those now at that path (states
    written before the hash was kept are taken as they are)."""
    if not state_path.exists():
        return None
    st = torch.load(state_path, weights_only=False, map_location=dev)
    free = (
        "out",
        "workers",
        "threads",
        "steps",
        "checkpoint_every",
        "device",
    )  # may change on resume (steps: extend a run)
    mine = {k: v for k, v in flat_pretrain_config(cfg.to_dict()).items() if k not in free}
    saved = flat_pretrain_config(st["config"])
    older = {k: v for k, v in flat_pretrain_config(PretrainConfig().to_dict()).items() if k not in saved}  # added since
    theirs = {k: v for k, v in {**older, **saved}.items() if k not in free}
    if mine != theirs:
        diff = sorted(k for k in mine if mine[k] != theirs.get(k))
        raise ValueError(f"{state_path} was written with another configuration (differs in {diff}); use a new --out")
    if st.get("init_sha256", init_sha) != init_sha:
        raise ValueError(
            f"{state_path} was started from other weights than those now at --init {cfg.init!r} ({init_dir}; "
            f"SHA-256 {st['init_sha256'][:12]}..., now {init_sha[:12]}...); use a new --out"
        )
    return st


def _pretrain(cfg: PretrainConfig, progress: bool) -> Path:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console()
    if cfg.infra.threads:
        torch.set_num_threads(cfg.infra.threads)
    dev = resolve_device(cfg.infra.device)  # an unusable device fails before the demonstrations are collected
    out = Path(cfg.out)  # made and checked writable by pretrain()
    init_dir = resolve_checkpoint(cfg.init) if cfg.init else None  # resolved once: loaded, hashed and recorded alike
    if init_dir is not None and not (init_dir / WEIGHTS).is_file():
        raise FileNotFoundError(f"init checkpoint {cfg.init!r} ({init_dir}) has no {WEIGHTS}")
    init_sha = sha256_file(init_dir / WEIGHTS) if init_dir is not None else ""  # which weights, not only which path
    state_path = out / "pretrain_state.pt"
    st = resume_state(cfg, state_path, init_dir, init_sha, dev)  # before any collection, as the checks below
    check_dagger_data(cfg)  # before any collection: a wrong file fails now, not after an hour
    check_acting_policies(cfg)
    t0 = time.perf_counter()
    demos = collect_demos(cfg, out / "demos.npz", progress)
    console.print(
        f"demonstrations: {len(demos['lengths'])} successful of {int(demos['tried'])} episodes, "
        f"{int(demos['lengths'].sum())} frames ({time.perf_counter() - t0:.0f} s)"
    )
    demos["episode_recovery"] = np.zeros(len(demos["lengths"]), dtype=bool)
    rollout_success: dict[str, float] = {}
    if cfg.recovery.recovery_episodes_per_task:
        rec = collect_demos(
            cfg,
            out / "recovery.npz",
            progress,
            collect_recovery_job,
            cfg.recovery.recovery_episodes_per_task,
            "collecting recovery demonstrations",
        )
        console.print(
            f"recovery demonstrations: {len(rec['lengths'])} finished by the expert of {int(rec['tried'])} "
            f"episodes, {int(rec['lengths'].sum())} frames ({time.perf_counter() - t0:.0f} s)"
        )
        demos = merge_demos(demos, rec)
    if cfg.dagger.dagger_episodes_per_task:
        dag = collect_demos(
            cfg,
            out / "dagger.npz",
            progress,
            collect_dagger_job,
            cfg.dagger.dagger_episodes_per_task,
            "collecting DAgger labels",
        )
        console.print(
            f"DAgger: {len(dag['lengths'])} policy episodes, {int(dag['lengths'].sum())} states labelled with the "
            f"expert's chunk ({time.perf_counter() - t0:.0f} s)"
        )
        if "episode_success" in dag and len(dag["lengths"]):
            rollout_success = policy_rollout_success(dag, cfg.tasks)
            console.print(
                f"DAgger rollouts of {cfg.dagger.dagger_policy or cfg.init} (specific instruction) succeeded: "
                + ", ".join(f"{t} {100 * v:.0f} %" for t, v in rollout_success.items())
                + f"; mean {100 * np.mean(list(rollout_success.values())):.1f} %"
            )
        demos = merge_demos(demos, dag, "episode_dagger")
    self_success: dict[str, float] = {}
    if cfg.self_imitation.self_episodes_per_task:
        slf = collect_demos(
            cfg,
            out / "self.npz",
            progress,
            collect_self_job,
            cfg.self_imitation.self_episodes_per_task,
            "collecting self-imitation rollouts",
        )
        self_success = policy_rollout_success(slf, cfg.tasks)
        console.print(
            f"self-imitation: {len(slf['lengths'])} successful of {int(slf['tried'])} rollouts of "
            f"{cfg.self_imitation.self_policy or cfg.init} (hybrid sampler, nu {cfg.self_imitation.self_noise}), {int(slf['lengths'].sum())} frames "
            f"({time.perf_counter() - t0:.0f} s); "
            + ", ".join(f"{t} {100 * v:.0f} %" for t, v in self_success.items())
            + f"; mean {100 * np.mean(list(self_success.values())):.1f} %"
        )
        demos = merge_demos(demos, slf, "episode_self")
    for (
        f
    ) in cfg.dagger.dagger_data:  # DAgger's aggregation: the states earlier rounds' policies visited, with their labels
        with np.load(f, allow_pickle=False) as z:
            earlier = {k: z[k] for k in z.files}
        demos = merge_demos(demos, earlier, "episode_dagger")
        console.print(f"DAgger frames from {f}: {int(earlier['lengths'].sum())}")
    if cfg.sloppy.sloppy_episodes_per_task:
        slop = collect_demos(
            cfg,
            out / "sloppy.npz",
            progress,
            _collect_job,
            cfg.sloppy.sloppy_episodes_per_task,
            "collecting sloppy demonstrations",
            extra=(True,),
        )
        console.print(
            f"sloppy demonstrations: {len(slop['lengths'])} episodes (failures kept), "
            f"{int(slop['lengths'].sum())} frames ({time.perf_counter() - t0:.0f} s)"
        )
        demos = merge_demos(demos, slop, "episode_sloppy")
    ds = ChunkDataset(demos, cfg.vla.chunk_horizon)
    torch.manual_seed(cfg.seed)
    if init_dir is not None:
        policy = load_policy(init_dir)
        if policy.cfg.chunk_horizon != cfg.vla.chunk_horizon:
            raise ValueError(
                f"init checkpoint {cfg.init!r} has chunk_horizon {policy.cfg.chunk_horizon}; this run asks "
                f"for {cfg.vla.chunk_horizon}"
            )
        if policy.cfg.image_size != cfg.vla.image_size:
            policy = at_resolution(policy, cfg.vla.image_size)
        console.print(f"starting from {cfg.init}")
    else:
        policy = BuiltinVLA(
            BuiltinVLAConfig(chunk_horizon=cfg.vla.chunk_horizon, image_size=cfg.vla.image_size, suite=cfg.suite)
        )
    policy.cfg = replace(policy.cfg, suite=cfg.suite)  # a fine-tuned base acts in the suite it was tuned on
    policy = policy.to(dev)
    policy.set_mode("pretrain-language" if cfg.bc.train_language_lora else "pretrain")
    params = policy.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=cfg.bc.lr, betas=(0.9, 0.95), weight_decay=cfg.bc.weight_decay)
    sched = lambda s: (
        min(1.0, (s + 1) / cfg.bc.warmup)
        * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s, cfg.bc.steps) / cfg.bc.steps)))
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    step, history = 0, []
    if st is not None:
        policy.load_state_dict(st["policy"], strict=False)
        opt.load_state_dict(st["optimizer"])
        gen.set_state(st["generator"])
        step, history = st["step"], st["history"]
        console.print(f"resuming pretraining at step {step}")
    pools = [pretrain_instructions(t, cfg.labels.instruction_pool) for t in cfg.tasks]
    specific = [TASKS[t].instructions["specific"] for t in cfg.tasks]
    ext, wri, sta = (torch.from_numpy(demos[k]) for k in ("external", "wrist", "state"))
    with Progress(
        TextColumn("pretrain"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} loss {task.fields[loss]:.4f}"),
        TimeRemainingColumn(),
        disable=not progress,
    ) as bar:
        tid = bar.add_task("pretrain", total=cfg.bc.steps, completed=step, loss=float("nan"))
        running = None
        while step < cfg.bc.steps:
            idx = sample_frames(ds, cfg.bc.batch_size, cfg.dagger.dagger_share, gen)
            prompt_pick = torch.randint(0, 10_000, (cfg.bc.batch_size,), generator=gen).numpy()
            use_specific = (torch.rand(cfg.bc.batch_size, generator=gen) < cfg.labels.specific_share).numpy()
            prompts = batch_prompts(ds, idx, prompt_pick, use_specific, pools, specific)
            images = {
                "external": _shift(ext[idx], cfg.bc.augment_shift, gen),
                "wrist": _shift(wri[idx], cfg.bc.augment_shift, gen),
            }
            actions = torch.from_numpy(ds.chunk(idx)).repeat(cfg.bc.flow_samples, 1, 1)
            noise = torch.randn(actions.shape, generator=gen)
            t = sample_distill_time(actions.shape[0], gen)
            for g in opt.param_groups:
                g["lr"] = cfg.bc.lr * sched(step)
            images, state, actions, noise, t = to_device(images, sta[idx], actions, noise, t, device=dev)
            with autocast(dev):
                prefix = policy.encode_prefix(policy.encode_vision(images), state, prompts)
                if cfg.bc.flow_samples > 1:
                    prefix = prefix.repeat(cfg.bc.flow_samples)
                loss = distillation_loss(lambda x, tt: policy.velocity(prefix, x, tt), actions, noise, t).mean()  # fp32
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"non-finite pretraining loss at step {step}; last checkpoint kept in {state_path}"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            step += 1
            running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
            if step % 25 == 0 or step == cfg.bc.steps:
                history.append((step, running))
            bar.update(tid, completed=step, loss=running)
            if step % cfg.bc.checkpoint_every == 0 or step == cfg.bc.steps:
                tmp = state_path.with_name(state_path.name + ".tmp")
                torch.save(
                    {
                        "policy": policy_state(policy),
                        "optimizer": opt.state_dict(),
                        "generator": gen.get_state(),
                        "step": step,
                        "history": history,
                        "config": asdict(cfg),
                        "init_sha256": init_sha,
                    },
                    tmp,
                )
                os.replace(tmp, state_path)
    meta = {
        "kind": "base",
        "pretrain_config": asdict(cfg),
        "seed": cfg.seed,
        "loss_history": history,
        "frames": ds.n,
        "recovery_frames": int(ds.frame_recovery.sum()),
        "sloppy_frames": int(ds.frame_sloppy.sum()),
        "dagger_frames": int(ds.frame_dagger.sum()),
        "dagger_policy_rollout_success": rollout_success,  # the DAgger policy's (not this base's), on dagger_seed's layouts
        "dagger_policy": cfg.dagger.dagger_policy or cfg.init if cfg.dagger.dagger_episodes_per_task else "",
        "self_frames": int(ds.frame_self.sum()),
        "self_policy_rollout_success": self_success,  # the exploring policy's, on self_seed's layouts
        "self_policy": cfg.self_imitation.self_policy or cfg.init if cfg.self_imitation.self_episodes_per_task else "",
    }
    if cfg.init:  # keep the lineage: the metadata of the base this run started from
        meta["init_meta"] = read_metadata(init_dir)
    base = save_policy(out / "base", policy, meta)
    console.print(f"base checkpoint: {base} (final loss {history[-1][1]:.4f}, {time.perf_counter() - t0:.0f} s)")
    return base
