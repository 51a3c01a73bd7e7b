"""--device: resolved or refused by name before any work starts."""

import pytest
import torch

from mosar.policy.device import policy_device, resolve_device


def test_device_specs_resolve_or_are_refused_by_name():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu'"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda:0")
    else:
        with pytest.raises(ValueError, match="CUDA device"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")
    assert policy_device(torch.nn.Linear(2, 2)) == torch.device("cpu")


def test_the_cli_refuses_a_missing_gpu_in_one_line(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    from mosar.cli import main
    from mosar.policy.checkpoint import packaged_base

    assert main(["eval", "--checkpoint", str(packaged_base()), "--device", "cuda", "--out", str(tmp_path)]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_train_refuses_a_missing_gpu_before_any_rollout(tiny_base, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    from mosar.cli import main

    args = [
        "train",
        "smoke",
        "--checkpoint",
        tiny_base,
        "--out",
        str(tmp_path / "run"),
        "--device",
        "cuda:0",
    ]
    assert main(args) == 2
    assert "sees no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_trainer_runs_on_the_resolved_device(tiny_base, tmp_path):
    """``--device auto`` on this machine: every tensor of the batch and the policy on one device."""

    from mosar.method.config import SMOKE_TRAIN
    from mosar.method.trainer import Trainer

    tr = Trainer(
        SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(tmp_path / "run"), threads=1, iterations=1, device="auto")
    )
    try:
        plans, _, raw, _, batch = tr.collect()
        dev = resolve_device("auto")
        assert {t.device.type for t in (batch.vision, batch.x_t, batch.logp, batch.actor_adv, batch.returns)} == {
            dev.type
        }
        assert policy_device(tr.policy).type == dev.type
        tr.iteration_step()
    finally:
        tr.close()


def test_pretrain_and_study_refuse_a_missing_gpu_before_any_work(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    from mosar.cli import main

    assert (
        main(
            ["pretrain", "--out", str(tmp_path / "pt"), "--device", "cuda", "--episodes-per-task", "1", "--steps", "1"]
        )
        == 2
    )
    assert "sees no CUDA device" in capsys.readouterr().err and not (tmp_path / "pt" / "demos.npz").exists()
    assert main(["study", "--out", str(tmp_path / "st"), "--size", "quick", "--device", "cuda"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err and not (tmp_path / "st" / "eval").exists()
