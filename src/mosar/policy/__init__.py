"""Policies: the interface the trainer uses and the built-in small VLA."""

from mosar.policy.interface import Policy, Prefix, sample_actions, sample_actions_hybrid

__all__ = ["Policy", "Prefix", "sample_actions", "sample_actions_hybrid"]
