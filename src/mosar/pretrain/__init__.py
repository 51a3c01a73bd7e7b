"""Pretraining the built-in VLA into a base: scripted-expert demonstrations (clean and sloppy), the policy-
driven data of recovery (``recovery``), DAgger (``dagger``) and success-filtered self-imitation
(``self_imitation``), then flow-matching behaviour cloning on them all (``bc``) -> a base checkpoint.
``mosar pretrain`` runs it; docs/base.md describes the recipe and the bases it made."""

from mosar.pretrain.bc import (
    ChunkDataset,
    PretrainConfig,
    apply_drift,
    batch_prompts,
    check_dagger_data,
    collect_demos,
    merge_demos,
    policy_rollout_success,
    pretrain,
    sample_frames,
    sloppy_drift,
)

__all__ = [
    "ChunkDataset",
    "PretrainConfig",
    "apply_drift",
    "batch_prompts",
    "check_dagger_data",
    "collect_demos",
    "merge_demos",
    "policy_rollout_success",
    "pretrain",
    "sample_frames",
    "sloppy_drift",
]
