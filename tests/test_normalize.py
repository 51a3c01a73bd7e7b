"""A policy's state / action normalisation as LeRobot applies it (mosar.normalize), at the env boundary."""

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from mosar.normalize import Normalization, NormalizedSuite, from_lerobot, normalize, normalized, unnormalize
from mosar.envs.reach import ReachSuite
from mosar.envs.vector import EnvSpec, SerialEnvs, SubprocEnvs
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import load_policy, read_metadata, save_policy
from mosar.policy.pi05 import PI05_TINY, Pi05Policy, lerobot_state_dict
from mosar.policy.pi05.convert import make_pi05_checkpoint
from mosar.policy.pi05.prompt import build_tokenizer

Q = {"q01": np.array([-2.0, 0.0, 1.0]), "q99": np.array([2.0, 4.0, 1.0])}  # the last dimension has no range


def test_the_formulas_are_lerobots():
    x = np.array([[-2.0, 1.0, 1.0], [0.5, 4.0, 3.0]])
    # QUANTILES: q01 -> -1 and q99 -> +1, linearly (np.interp on each dimension); a zero range divides by eps
    for d in range(2):
        np.testing.assert_allclose(
            normalize(x, Q, "QUANTILES")[:, d], np.interp(x[:, d], [Q["q01"][d], Q["q99"][d]], [-1, 1])
        )
    np.testing.assert_allclose(normalize(x, Q, "QUANTILES")[:, 2], [-1.0, 2 * 2.0 / 1e-8 - 1])
    y = np.array([[-1.0, 0.0, 0.3], [1.0, 0.5, -1.0]])
    np.testing.assert_allclose(unnormalize(y, Q, "QUANTILES")[:, :2], [[-2.0, 2.0], [2.0, 3.0]])
    np.testing.assert_allclose(normalize(unnormalize(y, Q, "QUANTILES"), Q, "QUANTILES")[:, :2], y[:, :2])
    ms = {"mean": np.array([1.0, -1.0, 0.0]), "std": np.array([2.0, 0.5, 0.0])}
    np.testing.assert_allclose(normalize(x, ms, "MEAN_STD"), (x - ms["mean"]) / (ms["std"] + 1e-8))
    np.testing.assert_allclose(unnormalize(y, ms, "MEAN_STD"), y * ms["std"] + ms["mean"])  # LeRobot: no eps here
    mm = {"min": np.array([0.0, 0.0, 0.0]), "max": np.array([1.0, 2.0, 4.0])}
    np.testing.assert_allclose(normalize(np.array([0.5, 2.0, 0.0]), mm, "MIN_MAX"), [0.0, 1.0, -1.0])
    assert normalize(x, {}, "IDENTITY") is not None and np.array_equal(normalize(x, {}, "IDENTITY"), x)
    with pytest.raises(ValueError, match="QUANTILES needs statistics q99"):
        Normalization(state={"q01": (0.0,)}, state_mode="QUANTILES")
    with pytest.raises(ValueError, match="unknown action normalisation mode 'LOG'"):
        Normalization(action_mode="LOG")


def _lerobot_dir(path, state_q, action_q):
    """A LeRobot pi05 policy directory's processor files, as ``DataProcessorPipeline._save_pretrained`` writes them."""
    norm_map = {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}
    feats = {
        "observation.state": {"type": "STATE", "shape": [len(state_q[0])]},
        "action": {"type": "ACTION", "shape": [len(action_q[0])]},
    }
    flat = {f"observation.state.{k}": np.asarray(v, np.float32) for k, v in zip(("q01", "q99"), state_q)}
    flat |= {f"action.{k}": np.asarray(v, np.float32) for k, v in zip(("q01", "q99"), action_q)}
    flat["observation.state.mean"] = np.zeros(len(state_q[0]), np.float32)  # other stats are there too
    save_file(flat, str(path / "policy_preprocessor_step_2_normalizer_processor.safetensors"))
    save_file(
        {k: v for k, v in flat.items() if k.startswith("action.")},
        str(path / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"),
    )
    pre = [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {
            "registry_name": "normalizer_processor",
            "config": {"eps": 1e-8, "features": feats, "norm_map": norm_map},
            "state_file": "policy_preprocessor_step_2_normalizer_processor.safetensors",
        },
    ]
    post = [
        {
            "registry_name": "unnormalizer_processor",
            "config": {"eps": 1e-8, "features": {"action": feats["action"]}, "norm_map": norm_map},
            "state_file": "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
        },
        {"registry_name": "device_processor", "config": {"device": "cpu"}},
    ]
    (path / "policy_preprocessor.json").write_text(json.dumps({"name": "policy_preprocessor", "steps": pre}))
    (path / "policy_postprocessor.json").write_text(json.dumps({"name": "policy_postprocessor", "steps": post}))
    return path


def test_a_lerobot_directorys_statistics_are_read(tmp_path):
    d = _lerobot_dir(tmp_path, ([-1.0] * 6, [3.0] * 6), ([0.0] * 5, [0.5] * 5))
    n = from_lerobot(d)
    assert (n.state_mode, n.action_mode) == ("QUANTILES", "QUANTILES")
    assert n.state["q99"] == (3.0,) * 6 and n.action["q99"] == (0.5,) * 5 and "mean" in n.state
    np.testing.assert_allclose(n.action_out(np.zeros(5)), 0.25)
    (tmp_path / "policy_postprocessor.json").unlink()
    with pytest.raises(FileNotFoundError, match="no policy_postprocessor.json"):
        from_lerobot(d)


def test_the_envs_see_raw_units_and_the_policy_normalised_ones(tmp_path):
    """Reach's state is the point in [-1, 1]; with state quantiles (-1, 3) the policy sees 2 (x + 1) / 4 - 1, and an
    action of -1 (normalised) reaches its lower quantile, the env's 0.5 (the middle of the square)."""
    norm = Normalization(
        state={"q01": (-1.0,) * 6, "q99": (3.0,) * 6},
        action={"q01": (0.0,) * 5, "q99": (1.0,) * 5},
        state_mode="QUANTILES",
        action_mode="QUANTILES",
    )
    raw, wrapped = ReachSuite(image_size=16), normalized(ReachSuite(image_size=16), norm)
    assert isinstance(wrapped, NormalizedSuite) and wrapped.action_dim == 5 and wrapped.tasks() == raw.tasks()
    assert normalized(raw, None) is raw and normalized(raw, Normalization()) is raw
    spec = [EnvSpec("ReachRed", 0)]
    a, b = SerialEnvs(spec, raw), SubprocEnvs(spec, wrapped, num_workers=1)  # the wrapper travels to workers
    try:
        sa, sb = a.reset(episode=0)["state"], b.reset(episode=0)["state"]
        np.testing.assert_allclose(sb, 2 * (sa + 1) / 4 - 1, atol=1e-6)
        acts = np.full((1, 30, 5), -1.0)
        pa = a.step_chunk(np.zeros((1, 30, 5))).obs["state"]  # raw 0: the middle of the square
        pb = b.step_chunk(acts).obs["state"]
        np.testing.assert_allclose(pb, 2 * (pa + 1) / 4 - 1, atol=1e-6)
    finally:
        a.close()
        b.close()


def test_a_checkpoint_carries_its_normalisation(tmp_path):
    torch.manual_seed(0)
    policy = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    assert load_policy(save_policy(tmp_path / "plain", policy)).normalization is None
    policy.normalization = Normalization(state=Q, state_mode="QUANTILES")
    back = load_policy(save_policy(tmp_path / "n", policy)).normalization
    assert back.state_mode == "QUANTILES" and back.state["q99"] == (2.0, 4.0, 1.0)
    (tmp_path / "n" / "normalization.json").write_text("{}")
    with pytest.raises(ValueError, match="normalization.json is corrupted"):
        load_policy(tmp_path / "n")


def test_pi05_imported_from_lerobot_keeps_its_dataset_statistics(tmp_path):
    tok = build_tokenizer(["Task: a, State: 1 2;\nAction: ", "put the sauce in the crate"], tmp_path / "tok", 300)
    lerobot = tmp_path / "lerobot"
    lerobot.mkdir()
    torch.manual_seed(0)
    save_file(
        {k: v.numpy() for k, v in lerobot_state_dict(Pi05Policy(PI05_TINY, tok)).items()},
        str(lerobot / "model.safetensors"),
    )
    _lerobot_dir(lerobot, ([-1.0] * 6, [3.0] * 6), ([0.0] * 5, [0.5] * 5))
    ck = load_policy(make_pi05_checkpoint(tmp_path / "ck", tok, "tiny", lerobot=lerobot))
    assert ck.normalization.state_mode == "QUANTILES" and ck.normalization.action["q99"] == (0.5,) * 5
    assert read_metadata(tmp_path / "ck")["normalization"] == {"state": "QUANTILES", "action": "QUANTILES"}
