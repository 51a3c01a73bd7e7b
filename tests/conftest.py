"""Shared fixtures."""

import pytest
import torch

from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    """A tiny, untrained built-in VLA saved as a base checkpoint (32 px, width 64, H = 4)."""
    torch.manual_seed(0)
    policy = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    return str(save_policy(tmp_path_factory.mktemp("base") / "base", policy))
