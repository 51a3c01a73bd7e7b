"""Trainer configuration: one frozen dataclass of frozen, typed groups (rollouts, the RL step, the critic, distillation,
the step size, infrastructure, diagnostics), named presets, any field overridable from the CLI."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from typing import Annotated, Literal, get_args

import tyro

from mosar.configs import check_at_least, check_choices, check_positive, field_groups, flatten, groups_of, override
from mosar.constants import PAPER_ROBOLAB
from mosar.envs.scenes import TRAINING_TASKS
from mosar.envs.suite import check_tasks, get_suite, train_prompts
from mosar.method.gate import GateConfig, tau_lo_from_budget
from mosar.method.methods import METHODS as METHOD_CLASSES
from mosar.method.methods import TrainingMethod, method_of
from mosar.rl.rewards import check_grasp_bonus

Method = Literal["mosar", "ppo", "grpo", "opsd-s", "opsd-m"]
Ablation = Literal["none", "shared-optimizer", "no-task-weights", "no-rl"]
METHODS: tuple[str, ...] = get_args(Method)
ABLATIONS: tuple[str, ...] = get_args(Ablation)
POSTTRAINED_GROUPS = ("language_lora", "prefix", "expert")  # policy groups that freeze / rl_freeze may name
_P = PAPER_ROBOLAB


@dataclass(frozen=True)
class RolloutConfig:
    """Rollouts: how many envs run which prompts, for how long, under which sampler."""

    envs_per_task: int = 32
    """envs per training task, one episode each per rollout wave"""
    teacher_envs_per_task: int = 16
    """MOSAR: envs per task under the teacher prompt (the rest split among the students by student_env_split)"""
    student_env_split: tuple[int, ...] = (6, 5, 5)
    """envs per student prompt (M entries; teacher envs + these = envs_per_task)"""
    num_student_prompts: int = 3
    """M: student prompts per task"""
    rollouts_per_state: int = 1
    """k envs of a task share one initial state (layout and reset); group advantages use grpo_group_size"""
    rollout_waves: int = 1
    """rollout waves per iteration: the update sees rollout_waves x envs episodes (each wave its own prompt plan)"""
    episode_chunks: int = 30
    """L: chunks per episode (time limit = L x H control steps)"""
    num_denoise_steps: int = _P.num_denoise_steps
    """N: Euler / SDE denoising steps per chunk"""
    stochastic_window: int = _P.stochastic_window
    """J: the stochastic step is drawn among the first J of the N steps (App. B.3)"""
    noise_level: float = _P.noise_level
    """nu: noise level of the SDE step (Eq. A2)"""
    rollout_sampler: Literal["hybrid", "euler"] = "hybrid"
    """the rollouts' sampler: hybrid (ODE-SDE, App. B.3) | euler (the deterministic chunk the evaluation runs, x_1
    the only randomness; needs rl_objective flow, whose ratio needs no denoising-step density)"""
    noisy_chunks: int = 0
    """m: chunks of each episode, drawn per episode, that take the sampler's stochastic step; the rest are the
    deterministic Euler chunk (Eq. A1) and the RL step credits only the m (not in the paper); 0: every chunk, the
    paper's"""
    shared_noise: bool = False
    """a group's rollouts of one initial state (grpo_group_size with group advantages, else rollouts_per_state >= 2)
    draw the same x_1 at every chunk (common random numbers: their outcomes part by the sampler's stochastic steps
    alone, which the RL step credits; not in the paper)"""
    rl_prompts: Literal["train", "teacher", "mixed", "dealt"] = "train"
    """PPO / GRPO prompts: train (one of the task's ten per iteration, App. A.5) | teacher | mixed (every training
    prompt on an equal share of each wave's groups of one initial state, a fresh deal each wave; not in the paper) |
    dealt (the same over the iteration's groups, one deal over all its waves: where a wave holds fewer groups than
    prompts, the iteration still spreads its groups over them evenly; not in the paper)"""

    def __post_init__(self) -> None:
        check_choices(self)
        check_at_least(self, ("envs_per_task", "episode_chunks", "num_denoise_steps", "rollout_waves"))
        check_positive(self, ("noise_level",))
        if not 1 <= self.stochastic_window <= self.num_denoise_steps:
            raise ValueError(
                f"stochastic_window must be in [1, N={self.num_denoise_steps}], got {self.stochastic_window}"
            )
        if self.rollouts_per_state < 1 or self.envs_per_task % self.rollouts_per_state:
            raise ValueError(
                f"rollouts_per_state {self.rollouts_per_state} must be >= 1 and divide envs_per_task {self.envs_per_task}"
            )
        if not 0 <= self.noisy_chunks <= self.episode_chunks:
            raise ValueError(
                f"noisy_chunks must be in [0, episode_chunks={self.episode_chunks}], got {self.noisy_chunks}"
            )


@dataclass(frozen=True)
class RLConfig:
    """The RL step (App. B.3; GRPO's App. A.5): epochs, the clipped ratio and its likelihood, advantages, reward."""

    epochs: int = 16
    """E: epochs over the batch per iteration"""
    num_minibatches: int = 2
    """per epoch (|B~| = |B| / 2 in Table A1)"""
    clip_eps: float = _P.clip_eps
    """PPO ratio clip epsilon (Eq. A4)"""
    dual_clip: float = _P.dual_clip
    """dual-clip constant c_d for negative advantages (Eq. A4)"""
    gamma: float = _P.gamma
    """discount (GAE)"""
    gae_lambda: float = _P.gae_lambda
    """GAE lambda"""
    alpha_s: float = _P.alpha_s
    """alpha_S: scale of the student samples' RL advantages (Eq. 10)"""
    rl_freeze: tuple[str, ...] = ()
    """groups the RL step leaves alone (its AdamW omits them); distillation still trains them"""
    rl_anchor: float = 0.0
    """beta of a KL term to the frozen base in the RL step (0: the paper's RL step, none; not in Table A1)"""
    anchor_prompt: Literal["own", "teacher"] = "own"
    """rl_anchor's prompt: own (each sample's) | teacher (the task's specific instruction)"""
    anchor_scope: Literal["all", "expert"] = "all"
    """what rl_anchor's gradient reaches: all (every RL-trained group) | expert (the action expert only; the language pathway stays free)"""
    grpo_group_size: int = _P.grpo_group_size
    """GRPO: rollouts per initial state whose successes are standardised together (App. A.5)"""
    rl_advantage: Literal["gae", "group"] = "gae"
    """MOSAR's RL step on gae (App. B.3, value head) | group (GRPO's group advantages, App. A.5; not in the paper)"""
    drop_uniform_groups: bool = False
    """the actor loss skips groups of k whose episodes all succeeded or all failed"""
    grasp_bonus: float = 0.0
    """RL score of a failure that held a picked object (0: the paper's binary success; mosar.rl.rewards)"""
    logp_steps: Literal["all", "executed"] = "all"
    """the RL ratio's log-prob over all H chunk steps (Eq. A3) | executed (the steps run before re-planning)"""
    rl_objective: Literal["chain", "flow"] = "chain"
    """the RL ratio's likelihood: chain (the stochastic denoising step's Gaussian density, Eq. A3, the paper's) |
    flow (FPO: the flow-matching loss of the executed chunk at fixed draws, log rho = l_old - l_theta; McAllister et
    al. 2025, not in the paper; mosar.rl.fpo)"""
    flow_draws: int = 4
    """rl_objective flow: (t, eps) draws of each sample's flow-matching loss estimate"""
    flow_loss: Literal["sum", "mean"] = "sum"
    """rl_objective flow: the loss over the chunk's entries: sum (FPO's squared norm; the PPO clip bounds the ratio) |
    mean (Eq. 2's scale: the log ratio hD times smaller, the clip all but inert)"""
    actor_weighting: Literal["sample", "episode"] = "sample"
    """the actor loss's mean: sample (over every sample of the batch, the paper's) | episode (GRPO's per-episode mean:
    each episode the same total weight, a failure that runs to the time limit no heavier than a short success)"""
    actor_advantages: Literal["signed", "positive"] = "signed"
    """the actor's advantages: signed (the paper's) | positive (max(A, 0): better-than-baseline samples pull, the
    others are not pushed away; not in the paper)"""

    def __post_init__(self) -> None:
        check_choices(self)
        check_at_least(self, ("epochs", "num_minibatches", "flow_draws"))
        for g in self.rl_freeze:
            if g not in POSTTRAINED_GROUPS:
                raise ValueError(
                    f"cannot keep out of the RL step {g!r}; post-trained groups: {', '.join(POSTTRAINED_GROUPS)}"
                )
        if not (self.rl_anchor >= 0 and math.isfinite(self.rl_anchor)):
            raise ValueError(f"rl_anchor must be a finite number >= 0, got {self.rl_anchor}")
        if self.rl_anchor == 0 and (self.anchor_prompt, self.anchor_scope) != ("own", "all"):
            raise ValueError(
                f"anchor_prompt {self.anchor_prompt!r} / anchor_scope {self.anchor_scope!r} shape the RL anchor,"
                " which rl_anchor 0 turns off: set rl_anchor > 0 or drop them"
            )
        check_grasp_bonus(self.grasp_bonus)


@dataclass(frozen=True)
class CriticConfig:
    """The value head: its loss in the RL step, its warm-up, and its fit to each batch's returns (mosar.rl.critic)."""

    value_clip: float = _P.value_clip
    """value-loss clip (App. B.3)"""
    value_lr: float = _P.value_lr
    """AdamW rate of the value head"""
    value_loss_coef: float = _P.value_loss_coef
    """weight of the value loss in the RL step"""
    value_detach: bool = False
    """the value loss trains the value head only, not the shared prefix / LoRA"""
    value_warmup: int = 0
    """first iterations in which the RL step trains the value loss only (no actor term)"""
    value_fit_steps: int = 0
    """after each update, this many Adam steps (a fresh state, rate value_fit_lr) fit the value head alone to the batch's
    Monte-Carlo discounted returns on its prefix features (mosar.rl.critic): the next iteration's GAE uses a critic fitted
    to every batch so far; 0: the PPO value loss alone (the paper's). Logs value_mc_explained_variance, the critic's
    fit to each batch's returns before it saw it (not in the paper)"""
    value_fit_lr: float = 1e-3
    """value_fit_steps' Adam rate"""
    value_crossfit: bool = False
    """GAE's values from the value head fitted (value_fit_steps, from its current weights) on this batch's own
    Monte-Carlo returns, each half of the batch's groups of rollouts valued by the fit on the other half (cross-fitting:
    no episode's value has seen its return), instead of the rollouts' critic, which has not seen this batch's prompts;
    the head itself is left as it was (needs value_fit_steps and rollouts_per_state >= 2; not in the paper)"""

    def __post_init__(self) -> None:
        check_positive(self, ("value_lr", "value_fit_lr"))
        check_at_least(self, ("value_warmup", "value_fit_steps"), low=0)


@dataclass(frozen=True)
class DistillConfig:
    """On-policy self-distillation (Eq. 1-2): the loss, its rate, and who relabels under which teacher prompt."""

    distill_loss: Literal["flow", "velocity"] = "flow"
    """flow (Eq. 2: flow matching toward the teacher's chunk) | velocity (the per-step KL it stands in for)"""
    distill_lr_scale: float = _P.distill_lr_scale
    """eta_D = 0.55 c_i eta_0"""
    teacher: Literal["auto", "frozen", "current", "ratchet", "ema"] = "auto"
    """who relabels: auto (the paper's: the frozen base for OPSD-S / OPSD-M, the current policy for MOSAR) | frozen | current | ratchet (a snapshot replaced only by a policy confirmed better under the teacher prompt; MOSAR) | ema (an average of the policy)"""
    teacher_ema_tau: float = 0.9
    """teacher ema: theta_T <- tau theta_T + (1 - tau) theta after every iteration"""
    teacher_selection: Literal["fixed", "auto"] = "fixed"
    """MOSAR's teacher prompt: fixed (the task's specific instruction) | auto (chosen from rollouts)"""
    teacher_candidates: str = "training"
    """auto: training (the task's 10 training prompts) | training+table-a4 | FILE.yaml"""
    teacher_explore_iterations: int = 3
    """auto: iterations in which every env rolls out a candidate, before the first choice"""

    def __post_init__(self) -> None:
        check_choices(self)
        if not 0.0 <= self.teacher_ema_tau < 1.0:
            raise ValueError(f"teacher_ema_tau must be in [0, 1), got {self.teacher_ema_tau}")


@dataclass(frozen=True)
class StepSizeConfig:
    """Step sizes: the rates, the cosine schedule, the step-size controller (App. A.3) and the per-update drift cap."""

    eta_0: float = _P.eta_0
    """base RL step size"""
    baseline_lr: float = _P.baseline_lr
    """PPO / GRPO / OPSD: one AdamW, cosine from this rate over the run's iterations"""
    cosine_iterations: int = _P.cosine_iterations
    """iterations of the cosine step-size schedule c_i (App. A.3)"""
    cosine_floor: float = _P.cosine_floor
    """floor of the cosine schedule c_i"""
    controller: Literal["clip", "drift"] = "clip"
    """step-size controller signal: clip (App. A.3, f* below) | drift (action drift, drift_target)"""
    clip_fraction_target: float = _P.clip_fraction_target
    """f*: the clip fraction the step-size controller aims at (App. A.3)"""
    drift_target: float = 1e-4
    """controller == drift: target mean squared change of the Euler chunk per iteration"""
    controller_max_factor: float = _P.controller_max_factor
    """largest factor the controller changes s by in one iteration"""
    scale_min: float = _P.scale_min
    """lower bound of the controller's scale s"""
    scale_max: float = _P.scale_max
    """upper bound of the controller's scale s"""
    baseline_controller: bool = False
    """PPO / GRPO: their step size scaled by the step-size controller (controller, drift_target)"""
    drift_cap: float = 0.0
    """a trust region on each update (not in the paper): where the probe's drift of the Euler chunk after the
    iteration's update exceeds drift_cap, the update of every trained group but the value head is scaled back, by
    sqrt(cap / drift) up to 3 times, before the next rollouts; the controller bounds the drift's mean, this each
    step, and the drift controller reads the update's drift before the cap (0: none; needs probe_per_cell)"""
    max_grad_norm: float = _P.adamw.max_grad_norm
    """gradient clipping (total L2 norm) of every step (App. A.3)"""

    def __post_init__(self) -> None:
        check_choices(self)
        check_positive(self, ("eta_0", "baseline_lr", "drift_target"))
        if self.drift_cap < 0:
            raise ValueError(f"drift_cap must be >= 0 (0: none), got {self.drift_cap}")


@dataclass(frozen=True)
class InfraConfig:
    """Where it runs: env workers and backend, torch threads and device, TensorBoard."""

    workers: int = 0
    """env worker processes (0: one per core)"""
    device: str = "cpu"
    """auto | cpu | cuda[:i] for the policy (bf16 autocast on CUDA; log-probs and losses in fp32)"""
    threads: int = 0
    """torch threads (0: default)"""
    env_backend: Literal["subproc", "ray"] = "subproc"
    """subproc (worker processes on this machine) | ray (Ray actors, [ray] extra)"""
    ray_address: str = "local"
    """env_backend == ray: local (a private Ray here) | auto (a running cluster) | HOST:PORT"""
    tensorboard: bool = True
    """write TensorBoard event files beside metrics.jsonl"""

    def __post_init__(self) -> None:
        check_choices(self)
        for name in ("workers", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: one per core / torch's default), got {getattr(self, name)}")


@dataclass(frozen=True)
class DiagnosticsConfig:
    """Checks that run beside training: advantage controls, the drift probe, the on-policy ratio check."""

    advantage_control: Literal["none", "negate", "random", "shuffle", "constant"] = "none"
    """diagnostics, the actor advantages replaced (must not help): none | negate | random | shuffle (GRPO: each
    group's advantages permuted among its episodes) | constant (1 on every sample the actor learns from: the update
    regresses the policy onto its own chunks, what the step does without any credit)"""
    probe_per_cell: int = 8
    """drift probe: stored observations per task x condition (0: off)"""
    ratio_tolerance: float = 1e-3
    """first-minibatch check |rho - 1|"""

    def __post_init__(self) -> None:
        check_choices(self)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``mosar train``; Table A1 names in the comments. The run's own fields, then its groups (``cfg.rl.
    clip_eps``); on the command line every field keeps its own flag (``--clip-eps``) and ``--help`` lists them by
    group."""

    method: Method = "mosar"
    """mosar | ppo | grpo | opsd-s | opsd-m"""
    ablation: Ablation = "none"
    """MOSAR only: none | shared-optimizer | no-task-weights | no-rl"""
    checkpoint: str = "base"
    """base policy to post-train: a packaged base's name (`mosar bases`: base, base-v9a, base-v4) or a run or policy
    directory"""
    out: str = "runs/mosar"
    """run directory (logs, TensorBoard, checkpoints)"""
    resume: bool = False
    """continue from out/ if it holds a checkpoint"""
    seed: int = 0
    """training seed (layouts, prompts, sampler noise)"""
    iterations: int = 20
    """training iterations (each: rollouts, the RL and distillation updates of Alg. 1)"""
    env_suite: str = "tabletop"
    """the benchmark: tabletop (the built-in MuJoCo suite) | package.module:factory (docs/envs.md)"""
    tasks: tuple[str, ...] = TRAINING_TASKS
    """K training tasks"""
    gate: GateConfig = _P.gate
    """the task-weight gate (Eq. 6-8: EMA of the success rates, tau_lo / tau_hi, the brake)"""
    freeze: tuple[str, ...] = ()
    """policy parameter groups kept frozen in post-training (e.g. prefix: the VLM body, LoRA only)"""
    rollout: Annotated[RolloutConfig, tyro.conf.OmitArgPrefixes] = RolloutConfig()
    rl: Annotated[RLConfig, tyro.conf.OmitArgPrefixes] = RLConfig()
    critic: Annotated[CriticConfig, tyro.conf.OmitArgPrefixes] = CriticConfig()
    distill: Annotated[DistillConfig, tyro.conf.OmitArgPrefixes] = DistillConfig()
    step: Annotated[StepSizeConfig, tyro.conf.OmitArgPrefixes] = StepSizeConfig()
    infra: Annotated[InfraConfig, tyro.conf.OmitArgPrefixes] = InfraConfig()
    diagnostics: Annotated[DiagnosticsConfig, tyro.conf.OmitArgPrefixes] = DiagnosticsConfig()

    def override(self, **changes) -> TrainConfig:
        """This configuration with ``changes`` made, each named by its field alone wherever it lives
        (``cfg.override(iterations=3, clip_eps=0.1, drift_cap=3e-4)``); every check runs once, on the result."""
        return override(self, GROUPS, **changes)

    def check_rl_objective(self) -> None:
        """rl_objective / flow_draws / rollout_sampler: the combinations that make sense."""
        rl, ro = self.rl, self.rollout
        if rl.rl_objective == "flow" and not self.uses_rl:
            raise ValueError(f"rl_objective 'flow' is the RL step's ratio, which {self.method!r} does not take")
        if rl.flow_loss != "sum" and rl.rl_objective != "flow":
            raise ValueError(f"flow_loss {rl.flow_loss!r} shapes rl_objective 'flow', not {rl.rl_objective!r}")
        if rl.actor_weighting != "sample" and not self.uses_rl:
            raise ValueError(
                f"actor_weighting {rl.actor_weighting!r} shapes the RL step, which {self.method!r} does not take"
            )
        if rl.actor_advantages != "signed" and not self.uses_rl:
            raise ValueError(
                f"actor_advantages {rl.actor_advantages!r} shapes the RL step, which {self.method!r} does not take"
            )
        if rl.flow_draws != RLConfig.flow_draws and rl.rl_objective != "flow":
            raise ValueError(f"flow_draws {rl.flow_draws} shapes rl_objective 'flow', not {rl.rl_objective!r}")
        if (
            rl.rl_objective == "flow"
            and rl.flow_loss == "mean"
            and self.uses_controller
            and self.step.controller == "clip"
        ):
            raise ValueError(
                "flow_loss 'mean' makes the log ratio hD times smaller, so the clip fraction the step-size controller"
                " 'clip' reads stays ~0 and s climbs to scale_max: use controller 'drift' or flow_loss 'sum'"
            )
        if ro.rollout_sampler == "euler":
            if rl.rl_objective != "flow":
                raise ValueError(
                    "rollout_sampler 'euler' takes no stochastic denoising step, whose density rl_objective"
                    f" {rl.rl_objective!r} needs: use rl_objective 'flow'"
                )
            if ro.shared_noise or ro.noisy_chunks:
                raise ValueError(
                    "rollout_sampler 'euler' makes x_1 the rollouts' only randomness: shared_noise would make a"
                    " group's rollouts identical and noisy_chunks has no stochastic step to place; drop them"
                )

    def check_policy_groups(self) -> None:
        """freeze / rl_freeze name post-trained groups and leave the RL step something to train."""
        for g in self.freeze:
            if g not in POSTTRAINED_GROUPS:
                raise ValueError(f"cannot freeze {g!r}; post-trained groups: {', '.join(POSTTRAINED_GROUPS)}")
        if self.uses_rl and set(POSTTRAINED_GROUPS) <= set(self.freeze) | set(self.rl.rl_freeze):
            raise ValueError(
                f"freeze {self.freeze} + rl_freeze {self.rl.rl_freeze} leave the RL step no policy parameter to train"
            )

    def check_teacher(self) -> None:
        """The distillation teacher's options against the method, the run's length and its tasks."""
        d = self.distill
        if d.teacher != "auto" and not self.uses_distillation:
            raise ValueError(
                f"teacher {d.teacher!r} applies to the distilling methods (opsd-s, opsd-m, mosar), not {self.method!r}"
            )
        if d.teacher_selection == "auto" and self.rl.rl_advantage == "group":  # exploration deals prompts env by env
            raise ValueError(
                "teacher_selection 'auto' explores one candidate per env, which would mix prompts within a group of "
                "rl_advantage 'group': use one of them"
            )
        if d.teacher_selection == "auto":
            if d.teacher_explore_iterations < 1 or d.teacher_explore_iterations >= self.iterations:
                raise ValueError(
                    f"teacher_explore_iterations must be in [1, iterations - 1], got {d.teacher_explore_iterations}"
                )
            if d.teacher_candidates not in ("training", "training+table-a4"):
                # startup: protocols load MuJoCo; a candidates file is rare
                from mosar.eval.protocols import load_prompt_file  # startup

                missing = set(self.tasks) - set(load_prompt_file(d.teacher_candidates))
                if missing:
                    raise ValueError(
                        f"teacher candidates file {d.teacher_candidates!r} has no prompts for {sorted(missing)}"
                    )

    def check_rl_step(self) -> None:
        """The RL step's options (groups, reward, exploration, anchor, controls) against the method."""
        rl, ro, cr = self.rl, self.rollout, self.critic
        if rl.rl_anchor > 0 and not self.uses_rl:
            raise ValueError(
                f"rl_anchor {rl.rl_anchor} weighs a term of the RL step, which {self.training_method.label} does not take"
            )
        if self.diagnostics.advantage_control == "shuffle" and not self.group_advantages:
            raise ValueError(
                f"advantage_control 'shuffle' permutes GRPO's group advantages; method {self.method!r} has none "
                f"(use 'random'{self.training_method.shuffle_hint})"
            )
        if self.group_advantages and ro.rollouts_per_state != 1:
            raise ValueError("group advantages group the rollouts by grpo_group_size; leave rollouts_per_state at 1")
        if rl.drop_uniform_groups and not self.group_advantages and ro.rollouts_per_state < 2:
            raise ValueError("drop_uniform_groups needs groups: set rollouts_per_state >= 2")
        if rl.drop_uniform_groups and not self.uses_rl:
            raise ValueError(f"drop_uniform_groups shapes the RL step, which {self.method!r} does not take")
        if ro.noisy_chunks and not self.uses_rl:
            raise ValueError(f"noisy_chunks shapes the RL step's exploration, which {self.method!r} does not take")
        if ro.shared_noise and (not self.uses_rl or self.group_size < 2):
            raise ValueError(
                "shared_noise shares x_1 within a group of rollouts of one initial state: it needs an RL method with"
                f" groups (grpo_group_size, or rollouts_per_state >= 2); got method {self.method!r}, groups of {self.group_size}"
            )
        self.check_rl_objective()
        if rl.grasp_bonus and not self.uses_rl:
            raise ValueError(f"grasp_bonus shapes the RL step's reward, which {self.method!r} does not take")
        if cr.value_warmup and not self.uses_value:
            raise ValueError(
                f"value_warmup {cr.value_warmup} needs a method with a value head (ppo, mosar with rl_advantage gae)"
            )
        if cr.value_crossfit and (not cr.value_fit_steps or self.group_size < 2):
            raise ValueError(
                f"value_crossfit needs value_fit_steps > 0 (got {cr.value_fit_steps}) and groups of rollouts of one"
                f" initial state to split (rollouts_per_state >= 2, got {self.group_size})"
            )
        if self.step.drift_cap and not self.diagnostics.probe_per_cell:
            raise ValueError(f"drift_cap {self.step.drift_cap} needs the probe (probe_per_cell > 0)")
        if cr.value_fit_steps and not self.uses_value:
            raise ValueError(
                f"value_fit_steps {cr.value_fit_steps} needs a method with a value head (ppo, mosar with rl_advantage"
                " gae)"
            )
        if self.group_advantages and rl.grpo_group_size < 2:  # a group of one has advantage 0: no actor signal at all
            raise ValueError(
                f"grpo_group_size {rl.grpo_group_size} must be >= 2 (a group's advantages are standardised within it)"
            )
        if self.group_advantages and ro.envs_per_task % rl.grpo_group_size:
            raise ValueError(f"grpo groups of {rl.grpo_group_size} must divide envs_per_task {ro.envs_per_task}")

    def __post_init__(self) -> None:
        """Each group checked its own fields when it was made; here, what spans groups and the method."""
        check_choices(self)
        check_at_least(self, ("iterations",))
        self.check_policy_groups()
        self.training_method.validate()  # the options this method does not take (mosar.method.methods)
        if not self.tasks:
            raise ValueError("tasks is empty: train on at least one task")
        suite = get_suite(self.env_suite)  # its catalogue only: no env starts here
        check_tasks(suite, self.tasks)
        if self.training_method.needs_prompt_pool:
            for t in self.tasks:
                train_prompts(suite, t)  # a training task needs its prompt pool
        self.check_teacher()
        self.check_rl_step()

    @cached_property
    def training_method(self) -> TrainingMethod:
        """The method object (mosar.method.methods) that supplies what this method runs; made once per config (the
        properties below, read in the rollout and update loops, ask it)."""
        return method_of(self)

    @property
    def uses_rl(self) -> bool:
        return self.training_method.uses_rl

    @property
    def uses_distillation(self) -> bool:
        return self.training_method.uses_distillation

    @property
    def frozen_teacher(self) -> bool:
        """Whether the teacher targets come from the frozen base rather than the current policy (sg[pi_theta],
        Eq. 1). The paper's OPSD baselines distill the frozen base; MOSAR, the current policy."""
        return self.uses_distillation and (
            self.distill.teacher == "frozen"
            or (self.distill.teacher == "auto" and self.training_method.auto_teacher_frozen)
        )

    @property
    def group_advantages(self) -> bool:
        """Whether the RL step's advantage is GRPO's group-standardised episode success (App. A.5) rather than GAE."""
        return self.training_method.group_advantages

    @property
    def group_size(self) -> int:
        """Envs of a task that share one initial state: GRPO's groups with group advantages, else rollouts_per_state."""
        return self.rl.grpo_group_size if self.group_advantages else self.rollout.rollouts_per_state

    @property
    def uses_controller(self) -> bool:
        """Whether the step-size controller sets s each iteration: MOSAR's RL step (App. A.3; not in the
        shared-optimizer ablation), PPO / GRPO with ``baseline_controller``."""
        return self.training_method.uses_controller

    @property
    def uses_value(self) -> bool:
        return self.uses_rl and not self.group_advantages

    def to_dict(self) -> dict:
        return asdict(self)


#: TrainConfig's groups by attribute name, read from its fields; every field name is unique across them
#: (``TrainConfig.override`` and ``flat_config`` route a field by its name alone; ``field_groups`` refuses a shared one).
GROUPS: dict[str, type] = groups_of(TrainConfig)
FIELD_GROUP: dict[str, str] = field_groups(GROUPS)

#: Table A1 as printed (4 B300 GPUs in the paper; far too slow on a CPU).
PAPER_ROBOLAB_TRAIN = TrainConfig()

#: Scaled for a 2-core CPU; every change from Table A1 is listed with the measurement behind it.
#: - 16 envs per task (teacher 8, students 3 + 3 + 2), 38 chunks of H = 8, 4 epochs x 2 minibatches. The packaged
#:   base executes 4 steps of each chunk before re-planning (its open_loop_steps; the paper's REALM runs use an
#:   open-loop horizon of 8 for H = 50), so 38 chunks cover the suite's 150-step episodes. Measured on base v4
#:   (same layouts, deterministic sampler): teacher prompts 45.0 -> 55.6 % (160 episodes), training prompts
#:   34.1 -> 45.6 % (320 episodes) from executing 4 instead of 8 steps; 2 steps gave 55.6 % on the teacher.
#:   8 episodes per condition give tau_lo = 0.15 by the App. A.2 rule (tau_lo_from_budget), tau_hi = 3 tau_lo.
#: - eta_0 = 2e-6 (Table A1: 2.5e-6), baselines at 2 eta_0 (the paper's 2 : 1). Measured (PPO, MustardInRightBin,
#:   32 envs): at 1e-5 rollout success fell 0.81 -> 0.34 in 6 iterations; at 2e-6 with random advantages it fell
#:   0.81 -> 0.12-0.31 in 10 iterations while true advantages kept it at 0.6-0.8 for 30 iterations.
#: - freeze = ("prefix",): the prefix transformer plays the VLM body, which Table A1 adapts by LoRA only. Measured
#:   (benchmarks/rl_drift.py, 8 PPO steps at 1e-5): trained in full it moves the deterministic Euler chunk by
#:   3.9e-3 (mean squared) while the PPO ratio's Gaussian mean moves 1.7e-5; LoRA + expert move it 2.7e-3 vs
#:   all groups' 7.6e-3.
#: - controller = "drift": the clip fraction was 0.000 in every iteration of every cpu run at these rates, so
#:   s <- s sqrt(f*/f) only ran s to its cap; the same rule on the measured drift of the Euler chunk (target 1e-4,
#:   an RMS change of 0.01 per iteration) keeps s inside (0.15, 2). controller = "clip" restores App. A.3.
#: - value_detach: the value loss trains the value head only (through the shared prefix it cost the base 6
#:   points on unseen prompts in 6 iterations, README).
CPU_TRAIN = TrainConfig().override(
    envs_per_task=16,
    teacher_envs_per_task=8,
    student_env_split=(3, 3, 2),
    episode_chunks=38,
    epochs=4,
    eta_0=2e-6,
    value_lr=1e-4,
    baseline_lr=4e-6,
    iterations=12,
    value_detach=True,
    freeze=("prefix",),
    controller="drift",
    drift_target=1e-4,
    gate=replace(_P.gate, tau_lo=tau_lo_from_budget(8), tau_hi=round(3 * tau_lo_from_budget(8), 2)),
)

#: Seconds per iteration, for tests.
SMOKE_TRAIN = CPU_TRAIN.override(
    tasks=("SauceBottlesCrate", "BowlStackingLeftOnRight"),
    envs_per_task=4,
    teacher_envs_per_task=2,
    student_env_split=(1, 1),
    num_student_prompts=2,
    episode_chunks=2,
    epochs=1,
    iterations=2,
    grpo_group_size=2,
    num_denoise_steps=4,
    stochastic_window=2,
    workers=0,
    tensorboard=False,
    teacher_explore_iterations=1,  # of 2: every run label builds at this size (mosar-auto-teacher explores first)
)

PRESETS = {"paper-robolab": PAPER_ROBOLAB_TRAIN, "cpu": CPU_TRAIN, "smoke": SMOKE_TRAIN}


def flat_config(saved: dict) -> dict:
    """A saved configuration (a run's config.json, a checkpoint's train_config) as one flat dict of today's field
    names: the groups' fields lifted to the top (runs written before the groups were flat already), and
    ``opsd_teacher`` (frozen | current, OPSD only) read as ``teacher`` (auto | frozen | current), its default
    ``frozen`` being what ``auto`` means for OPSD."""
    flat = flatten(saved, GROUPS)
    if "opsd_teacher" in flat:
        old = flat.pop("opsd_teacher")
        flat.setdefault("teacher", "auto" if old == "frozen" else old)
    return flat


#: every runnable configuration by name: label -> (TrainConfig.method, ablation, overrides). `mosar train
#: SIZE:LABEL` and `mosar study --methods LABEL` read this one table. The paper's methods and Table 7's ablations:
PAPER_LABELS = {
    "ppo": ("ppo", "none", {}),
    "grpo": ("grpo", "none", {}),
    "opsd-s": ("opsd-s", "none", {}),
    "opsd-m": ("opsd-m", "none", {}),
    "mosar": ("mosar", "none", {}),
    "mosar-shared-optimizer": ("mosar", "shared-optimizer", {}),
    "mosar-no-task-weights": ("mosar", "no-task-weights", {}),
    "mosar-no-rl": ("mosar", "no-rl", {}),
}
_TEACHER_ANCHOR = {"rl_anchor": 1.0, "anchor_prompt": "teacher"}  # the anchor chosen in results/anchor_selection/
#: variants outside the paper's tables (not in the study's --methods all)
VARIANT_LABELS = {
    "mosar-velocity": ("mosar", "none", {"distill_loss": "velocity"}),
    "mosar-velocity-no-rl": ("mosar", "no-rl", {"distill_loss": "velocity"}),
    "opsd-s-current": ("opsd-s", "none", {"teacher": "current"}),
    "mosar-frozen-teacher": ("mosar", "none", {"teacher": "frozen"}),
    "mosar-no-rl-frozen-teacher": ("mosar", "no-rl", {"teacher": "frozen"}),
    "mosar-scale-max-1": ("mosar", "none", {"scale_max": 1.0}),  # the controller's s capped at 1: eta_R <= eta_0
    "opsd-s-current-velocity": ("opsd-s", "none", {"teacher": "current", "distill_loss": "velocity"}),
    # the RL step anchored to the frozen base under the task's teacher prompt (beta 1; not in the paper)
    "mosar-anchor": ("mosar", "none", _TEACHER_ANCHOR),
    "ppo-anchor": ("ppo", "none", _TEACHER_ANCHOR),
    # the same, its gradient kept to the action expert: the language pathway left to distillation and RL
    "mosar-anchor-expert": ("mosar", "none", {**_TEACHER_ANCHOR, "anchor_scope": "expert"}),
    # and the RL step kept off the language LoRA too: RL trains the (anchored) expert, distillation the language pathway
    "mosar-rl-expert-anchor": (
        "mosar",
        "none",
        {**_TEACHER_ANCHOR, "anchor_scope": "expert", "rl_freeze": ("language_lora",)},
    ),
    # the teacher prompt chosen from the rollouts among the task's training prompts (--teacher-selection auto)
    "mosar-auto-teacher": ("mosar", "none", {"teacher_selection": "auto"}),
    # the RL step on GRPO's group advantages (8 rollouts of one initial state under one condition, no value head)
    "mosar-grpo": ("mosar", "none", {"rl_advantage": "group"}),
    # teachers that only move forward (issue 44): a snapshot replaced on a confirmed gain; an average of the policy
    "mosar-ratchet-teacher": ("mosar", "none", {"teacher": "ratchet"}),
    "mosar-ema-teacher": ("mosar", "none", {"teacher": "ema"}),
}


def climb_overrides(method: str, preset: TrainConfig) -> dict:
    """The milestone's RL setting (issue 43, ``results/ppo_milestone/fpo_critic/sauce``: PPO +11.4 on
    SauceBottlesCrate's training prompts in 10 iterations, t 4.02) inside a study method at a size preset.

    Carried as is: the RL step trains the action expert only (``rl_freeze`` language LoRA and prefix), its ratio is
    FPO's flow-matching-loss ratio (4 draws, mean over the chunk) over the executed steps of Euler rollouts, 2
    epochs, the drift controller (target 1e-4, s up to 10) and a drift cap of 3e-4 on every update; PPO and MOSAR a
    value head trained by the value loss only, warmed up for one iteration on the base's rollouts, fitted 1000
    steps on each batch and cross-fitted within groups of rollouts of one initial state; an RL rate of 6e-6 s.

    Scaled to the preset (computed from its own tasks and envs: ``--tasks`` / ``envs_per_task`` given later do not
    recompute it): ~256 episodes per update, rollout waves ``ceil(256 / (envs_per_task x tasks))`` up to 4 (``cpu``:
    4 waves of 16 envs on each of 4 tasks, 64 episodes of 8 initial states per task; the milestone: 2 waves of 128
    envs on one task); groups of 8 rollouts (``envs // 2`` where 8 does not divide the envs: 2 at ``smoke``); the
    probe 16 observations per task x condition (the milestone: 64 on one); PPO / GRPO prompts dealt evenly over the
    iteration's groups (``rl_prompts dealt``: at ``cpu`` 8 groups per task, 8 of the 10 prompts per iteration; the
    milestone's per-wave ``mixed`` gave each of them 3-4 of 32).

    MOSAR: eta_R = 6e-6 s (``eta_0`` 6e-6) and eta_D as in the preset (``distill_lr_scale`` times eta_0 / 6e-6), but
    its distillation also takes 2 epochs (``cpu:mosar``: 4), the drift cap scales it back with the RL step, the
    controller reads their joint drift, and a task's teacher and students each roll out 1 initial state per wave. GRPO
    has no critic (the milestone's PPO needed one: GRPO with this ratio from Euler rollouts lost 6-25 points,
    ``results/ppo_milestone/fpo_euler``). Each method's own part is its ``climb_fields`` (``mosar.method.methods``)."""
    envs = preset.rollout.envs_per_task
    group = 8 if envs % 8 == 0 else envs // 2
    waves = min(4, math.ceil(256 / (envs * len(preset.tasks))))
    common = dict(
        rl_freeze=("language_lora", "prefix"),
        rl_objective="flow",
        flow_draws=4,
        flow_loss="mean",
        rollout_sampler="euler",
        logp_steps="executed",
        epochs=2,
        controller="drift",
        drift_target=1e-4,
        scale_max=10.0,
        drift_cap=3e-4,
        probe_per_cell=16,
        rollout_waves=waves,
        grasp_bonus=0.0,
    )
    own = METHOD_CLASSES[method].climb_fields(preset, group) if method in METHOD_CLASSES else None
    if own is None:
        climbing = ", ".join(m for m, c in METHOD_CLASSES.items() if c.climb_fields(preset, group) is not None)
        raise ValueError(f"no climbing RL setting for method {method!r} ({climbing})")
    return common | own


#: the study's rows on the climbing RL (issue 43, part 4): label -> method; their overrides depend on the size
CLIMB_LABELS = {"ppo-climb": "ppo", "grpo-climb": "grpo", "mosar-climb": "mosar"}
RUN_LABELS = {**PAPER_LABELS, **VARIANT_LABELS, **{k: (m, "none", {}) for k, m in CLIMB_LABELS.items()}}


def train_preset(name: str) -> TrainConfig:
    """A size preset (``cpu``, ``smoke``, ``paper-robolab``), optionally with a run label: ``cpu:mosar-anchor``
    is the ``cpu`` preset with that label's method, ablation and overrides (``RUN_LABELS``)."""
    size, _, label = name.partition(":")
    if size not in PRESETS:
        raise ValueError(f"unknown preset {size!r}; presets: {', '.join(PRESETS)} (optionally :LABEL)")
    if not label:
        return PRESETS[size]
    if label not in RUN_LABELS:
        raise ValueError(f"unknown run label {label!r}; labels: {', '.join(RUN_LABELS)}")
    method, ablation, overrides = RUN_LABELS[label]
    if label in CLIMB_LABELS:
        overrides = climb_overrides(method, PRESETS[size])
    return PRESETS[size].override(method=method, ablation=ablation, **overrides)
