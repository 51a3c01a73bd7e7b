"""The paper's constants (Table A1) and the REALM deltas (App. A.6) as frozen, named presets.

These are the *paper's* numbers, kept verbatim so that a GPU run can reproduce its setting; the
CPU presets of the trainer scale the budget fields down and say so. A leaf module: it imports nothing
of the package (the gate's and AdamW's settings live here, their rules in ``mosar.method``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


def check_env_split(teacher_envs: int, student_split: tuple[int, ...], envs_per_task: int, num_students: int) -> None:
    """A task's envs dealt as MOSAR deals them: the teacher's plus one count per student prompt, adding up."""
    if teacher_envs + sum(student_split) != envs_per_task:
        raise ValueError(
            f"teacher envs {teacher_envs} + student split {student_split} != envs_per_task {envs_per_task}"
        )
    if len(student_split) != num_students:
        raise ValueError(f"student_env_split {student_split} needs one entry per student prompt (M={num_students})")


@dataclass(frozen=True)
class GateConfig:
    """Constants of the gate (Table A1; REALM deltas in App. A.6)."""

    tau_lo: float = 0.10  # Eq. 6 lower gap threshold: one SE of the smoothed gap
    tau_hi: float = 0.30  # Eq. 6 saturation point: 3 * tau_lo
    zeta: float = 0.75  # Eq. 7 brake: b = 0 once r_T <= zeta * r_max
    g_min: float = 1.0  # Eq. 6 weight at tau_lo
    g_max: float = 10.0  # Eq. 6 weight at and above tau_hi
    alpha_ema: float = 0.5  # success-rate smoothing, weight on the previous value
    alpha_up: float = 0.5  # Eq. 8 rise rate

    def __post_init__(self) -> None:
        if not 0.0 <= self.tau_lo < self.tau_hi:
            raise ValueError(f"gate needs 0 <= tau_lo < tau_hi, got tau_lo={self.tau_lo}, tau_hi={self.tau_hi}")
        if not 0.0 <= self.zeta < 1.0:
            raise ValueError(f"gate zeta must be in [0, 1), got {self.zeta}")
        if not 0.0 < self.g_min <= self.g_max:
            raise ValueError(f"gate needs 0 < g_min <= g_max, got {self.g_min}, {self.g_max}")
        for name in ("alpha_ema", "alpha_up"):
            a = getattr(self, name)
            if not 0.0 <= a < 1.0:
                raise ValueError(f"gate {name} must be in [0, 1), got {a}")

    @property
    def g_mid(self) -> float:
        """``g_mid = (g_min + g_max) / 2`` (5.5 in Table A1); ``lambda`` starts there."""
        return 0.5 * (self.g_min + self.g_max)


@dataclass(frozen=True)
class AdamWConfig:
    """AdamW settings shared by both states (Table A1)."""

    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 0.01  # decoupled (AdamW)
    max_grad_norm: float = 1.0  # gradient clipping to this maximum norm at every step


@dataclass(frozen=True)
class PaperConstants:
    """Table A1 of the paper, one field per row (symbol in the comment)."""

    # Denoising steps / stochastic step window / noise level  (N / J / nu; Eqs. A1, A2)
    num_denoise_steps: int = 10
    stochastic_window: int = 3
    noise_level: float = 0.5
    # Distillation time distribution  t ~ Beta(1.5, 1)  (Eq. 2)
    distill_time_beta: tuple[float, float] = (1.5, 1.0)
    # Tasks / environments per task  (K; teacher 16, students 6 + 5 + 5)
    num_tasks: int = 4
    envs_per_task: int = 32
    teacher_envs_per_task: int = 16
    student_env_split: tuple[int, ...] = (6, 5, 5)
    # Student prompt set size / student prompts per iteration  (|S_k| / M, drawn uniformly)
    student_pool_size: int = 10
    num_student_prompts: int = 3
    # Teacher prompt of a task: its built-in "specific" instruction (App. A.2)
    teacher_instruction_level: str = "specific"
    # Gap thresholds / brake / gap-term range / smoothing / rise  (Eqs. 6-8)
    gate: GateConfig = GateConfig(
        tau_lo=0.10, tau_hi=0.30, zeta=0.75, g_min=1.0, g_max=10.0, alpha_ema=0.5, alpha_up=0.5
    )
    # Action chunk / episode length  (H, D / L: 15 / 8; 30 chunks; 7 joints + gripper)
    chunk_horizon: int = 15
    action_dim: int = 8
    episode_chunks: int = 30
    physics_hz: int = 60
    control_hz: int = 15
    time_limit_steps: int = 450  # control steps per training episode (eval: SauceBottlesCrate 600)
    open_loop_steps: int = 15  # steps of a chunk executed before re-planning (= H on RoboLab)
    # PPO clipping / dual clip / value clip  (eps_c / c_d / -; Eq. A4)
    clip_eps: float = 0.2
    dual_clip: float = 3.0
    value_clip: float = 0.2
    # Discount / GAE  (gamma / lambda_GAE; advantages normalised over B)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    # Student-condition advantage scale  (alpha_S; alpha_T = 1)
    alpha_s: float = 0.1
    # Epochs / mini-batch size  (E / |B~|; |B| = 3840 = 128 episodes x 30 chunks)
    epochs: int = 16
    minibatch_size: int = 1920
    # Base step size eta_0 (fixed for the RL state)
    eta_0: float = 2.5e-6
    # RL step-size controller  s <- s sqrt(f*/f), f* = 0.08, factor <= 1.25, s in [0.15, 2.0]
    clip_fraction_target: float = 0.08
    controller_max_factor: float = 1.25
    scale_min: float = 0.15
    scale_max: float = 2.0
    # Distillation step size  eta_D = 0.55 c_i eta_0, c_i cosine to 0.1 over 200 iterations
    distill_lr_scale: float = 0.55
    cosine_iterations: int = 200
    cosine_floor: float = 0.1
    # Value-head step size / value-loss weight  (RL step only; scaled by s)
    value_lr: float = 1e-4
    value_loss_coef: float = 1.0
    # AdamW / gradient clipping  ((0.9, 0.95), 1e-8 / 1.0; decoupled weight decay 0.01)
    adamw: AdamWConfig = AdamWConfig()
    # Trained parameters: expert full; VLM LoRA rank 32, scale 1, attention and MLP; fp32
    lora_rank: int = 32
    lora_scale: float = 1.0
    # Baselines (App. A.5): one AdamW, cosine LR from 5e-6, 20 iterations; GRPO groups of 8
    baseline_lr: float = 5e-6
    grpo_group_size: int = 8
    train_iterations: int = 20

    @property
    def num_envs(self) -> int:
        return self.num_tasks * self.envs_per_task

    @property
    def rollout_batch(self) -> int:
        """|B| = environments x chunks per episode (3,840 in Table A1)."""
        return self.num_envs * self.episode_chunks

    @property
    def num_minibatches(self) -> int:
        return self.rollout_batch // self.minibatch_size

    @property
    def optimizer_steps_per_iteration(self) -> int:
        """E x minibatches per epoch (32 for every method, App. A.1)."""
        return self.epochs * self.num_minibatches

    def as_dict(self) -> dict:
        return asdict(self)

    def __post_init__(self) -> None:
        check_env_split(
            self.teacher_envs_per_task, self.student_env_split, self.envs_per_task, self.num_student_prompts
        )
        if not 1 <= self.open_loop_steps <= self.chunk_horizon:
            raise ValueError(f"open_loop_steps must be in [1, H={self.chunk_horizon}], got {self.open_loop_steps}")
        if self.episode_chunks * self.open_loop_steps < self.time_limit_steps:
            raise ValueError(
                f"{self.episode_chunks} chunks x {self.open_loop_steps} steps cannot cover the time limit {self.time_limit_steps}"
            )
        if self.rollout_batch % self.minibatch_size:
            raise ValueError(f"minibatch_size {self.minibatch_size} must divide the rollout batch {self.rollout_batch}")


#: Table A1 as printed (RoboLab, pi0.5).
PAPER_ROBOLAB = PaperConstants()

#: REALM deltas (App. A.6): default instruction as teacher, 2 students, 8 teacher + 8 student envs
#: per task on 2 tasks (32 envs), tau_lo / tau_hi = 0.15 / 0.45 for 8 episodes per condition,
#: open-loop horizon 8, episodes of at most 500 steps, evaluated at iteration 15. The paper does not
#: print REALM's training rollout length; we derive 63 chunks (500 steps / 8, rounded up) and keep
#: 32 optimizer steps per iteration (16 epochs x 2 minibatches), as App. A.6 states.
PAPER_REALM = replace(
    PAPER_ROBOLAB,
    num_tasks=2,
    envs_per_task=16,
    teacher_envs_per_task=8,
    student_env_split=(4, 4),
    num_student_prompts=2,
    teacher_instruction_level="default",
    gate=replace(PAPER_ROBOLAB.gate, tau_lo=0.15, tau_hi=0.45),
    open_loop_steps=8,
    episode_chunks=63,
    time_limit_steps=500,
    minibatch_size=1008,
    train_iterations=15,
)

PRESETS: dict[str, PaperConstants] = {"paper-robolab": PAPER_ROBOLAB, "paper-realm": PAPER_REALM}


def get_preset(name: str) -> PaperConstants:
    """A named preset; an unknown name raises with the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(sorted(PRESETS))}") from None
