"""The built-in VLA: shapes, which parameters train in each mode, a short pretraining that lowers
the loss, and checkpoint round trips (real MiniLM text encoder, real MuJoCo demonstrations)."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
import torch

from mosar.flow.distill import distillation_loss, sample_distill_time
from mosar.policy import sample_actions
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.cli import main as cli_main
from mosar.policy.bases import PACKAGED_BASES, base_names, find_base, packaged_base
from mosar.policy.checkpoint import load_policy, resolve_checkpoint, save_policy, write_checksums

CFG = BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return BuiltinVLA(CFG)


def _inputs(b=3, size=32):
    g = torch.Generator().manual_seed(1)
    images = {
        c: torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g) for c in ("external", "wrist")
    }
    return (
        images,
        torch.randn(b, 6, generator=g),
        ["put the red bottle in the crate", "stack the bowls", "put the red bottle in the crate"][:b],
    )


def test_shapes_and_dtypes(policy):
    images, state, prompts = _inputs()
    with torch.no_grad():
        vision = policy.encode_vision(images)
        prefix = policy.encode_prefix(vision, state, prompts)
        v = policy.velocity(prefix, torch.randn(3, 4, 5), torch.rand(3))
        val = policy.value(prefix)
        a = sample_actions(policy, prefix, torch.randn(3, 4, 5), 10)
    assert vision.shape == (3, 34, 64) and vision.dtype == torch.float32
    assert prefix.tokens.shape[0] == 3 and prefix.mask.dtype == torch.bool and prefix.pooled.shape == (3, 64)
    assert v.shape == (3, 4, 5) and val.shape == (3,) and a.shape == (3, 4, 5)
    with pytest.raises(ValueError, match="x_t must be"):
        policy.velocity(prefix, torch.randn(3, 5, 5), torch.rand(3))
    with pytest.raises(ValueError, match="one prompt per sample"):
        policy.encode_prefix(vision, state, prompts[:2])
    with pytest.raises(ValueError, match="non-empty"):
        policy.encode_prefix(vision, state, ["a", "", "b"])


def test_same_prompt_encoded_once_and_cached_until_lora_changes(policy):
    calls = []
    orig = policy.text._encode
    policy.text._encode = lambda ps: (calls.append(list(ps)), orig(ps))[1]
    try:
        policy.text._cache.clear()
        with torch.no_grad():
            policy.text(["a b", "c d", "a b", "a b"])
            policy.text(["a b"])
        assert calls == [["a b"], ["c d"]]  # each unique prompt once (alone), then from the cache
        lora = policy.text.lora_parameters()[0]
        with torch.no_grad():
            lora.add_(0.0)  # an in-place update (as an optimizer step) invalidates the cache
            policy.text(["a b"])
        assert calls[-1] == ["a b"]
    finally:
        policy.text._encode = orig


def _grad_groups(policy, mode):
    policy.set_mode(mode)
    policy.zero_grad(set_to_none=True)
    images, state, prompts = _inputs()
    prefix = policy.encode_prefix(policy.encode_vision(images), state, prompts)
    loss = (
        policy.velocity(prefix, torch.randn(3, 4, 5), torch.rand(3)).pow(2).mean() + policy.value(prefix).pow(2).mean()
    )
    loss.backward()
    return {
        name: any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
        for name, ps in policy.parameter_groups().items()
    }, {name: all(p.grad is None for p in ps) for name, ps in policy.parameter_groups().items()}


def test_posttrain_gradients_reach_exactly_lora_prefix_expert_value(policy):
    with torch.no_grad():  # LoRA B starts at zero; make A's gradient non-zero too
        for p in policy.text.lora_parameters():
            if p.abs().sum() == 0:
                p.normal_(0, 0.01)
    got, none = _grad_groups(policy, "posttrain")
    assert got["language_lora"] and got["prefix"] and got["expert"] and got["value"]
    assert none["vision"] and none["language_base"]
    got, none = _grad_groups(policy, "pretrain")
    assert got["vision"] and got["prefix"] and got["expert"]
    assert none["language_lora"] and none["language_base"] and none["value"]
    got, none = _grad_groups(policy, "pretrain-language")
    assert got["vision"] and got["language_lora"] and got["prefix"] and got["expert"]
    assert none["language_base"] and none["value"]


def test_short_pretraining_on_demonstrations_lowers_the_loss(tmp_path):
    from mosar.pretrain import ChunkDataset, PretrainConfig, collect_demos

    cfg = PretrainConfig().override(
        out=str(tmp_path), tasks=("SauceBottlesCrate",), episodes_per_task=2, image_size=32, chunk_horizon=4, workers=1
    )
    demos = collect_demos(cfg, tmp_path / "demos.npz", progress=False)
    other_suite = "v1" if cfg.suite != "v1" else "v2"  # a resumed run reuses the file only for its own tasks and suite
    for change, message in (
        (dict(suite=other_suite), f"collected on suite {cfg.suite}"),
        (dict(tasks=("MustardInRightBin",)), "collected for tasks"),
    ):
        with pytest.raises(ValueError, match=message):
            collect_demos(replace(cfg, **change), tmp_path / "demos.npz", progress=False)
    ds = ChunkDataset(demos, 4)
    assert ds.n == int(demos["lengths"].sum()) > 40
    torch.manual_seed(0)
    pol = BuiltinVLA(CFG)
    pol.set_mode("pretrain")
    opt = torch.optim.AdamW(pol.trainable_parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    idx = np.arange(min(ds.n, 64))
    images = {k: torch.from_numpy(demos[k][idx]) for k in ("external", "wrist")}
    state = torch.from_numpy(demos["state"][idx])
    acts = torch.from_numpy(ds.chunk(idx))
    prompts = ["Put the red bbq sauce bottle in the crate"] * len(idx)
    eps = torch.randn(acts.shape, generator=g)
    t = sample_distill_time(len(idx), g)

    def loss_now():
        prefix = pol.encode_prefix(pol.encode_vision(images), state, prompts)
        return distillation_loss(lambda x, tt: pol.velocity(prefix, x, tt), acts, eps, t).mean()

    with torch.no_grad():
        start = loss_now().item()
    for _ in range(40):
        opt.zero_grad()
        loss_now().backward()
        opt.step()
    with torch.no_grad():
        end = loss_now().item()
    assert end < 0.7 * start, (start, end)


def test_checkpoint_round_trip_identical_actions(policy, tmp_path):
    with torch.no_grad():
        for p in policy.text.lora_parameters():
            p.normal_(0, 0.01)  # non-trivial adapters must survive the round trip
    d = save_policy(tmp_path / "ckpt", policy, {"seed": 3})
    other = load_policy(d)
    images, state, prompts = _inputs()
    noise = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        a = sample_actions(policy, policy.encode_prefix(policy.encode_vision(images), state, prompts), noise, 10)
        b = sample_actions(other, other.encode_prefix(other.encode_vision(images), state, prompts), noise, 10)
    assert torch.equal(a, b)
    meta = json.loads((d / "meta.json").read_text())
    assert meta["seed"] == 3 and "mosar_version" in meta
    assert (d / "model.safetensors").stat().st_size < 20e6  # MiniLM base weights are not copied


def test_loading_another_architecture_fails_clearly(policy, tmp_path):
    d = save_policy(tmp_path / "ckpt", policy)
    cfg = json.loads((d / "config.json").read_text())
    cfg["architecture"] = "pi05-droid"
    (d / "config.json").write_text(json.dumps(cfg))
    write_checksums(d)  # a well-formed checkpoint of another architecture, not a corrupted one
    with pytest.raises(ValueError, match="architecture 'pi05-droid'"):
        load_policy(d)
    cfg["architecture"] = "mosar-builtin-vla/1"
    cfg["config"]["width"] = 128
    (d / "config.json").write_text(json.dumps(cfg))
    write_checksums(d)
    with pytest.raises(ValueError, match="does not match"):
        load_policy(d)
    with pytest.raises(FileNotFoundError, match="no policy checkpoint"):
        load_policy(tmp_path / "nothing")
    # wrong types and sizes in config.json: one line naming the file and the field, at once (issue 45, case 12)
    good = json.loads((d / "config.json").read_text())["config"]
    for bad, msg in [
        ({"chunk_horizon": "8"}, "chunk_horizon must be an int, got str '8'"),
        ({"width": 128.0}, "width must be an int, got float"),
        ({"cameras": 5}, "cameras must be a list"),
        ({"heads": 0}, r"heads must be in \[1, 64\], got 0"),
        ({"max_text_tokens": -5}, "max_text_tokens must be in"),
        ({"image_size": 8000}, r"image_size must be in \[8, 512\], got 8000"),
        ({"cameras": ["external", "top"]}, "cameras must be distinct names among"),
    ]:
        (d / "config.json").write_text(json.dumps({**cfg, "config": {**good, **bad}}))
        write_checksums(d)
        with pytest.raises(ValueError, match="config.json': " + msg):
            load_policy(d)
    (d / "config.json").write_text("[1]")
    write_checksums(d)
    with pytest.raises(ValueError, match="is not a policy config"):
        load_policy(d)


def test_packaged_base_checkpoint_loads():
    from mosar.policy.checkpoint import packaged_base

    path = packaged_base()
    assert path is not None, "the base checkpoint ships in mosar/data/base"
    pol = load_policy(path)
    assert pol.cfg.chunk_horizon == 8 and pol.cfg.image_size == 64
    meta = json.loads((path / "meta.json").read_text())
    assert meta["kind"] == "base" and meta["pretrain_config"]["seed"] == 0


def test_a_packaged_base_is_found_by_its_bare_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no ./base_v4 here: the name means the packaged base
    assert resolve_checkpoint("base_v4") == packaged_base("base_v4") != packaged_base("base")
    assert resolve_checkpoint("./base_v4") == Path("base_v4")  # a path, not a name: a typo is not the packaged base
    assert json.loads((resolve_checkpoint("base_v4") / "meta.json").read_text())["kind"] == "base"
    (tmp_path / "base_v4").mkdir()  # a directory of that name here wins
    assert resolve_checkpoint("base_v4") == Path("base_v4")
    with pytest.raises(FileNotFoundError, match="no policy checkpoint.*packaged bases: base-v9a, base, base-v4"):
        load_policy("base_v9z")  # neither here nor packaged


def test_prefix_repeat_matches_repeated_inputs(policy):
    images, state, prompts = _inputs()
    x = torch.randn(2 * state.shape[0], 4, 5, generator=torch.Generator().manual_seed(1))
    t = torch.rand(2 * state.shape[0], generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        pre = policy.encode_prefix(policy.encode_vision(images), state, prompts)
        a = policy.velocity(pre.repeat(2), x, t)
        big = policy.encode_prefix(
            policy.encode_vision({k: v.repeat(2, 1, 1, 1) for k, v in images.items()}), state.repeat(2, 1), prompts * 2
        )
        b = policy.velocity(big, x, t)
    assert torch.allclose(a, b, atol=1e-5)


def test_pretrain_from_a_base_with_specific_share_and_resume(policy, tmp_path):
    from mosar.pretrain import PretrainConfig, pretrain
    from mosar.pretrain.bc import flat_pretrain_config

    init = save_policy(tmp_path / "init", policy)
    common = dict(
        out=str(tmp_path / "run"),
        tasks=("SauceBottlesCrate",),
        episodes_per_task=1,
        image_size=32,
        chunk_horizon=4,
        workers=1,
        batch_size=8,
        checkpoint_every=1,
        init=str(init),
        specific_share=1.0,
        flow_samples=2,
    )
    base = pretrain(PretrainConfig().override(steps=2, **common), progress=False)
    first = load_policy(base)
    before = dict(load_policy(init).named_parameters())
    changed = [n for n, p in first.named_parameters() if n in before and not torch.equal(p, before[n])]
    assert any(n.startswith("expert") for n in changed), "fine-tuning from init must move the action expert"
    meta = json.loads((base / "meta.json").read_text())
    assert meta["pretrain_config"]["init"] == str(init) and len(meta["loss_history"]) >= 1
    assert "mosar_version" in meta["init_meta"]  # lineage of the base it started from
    resumed = pretrain(PretrainConfig().override(steps=3, **common), progress=False)  # extends the run from step 2
    assert json.loads((resumed / "meta.json").read_text())["loss_history"][-1][0] == 3
    with pytest.raises(ValueError, match="another configuration"):
        pretrain(PretrainConfig().override(steps=4, **dict(common, specific_share=0.5)), progress=False)
    state = torch.load(tmp_path / "run" / "pretrain_state.pt", weights_only=False)
    state["config"] = flat_pretrain_config(state["config"])  # a state written before the groups (flat) resumes, and
    del state["config"]["train_language_lora"]  # one written before the field existed resumes with its default
    del state["init_sha256"]  # and one written before the init's hash was kept resumes (and records it from now on)
    torch.save(state, tmp_path / "run" / "pretrain_state.pt")
    assert (
        json.loads((pretrain(PretrainConfig().override(steps=4, **common), progress=False) / "meta.json").read_text())[
            "loss_history"
        ][-1][0]
        == 4
    )
    other = load_policy(init)  # other weights at the same --init path: the run's start is no longer what the path holds
    with torch.no_grad():
        next(other.expert.parameters()).add_(1e-3)
    save_policy(init, other)
    with pytest.raises(ValueError, match="other weights than those now at --init"):
        pretrain(PretrainConfig().override(steps=5, **common), progress=False)
    lora = lambda pol: {n: p for n, p in pol.named_parameters() if "lora_" in n}  # noqa: E731
    assert all(torch.equal(p, before[n]) for n, p in lora(first).items()), (
        "plain pretraining leaves the text encoder's LoRA as it was"
    )
    tuned = pretrain(
        PretrainConfig().override(steps=2, **dict(common, out=str(tmp_path / "run3"), train_language_lora=True)),
        progress=False,
    )
    assert not all(torch.equal(p, before[n]) for n, p in lora(load_policy(tuned)).items()), (
        "--train-language-lora must train the LoRA"
    )
    with pytest.raises(ValueError, match="specific_share"):
        PretrainConfig().override(specific_share=1.5)
    with pytest.raises(FileNotFoundError, match="init checkpoint"):
        PretrainConfig(init=str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="init checkpoint .* chunk_horizon"):
        pretrain(
            PretrainConfig().override(**dict(common, out=str(tmp_path / "run2"), chunk_horizon=8, steps=1)),
            progress=False,
        )


def test_a_training_run_directory_loads_its_latest_iteration(policy, tmp_path):
    from mosar.policy.checkpoint import resolve_checkpoint

    run = tmp_path / "run"
    save_policy(run / "iter_0001", policy)
    (run / "config.json").write_text("{}")  # a run directory holds the training config, not a policy
    (run / "latest").write_text("iter_0001\n")
    assert resolve_checkpoint(run) == run / "iter_0001"
    assert resolve_checkpoint(run / "latest") == run / "iter_0001"
    assert load_policy(run).cfg == policy.cfg and load_policy(run / "latest").cfg == policy.cfg
    (run / "latest").write_text("iter_0009\n")
    with pytest.raises(FileNotFoundError, match="iter_0009"):
        load_policy(run)


def test_value_on_a_detached_prefix_trains_only_the_value_head(policy):
    images, state, prompts = _inputs()
    policy.set_mode("posttrain")
    policy.zero_grad(set_to_none=True)
    prefix = policy.encode_prefix(policy.encode_vision(images), state, prompts)
    policy.value(prefix.detach()).sum().backward()
    groups = policy.parameter_groups()
    assert all(p.grad is not None for p in groups["value"])
    for name in ("prefix", "language_lora", "expert"):
        assert all(p.grad is None for p in groups[name]), name
    policy.zero_grad(set_to_none=True)


def test_a_prompts_encoding_does_not_depend_on_what_was_encoded_with_it(policy):
    """The cached embedding of a prompt is a function of the prompt and the weights only, not of the
    other prompts that missed the cache with it (padding changes the floating-point bits). Otherwise a
    resumed run, whose cache starts empty, does not reproduce the uninterrupted one."""
    p = "put the mustard in the right bin"
    others = ["grab the small bottle of salad dressing and place it inside the crate on the left side", "a b"]
    with torch.no_grad():
        policy.text._cache.clear()
        alone, mask_alone = policy.text([p])
        policy.text._cache.clear()
        together, mask_together = policy.text(others + [p])
    n = int(mask_alone[0].sum())
    assert torch.equal(mask_together[-1, :n], mask_alone[0, :n]) and not mask_together[-1, n:].any()
    assert torch.equal(together[-1, :n], alone[0, :n])


def test_a_base_moved_to_another_resolution_keeps_every_weight(policy):
    from mosar.policy.builtin import at_resolution

    moved = at_resolution(policy, 48)
    assert moved.cfg.image_size == 48 and tuple(moved.vision.coords.shape[-2:]) == (48, 48)
    old = policy.state_dict()
    assert all(torch.equal(v, old[k]) for k, v in moved.state_dict().items()), "every weight is carried over"
    images = {cam: torch.zeros(2, 48, 48, 3, dtype=torch.uint8) for cam in policy.cfg.cameras}
    assert (
        moved.encode_vision(images).shape
        == policy.encode_vision({cam: torch.zeros(2, 32, 32, 3, dtype=torch.uint8) for cam in policy.cfg.cameras}).shape
    )


_ANY = (
    st.none()
    | st.booleans()
    | st.integers(-10, 10_000)
    | st.floats(allow_nan=True)
    | st.text(max_size=6)
    | st.lists(st.integers(-2, 300) | st.text(max_size=8), max_size=4)
)


@settings(max_examples=300, deadline=None)
@given(changes=st.dictionaries(st.sampled_from(sorted(BuiltinVLAConfig.__dataclass_fields__)), _ANY, max_size=4))
def test_any_config_json_is_accepted_or_named_in_one_line(changes):
    """Property (issue 45): whatever a config.json's fields hold, the config is valid or a ValueError names the field,
    never a TypeError from deep inside (and no size that would take minutes to build)."""
    try:
        cfg = BuiltinVLAConfig.from_dict({**BuiltinVLAConfig().to_dict(), **changes})
    except ValueError as e:
        assert "\n" not in str(e) and len(str(e)) < 400
    else:
        assert 8 <= cfg.image_size <= 512 and cfg.width % cfg.heads == 0 and set(cfg.cameras) <= {"external", "wrist"}


def test_every_packaged_base_is_there_under_each_of_its_names_and_acts_in_the_suite_the_registry_says():
    assert packaged_base() == packaged_base("base-v9a") == packaged_base("base")
    assert packaged_base("base-v4") == packaged_base("base_v4") != packaged_base("base")
    assert packaged_base("base-v5") is None and find_base("nope") is None
    names = base_names()
    assert len(names) == len(set(names)), "a name means one base"
    for b in PACKAGED_BASES:
        assert (b.path / "model.safetensors").exists(), b.name
        suite = load_policy(b.path).cfg.suite  # base v4's config names none: made before versions, it is v1's
        assert suite == b.suite, f"{b.name}: its config says suite {suite}, the registry {b.suite}"


def test_mosar_bases_lists_every_name(capsys):
    assert cli_main(["bases"]) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in base_names()) and "suite v1" in out
