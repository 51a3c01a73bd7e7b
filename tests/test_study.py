"""``mosar study --size quick`` end to end on a tiny policy and the real suite; --report-only
re-derives every number from the episode files."""

import json
import shutil

from dataclasses import replace

import pytest
import torch

from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.policy.checkpoint import save_policy
from mosar.eval.study_report import pooled_rates
from mosar.eval.summary import read_episodes, write_episodes
from mosar.study import CORE, SIZES, evaluated, plan_runs, resolve_methods, run_configs, study


@pytest.mark.slow
def test_quick_study_writes_every_table_and_report_only_reproduces_it(tmp_path, capsys):
    torch.manual_seed(0)
    policy = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    base = str(save_policy(tmp_path / "base", policy))
    out = tmp_path / "study"
    result = study(str(out), "quick", "core", base=base, workers=1, progress=False)
    assert set(result) == set(CORE)
    for m in CORE:
        for p in ("unseen", "trained", "ood", "goal-swap", "distractors"):
            e = result[m][p]
            assert 0.0 <= e["success"] <= 1.0 and abs(sum(e["outcomes"].values()) - 1) < 1e-9
            if m != "base":
                assert "diff_vs_base" in e and e["seeds"] == [0]
            if m != "mosar":
                assert "diff_vs_mosar" in e
    md = (out / "study.md").read_text()
    for title in ("Table 1 shape", "Table 2 shape", "Table 3 shape", "Table 4 shape", "outcome shares", "Per-seed"):
        assert title in md
    assert (out / "study_success.png").exists()
    # report-only from the episode files alone (checkpoints and training runs removed)
    shutil.rmtree(out / "runs")
    (out / "study.json").unlink()
    again = study(str(out), "quick", "core", report_only=True, progress=False)
    study(str(out), "quick", "core", base=base, workers=1, progress=False)  # as a fresh clone of committed results:
    assert not (out / "runs").exists()  # every run already evaluated, so nothing retrains
    strip = lambda r: json.loads(
        json.dumps(
            {
                m: {p: {k: v for k, v in e.items() if k != "train_seconds_per_run"} for p, e in d.items()}
                for m, d in r.items()
            }
        )
    )
    assert strip(again) == strip(result)
    # another study's tasks into the same --out: refused before any work, never reported as this one's (issue 45, 4)
    with pytest.raises(ValueError, match="holds a study on tasks SauceBottlesCrate, not MustardInRightBin"):
        study(str(out), "quick", "core", base=base, workers=1, progress=False, tasks=["MustardInRightBin"])
    # a half-evaluated run is paired with a warning, not silently
    path = out / "eval" / "ppo_s0" / "episodes.csv"
    rows = read_episodes(path)
    first = next(r["prompt"] for r in rows if r["protocol"] == "unseen")
    write_episodes(
        path, [r for r in rows if not (r["protocol"] == "unseen" and r["prompt"] == first)]
    )  # one prompt unrun
    capsys.readouterr()
    partial = study(str(out), "quick", "core", report_only=True, progress=False)
    n = result["ppo"]["unseen"]["pairs_vs_base"]
    assert partial["ppo"]["unseen"]["incomplete_vs_base"] == [n - 1, n]
    assert f"ppo pairs {n - 1} of base's {n} unseen prompts" in capsys.readouterr().err


def test_pooling_averages_seeds_per_prompt_then_pairs():
    rows = lambda succ: [
        {"protocol": "unseen", "task": "T", "prompt": f"p{i}", "success": s} for i, s in enumerate(succ)
    ]
    pooled = pooled_rates({0: rows([1, 0, 1]), 1: rows([0, 0, 1])}, "unseen")
    assert pooled == {("T", "p0"): 0.5, ("T", "p1"): 0.0, ("T", "p2"): 1.0}
    # in key order, whatever the order of the episodes and the string hash seed (a CV over it is then exact)
    many = pooled_rates({0: rows([i % 2 for i in range(40)])[::-1], 1: rows([1] * 40)}, "unseen")
    assert list(many) == sorted(many)


def test_methods_and_sizes_are_validated():
    assert resolve_methods("core") == list(CORE)
    assert "mosar" in resolve_methods(["ppo"])
    with pytest.raises(ValueError, match="unknown study method"):
        resolve_methods(["dpo"])
    with pytest.raises(ValueError, match="unknown study size"):
        study("x", "huge")
    with pytest.raises(ValueError, match="unknown training task 'RubiksCubeOrBanana'"):
        study("x", "cpu", tasks=["SauceBottlesCrate", "RubiksCubeOrBanana"])  # an unseen task is not trained on
    runs = plan_runs(SIZES["cpu"], resolve_methods("all"))
    assert ("mosar", 1) in runs and ("grpo", 0) in runs and ("grpo", 1) not in runs


def test_run_configs_carry_method_ablation_and_seed(tmp_path):
    runs = plan_runs(SIZES["cpu"], resolve_methods(["core", "mosar-no-rl"]))
    assert ("mosar-no-rl", 0) in runs and ("mosar-no-rl", 1) not in runs  # the other methods: one seed at this size
    configs = run_configs(SIZES["cpu"], runs, "base", tmp_path)
    c = configs[("mosar-no-rl", 0)]
    assert (c.method, c.ablation, c.seed, c.checkpoint) == ("mosar", "no-rl", 0, "base") and c.out.endswith(
        "mosar-no-rl_s0"
    )
    assert (
        configs[("ppo", 1)].method == "ppo"
        and configs[("ppo", 1)].seed == 1
        and not configs[("ppo", 1)].infra.tensorboard
    )
    more = plan_runs(
        replace(SIZES["cpu"], extra_seeds=(0, 1)), resolve_methods(["mosar-no-rl"])
    )  # mosar study --extra-seeds 0 1
    assert ("mosar-no-rl", 1) in more and ("mosar", 1) in more
    later = plan_runs(replace(SIZES["cpu"], seeds=(2, 3)), resolve_methods(["ppo"]))  # mosar study --seeds 2 3
    assert later == [("ppo", 2), ("ppo", 3), ("mosar", 2), ("mosar", 3)]
    two = run_configs(
        replace(SIZES["cpu"], tasks=("SauceBottlesCrate", "MustardInRightBin")), [("mosar", 0)], "base", tmp_path
    )
    assert two[("mosar", 0)].tasks == ("SauceBottlesCrate", "MustardInRightBin")  # mosar study --tasks A B
    v = run_configs(SIZES["cpu"], [("mosar-velocity", 0), ("opsd-s-current", 0)], "base", tmp_path)
    assert (v[("mosar-velocity", 0)].method, v[("mosar-velocity", 0)].distill.distill_loss) == ("mosar", "velocity")
    assert (v[("opsd-s-current", 0)].method, v[("opsd-s-current", 0)].distill.teacher) == ("opsd-s", "current")
    a = run_configs(
        SIZES["cpu"], [("mosar-anchor", 0), ("ppo-anchor", 0), ("mosar-anchor-expert", 0)], "base", tmp_path
    )
    assert {(c.method, c.rl.rl_anchor, c.rl.anchor_prompt, c.rl.anchor_scope) for c in a.values()} == {
        ("mosar", 1.0, "teacher", "all"),
        ("ppo", 1.0, "teacher", "all"),
        ("mosar", 1.0, "teacher", "expert"),
    }
    e = run_configs(SIZES["cpu"], [("mosar-rl-expert-anchor", 0)], "base", tmp_path)[("mosar-rl-expert-anchor", 0)]
    assert (e.rl.rl_freeze, e.freeze, e.rl.anchor_scope, e.rl.rl_anchor) == (
        ("language_lora",),
        ("prefix",),
        "expert",
        1.0,
    )
    assert "mosar-velocity" in resolve_methods(["mosar-velocity"]) and "mosar-velocity" not in resolve_methods("all")


def test_a_run_counts_as_evaluated_only_with_its_log_and_every_protocol(tmp_path):
    d = tmp_path / "eval" / "mosar_s0"
    d.mkdir(parents=True)
    (d / "episodes.csv").write_text("protocol,task,success,steps\nood,A,1,10\nunseen,B,0,150\n")
    assert not evaluated(d, ("ood", "unseen"))  # no training log
    (d / "train_metrics.jsonl").write_text("{}\n")
    assert evaluated(d, ("ood", "unseen")) and not evaluated(d, ("ood", "unseen", "distractors"))
    assert not evaluated(tmp_path / "eval" / "ppo_s0", ("ood",))
