"""pi0.5 on stock transformers modules: a tiny random configuration on the CPU."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from mosar.data import task_prompts
from mosar.envs.scenes import TRAINING_TASKS
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import load_policy, save_policy
from mosar.policy.pi05 import PI05_TINY, Pi05Config, Pi05Policy, lerobot_state_dict, load_lerobot_state_dict
from mosar.policy.pi05.modeling import joint_attention_mask, time_embedding
from mosar.policy.pi05.prompt import build_tokenizer, discretize_state, format_prompt, load_tokenizer

PROMPTS = ["put the sauce in the crate", "stack the left bowl on the right one", "x"]


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    texts = [p.text for t in TRAINING_TASKS for p in task_prompts(t).train]
    texts += [f"Task: a, State: {' '.join(map(str, range(i, 256, 7)))};\nAction: " for i in range(7)]
    return build_tokenizer(texts, tmp_path_factory.mktemp("tok"), 400)


def _randomised(tokenizer_dir, seed=0, cfg=PI05_TINY) -> Pi05Policy:
    """A tiny pi0.5 whose adaRMS and LoRA factors are non-zero, so every path is exercised."""
    torch.manual_seed(seed)
    pol = Pi05Policy(cfg, tokenizer_dir)
    with torch.no_grad():
        for n, p in pol.named_parameters():
            if "dense.weight" in n or "lora_B" in n:
                p.normal_(0, 0.05)
    return pol


def _inputs(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    images = {c: torch.randint(0, 255, (b, 32, 32, 3), dtype=torch.uint8, generator=g) for c in PI05_TINY.cameras}
    state = torch.rand(b, 6, generator=g) * 2 - 1
    return images, state, PROMPTS[:b], torch.randn(b, 8, 5, generator=g), torch.rand(b, generator=g)


def test_state_discretisation_and_prompt_follow_openpi():
    s = np.array([[-1.0, -0.999, 0.0, 0.5, 0.999, 1.0]])
    # independent: bin i covers [-1 + i * 2/256, -1 + (i+1) * 2/256)
    expected = [min(int((v + 1) / (2 / 256)), 255) for v in s[0]]
    assert discretize_state(s).tolist()[0] == expected
    assert discretize_state(s, max_state_dim=8).shape == (1, 8) and discretize_state(s, max_state_dim=8)[0, -1] == 128
    assert format_prompt(" pick_up\nthe can ", np.array([3, 200])) == "Task: pick up the can, State: 3 200;\nAction: "
    with pytest.raises(ValueError, match="empty instruction"):
        format_prompt("  ", np.array([1]))
    with pytest.raises(ValueError, match="non-finite"):
        discretize_state(np.array([[np.nan]]))


def test_time_embedding_and_mask_against_direct_formulas():
    t = torch.tensor([0.3, 1.0])
    emb = time_embedding(t, 8, 4e-3, 4.0)
    period = [4e-3 * (4.0 / 4e-3) ** (i / 3) for i in range(4)]
    direct = [
        [np.sin(2 * np.pi * v / p) for p in period] + [np.cos(2 * np.pi * v / p) for p in period] for v in t.tolist()
    ]
    assert np.allclose(emb.numpy(), direct, atol=1e-6)
    pad = torch.tensor([[True, True, False, True, True]])
    block = torch.tensor([[False, False, False, True, False]])
    m = joint_attention_mask(pad, block)[0]
    assert m[0].tolist() == [True, True, False, False, False]  # prefix sees valid prefix only
    assert m[3].tolist() == [True, True, False, True, True]  # actions see valid prefix and every action
    assert not m[2].any()


def test_missing_tokenizer_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        load_tokenizer(tmp_path)


def test_shapes_and_kv_cached_velocity_equals_the_joint_forward(tokenizer_dir):
    pol = _randomised(tokenizer_dir)
    images, state, prompts, x, t = _inputs()
    vision = pol.encode_vision(images)
    assert vision.shape == (3, 2 * PI05_TINY.image_tokens, PI05_TINY.vlm_width)
    prefix = pol.encode_prefix(vision, state, prompts)
    assert prefix.mask.sum(1)[2] < prefix.mask.sum(1)[0]  # the short prompt is padded
    v = pol.velocity(prefix, x, t)
    assert v.shape == (3, 8, 5) and pol.value(prefix).shape == (3,)
    joint = pol.joint_velocity(vision, state, prompts, x, t)
    assert torch.allclose(v, joint, atol=1e-5)
    # padding does not leak: a sample alone gives what it gives in the batch
    alone = pol.velocity(pol.encode_prefix(vision[2:], state[2:], prompts[2:]), x[2:], t[2:])
    assert torch.allclose(alone, v[2:], atol=1e-5)
    # the cache is reused: a repeated prefix keeps it and gives the same field
    rep = prefix.repeat(2)
    assert torch.allclose(pol.velocity(rep, x.repeat(2, 1, 1), t.repeat(2))[3:], v, atol=1e-5)
    # the prompt matters, and so does the state (it is written into the prompt)
    other = pol.velocity(pol.encode_prefix(vision, state, [prompts[1], prompts[0], prompts[2]]), x, t)
    assert not torch.allclose(other[:2], v[:2])
    moved = pol.velocity(pol.encode_prefix(vision, state.flip(0), prompts), x, t)
    assert not torch.allclose(moved, v)


def test_gradients_reach_lora_and_the_expert_never_vision(tokenizer_dir):
    pol = _randomised(tokenizer_dir)
    images, state, prompts, x, t = _inputs()
    prefix = pol.encode_prefix(pol.encode_vision(images), state, prompts)
    (pol.velocity(prefix, x, t).square().mean() + pol.value(prefix).square().mean()).backward()
    groups = pol.parameter_groups()
    for g in ("language_lora", "expert", "value"):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in groups[g]), g
    for g in ("vision", "language_base"):
        assert all(not p.requires_grad and p.grad is None for p in groups[g]), g
    assert groups["prefix"] == []
    n_lora = sum(p.numel() for p in groups["language_lora"])
    assert n_lora == PI05_TINY.depth * PI05_TINY.lora_rank * sum(
        i + o for i, o in [(64, 32), (64, 16), (64, 16), (32, 64), (64, 128), (64, 128), (128, 64)]
    )  # r (in + out) per target


def test_lerobot_state_dict_round_trips_to_identical_outputs(tokenizer_dir):
    src = _randomised(tokenizer_dir, seed=0)
    images, state, prompts, x, t = _inputs()
    ref = src.velocity(src.encode_prefix(src.encode_vision(images), state, prompts), x, t)
    sd = lerobot_state_dict(src)
    for name in (
        "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight",
        "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight",
        "model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight",
        "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight",
        "model.paligemma_with_expert.gemma_expert.model.layers.1.input_layernorm.dense.weight",
        "model.paligemma_with_expert.gemma_expert.model.norm.dense.bias",
        "model.action_in_proj.weight",
        "model.action_out_proj.bias",
        "model.time_mlp_in.weight",
        "model.time_mlp_out.bias",
    ):
        assert name in sd, name
    assert not any("lora" in k or "base_layer" in k or k.startswith("value_head") for k in sd)
    dst = Pi05Policy(PI05_TINY, tokenizer_dir)  # fresh random weights, LoRA at zero
    sd_with_head = dict(
        sd,
        **{
            "model.paligemma_with_expert.paligemma.lm_head.weight": sd[
                "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
            ]
        },
    )
    report = load_lerobot_state_dict(dst, sd_with_head)
    assert report["unexpected"] == [] and all(".lora_" in n or n.startswith("value_head") for n in report["missing"])
    out = dst.velocity(dst.encode_prefix(dst.encode_vision(images), state, prompts), x, t)
    assert torch.allclose(out, ref, atol=1e-5)  # LoRA merged on export reproduces the adapted policy
    again = lerobot_state_dict(dst)
    assert again.keys() == sd.keys() and all(torch.allclose(again[k], sd[k], atol=1e-6) for k in sd)
    bad = dict(sd)
    bad["model.time_mlp_in.weight"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="time_mlp_in"):
        load_lerobot_state_dict(Pi05Policy(PI05_TINY, tokenizer_dir), bad)


def test_checkpoint_is_self_contained(tokenizer_dir, tmp_path):
    pol = _randomised(tokenizer_dir)
    d = save_policy(tmp_path / "ck", pol)
    assert json.loads((d / "config.json").read_text())["architecture"] == "mosar-pi05/1"
    assert (d / "tokenizer.json").exists()
    back = load_policy(d)
    images, state, prompts, x, t = _inputs()
    a = pol.velocity(pol.encode_prefix(pol.encode_vision(images), state, prompts), x, t)
    b = back.velocity(back.encode_prefix(back.encode_vision(images), state, prompts), x, t)
    assert isinstance(back, Pi05Policy) and torch.allclose(a, b, atol=1e-6)


def test_bad_inputs_and_configs_are_named(tokenizer_dir):
    pol = _randomised(tokenizer_dir)
    images, state, prompts, x, t = _inputs()
    vision = pol.encode_vision(images)
    with pytest.raises(ValueError, match="missing camera 'wrist'"):
        pol.encode_vision({"external": images["external"]})
    with pytest.raises(ValueError, match="state must be"):
        pol.encode_prefix(vision, state[:, :4], prompts)
    with pytest.raises(ValueError, match="x_t must be"):
        pol.velocity(pol.encode_prefix(vision, state, prompts), x[:, :4], t)
    with pytest.raises(ValueError, match="action_dim"):
        replace(PI05_TINY, action_dim=9)
    with pytest.raises(ValueError, match="unknown pi0.5 config fields"):
        Pi05Config.from_dict({"widht": 3})


def test_one_mosar_iteration_of_a_tiny_pi05_on_the_embedded_suite(tokenizer_dir, tmp_path):
    from mosar.method.config import SMOKE_TRAIN
    from mosar.method.trainer import Trainer

    base = str(save_policy(tmp_path / "base", _randomised(tokenizer_dir)))
    cfg = SMOKE_TRAIN.override(checkpoint=base, out=str(tmp_path / "run"), threads=1, iterations=1)
    tr = Trainer(cfg)
    before = {n: p.detach().clone() for n, p in tr.policy.named_parameters()}
    try:
        (m,) = tr.run()
    finally:
        tr.close()
    assert m["first_minibatch_ratio_dev"] < 1e-3  # the log-prob recomputation is on-policy
    moved = {n for n, p in tr.policy.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert any(".lora_" in n for n in moved) and any("gemma_expert" in n for n in moved)
    assert not any("vision_tower" in n or ("language_model" in n and ".lora_" not in n) for n in moved)
    assert isinstance(load_policy(tmp_path / "run"), Pi05Policy)  # the run's checkpoint is a pi0.5 again


def test_cli_makes_imports_trains_and_serves_a_tiny_pi05(tokenizer_dir, tmp_path, capsys):
    from safetensors.torch import save_file

    from mosar.cli import main
    from mosar.serve import PolicyServer

    # a random tiny pi0.5 as a MOSAR checkpoint
    assert (
        main(
            [
                "pi05",
                "--out",
                str(tmp_path / "ck"),
                "--tokenizer",
                str(tokenizer_dir),
                "--size",
                "tiny",
                "--open-loop-steps",
                "4",
            ]
        )
        == 0
    )
    ck = load_policy(tmp_path / "ck")
    assert isinstance(ck, Pi05Policy) and ck.open_loop_steps == 4 and ck.cfg.image_size == 32  # tiny's own size
    # LeRobot-format weights in a directory, imported by `mosar train --policy pi05`
    lerobot = tmp_path / "lerobot"
    lerobot.mkdir()
    save_file(lerobot_state_dict(_randomised(tokenizer_dir, seed=3)), str(lerobot / "model.safetensors"))
    (lerobot / "config.json").write_text(json.dumps({"type": "pi05", "chunk_size": 8, "max_action_dim": 8}))
    out = tmp_path / "run"
    args = [
        "train",
        "smoke",
        "--policy",
        "pi05",
        "--pi05-size",
        "tiny",
        "--tokenizer",
        str(tokenizer_dir),
        "--checkpoint",
        str(lerobot),
        "--out",
        str(out),
        "--iterations",
        "1",
        "--threads",
        "1",
        "--method",
        "ppo",
    ]
    assert main(args) == 0
    assert (out / "pi05_base" / "tokenizer.json").exists() and (out / "latest").read_text() == "iter_0001"
    trained = load_policy(out)
    imported = load_policy(out / "pi05_base")
    assert isinstance(trained, Pi05Policy)
    src = _randomised(tokenizer_dir, seed=3)
    assert torch.equal(imported.model.time_mlp_in.weight, src.model.time_mlp_in.weight)
    assert (
        main(["train", "--policy", "pi05", "--checkpoint", str(lerobot), "--out", str(tmp_path / "r2")]) == 2
    )  # no tokenizer
    builtin = save_policy(
        tmp_path / "builtin",
        BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)),
    )
    capsys.readouterr()
    assert main(["train", "--policy", "pi05", "--checkpoint", str(builtin), "--out", str(tmp_path / "r3")]) == 2
    assert "holds a 'mosar-builtin-vla/1' policy, not 'mosar-pi05/1'" in capsys.readouterr().err  # issue 45, case 5
    assert not (tmp_path / "r3" / "latest").exists()
    # served over openpi's protocol like any MOSAR policy
    with PolicyServer(trained, checkpoint=str(out), port=0, num_steps=3) as server:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        client = WebsocketClientPolicy("127.0.0.1", server.port)
        meta = client.get_server_metadata()
        assert meta["policy"] == "mosar-pi05/1" and meta["open_loop_steps"] == 8 and meta["chunk_horizon"] == 8
        rng = np.random.default_rng(0)
        obs = {
            "external": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
            "state": np.zeros(6, np.float32),
            "prompt": "put the sauce in the crate",
        }
        assert client.infer(obs)["actions"].shape == (8, 5)
