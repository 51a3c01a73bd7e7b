"""Shared fixtures."""

import pytest
import torch

from mosar.method.config import SMOKE_TRAIN
from mosar.method.trainer import Trainer
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    """A tiny, untrained built-in VLA saved as a base checkpoint (32 px, width 64, H = 4)."""
    torch.manual_seed(0)
    policy = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    return str(save_policy(tmp_path_factory.mktemp("base") / "base", policy))


@pytest.fixture()
def make(tiny_base, tmp_path):
    """Trainer(**overrides of SMOKE_TRAIN) on the tiny base, each in its own run directory, closed after the test."""
    made = []

    def _make(**kw):
        kw = {"checkpoint": tiny_base, **kw}
        tr = Trainer(SMOKE_TRAIN.override(out=str(tmp_path / f"run{len(made)}"), threads=1, **kw), progress=False)
        made.append(tr)
        return tr

    yield _make
    for tr in made:
        tr.close()
