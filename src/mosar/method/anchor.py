"""The RL step's anchor to the frozen base (``rl_anchor``; not in the paper): a KL-to-reference term
as in GRPO / RLHF objectives."""

from __future__ import annotations

import torch
from torch import Tensor

from mosar.flow.distill import sample_distill_time, velocity_distillation_loss
from mosar.policy.interface import Prefix


class Anchor:
    """The frozen ``reference`` policy and how the RL step is held to it (``anchor_prompt``, ``anchor_scope``)."""

    def __init__(self, reference, teacher_prompts: list[str], prompt: str, scope: str, device) -> None:
        self.reference, self.teacher_prompts = reference, teacher_prompts
        self.prompt, self.scope, self.device = prompt, scope, device

    def loss(self, policy, b, mb: Tensor, prefix: Prefix, prompts: list[str], gen: torch.Generator) -> Tensor:
        """The RL step's anchor: the per-step KL of the policy's denoising kernels to the frozen base's,
        ``velocity_distillation_loss`` at flow-path points of the sampled chunks, averaged over the
        minibatch; under each sample's own prompt (its ``prefix``, ``prompts``), or, with ``anchor_prompt``
        teacher, under the task's teacher prompt (the strong prompt's policy held at the base's). With
        ``anchor_scope`` expert the policy's prefix is cut from the graph, so the term's gradient reaches the
        action expert only and the language pathway (LoRA, prefix) is left to the other losses. The
        KL-to-reference term of GRPO / RLHF objectives, which the paper's RL step does not have."""
        actions = b.actions[mb]
        eps = torch.randn(actions.shape, generator=gen).to(self.device)
        t = sample_distill_time(len(mb), gen).to(self.device)
        expert_only = self.scope == "expert"
        if self.prompt == "teacher":
            prompts = [self.teacher_prompts[int(k)] for k in b.task[mb]]
            with torch.set_grad_enabled(not expert_only):  # no prefix graph that would only be cut below
                prefix = policy.encode_prefix(b.vision[mb], b.state[mb], prompts)
        if expert_only:
            prefix = prefix.detach()
        with torch.no_grad():
            ref_prefix = self.reference.encode_prefix(b.vision[mb], b.state[mb], prompts)
        ref_fn = lambda x, s: self.reference.velocity(ref_prefix, x, s)  # noqa: E731
        field_fn = lambda x, s: policy.velocity(prefix, x, s)  # noqa: E731
        return velocity_distillation_loss(field_fn, ref_fn, actions, eps, t).mean()  # fp32
