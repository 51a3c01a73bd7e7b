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
    from mosar.demo import packaged_base

    assert main(["eval", "--checkpoint", str(packaged_base()), "--device", "cuda", "--out", str(tmp_path)]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err
