"""RL maths: GAE, advantage scaling, GRPO, PPO dual-clip and value losses, step-size schedules."""

from mosar.rl.advantages import gae, grpo_advantages, normalize_advantages, scale_actor_advantages
from mosar.rl.ppo import ActorLoss, clipped_value_loss, dual_clip_actor_loss
from mosar.rl.schedule import controller_update, cosine_factor, distill_step_size, rl_step_size

__all__ = [
    "ActorLoss",
    "clipped_value_loss",
    "controller_update",
    "cosine_factor",
    "distill_step_size",
    "dual_clip_actor_loss",
    "gae",
    "grpo_advantages",
    "normalize_advantages",
    "rl_step_size",
    "scale_actor_advantages",
]
