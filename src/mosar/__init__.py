"""MOSAR: multi-student on-policy self-distillation with alternating RL for flow-matching VLAs."""

__version__ = "0.1.0"
