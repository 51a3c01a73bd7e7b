"""mosar.diagnostics.milestone (benchmarks/ppo_milestone.py drives it): the milestone's verdict names each condition with its measured value and is
met only when every one holds."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mosar.eval.stats import PairedComparison

from mosar.diagnostics import milestone as ppo_milestone


def _d(mean: float, t: float) -> PairedComparison:
    return PairedComparison(320, mean, t, 0, 0, 0, mean - 0.05, mean + 0.05)


def test_the_milestone_is_met_only_when_every_condition_holds():
    verdict = ppo_milestone.milestone_verdict
    ok_base, ok_ctl = _d(0.16, 3.5), {"random": _d(0.11, 3.2)}
    met, lines = verdict(ok_base, ok_ctl, 2, 30)
    assert met and len(lines) == 4 and all(line.startswith("  met") for line in lines)
    assert "+16.0 points, t 3.50" in lines[0]
    assert verdict(_d(0.15 - 1e-12, 3.0), {"shuffle": _d(0.10 - 1e-12, 3.0)}, 2, 30)[0]  # the bounds themselves meet it
    misses = [
        verdict(_d(0.14, 3.5), ok_ctl, 2, 30),  # below +15 over the base
        verdict(_d(0.16, 2.9), ok_ctl, 2, 30),  # t below 3
        verdict(ok_base, {"random": _d(0.09, 3.2)}, 2, 30),  # below +10 over the control
        verdict(ok_base, ok_ctl | {"shuffle": _d(0.12, 2.5)}, 2, 30),  # one control of two not beaten at t >= 3
        verdict(ok_base, {}, 2, 30),  # no control at all
        verdict(ok_base, {"negate": _d(0.5, 9.0)}, 2, 30),  # beating the negated run is no random control
        verdict(ok_base, ok_ctl, 1, 30),  # one seed
        verdict(ok_base, ok_ctl, 2, 31),
    ]  # too many iterations
    for met, lines in misses:
        assert not met and sum(line.startswith("  MISS") for line in lines) == 1, lines


def test_prompt_trend_is_last_draw_minus_first_per_prompt(tmp_path):
    draws = [("a", 0.2), ("b", 0.5), ("a", 0.3), ("c", 0.9), ("a", 0.6), ("b", 0.4)]  # c drawn once: no trend
    (tmp_path / "train_metrics.jsonl").write_text(
        "".join(
            json.dumps({"iteration": i, "success": s, "rl_prompt": {"T": p}}) + "\n" for i, (p, s) in enumerate(draws)
        )
    )
    assert sorted(ppo_milestone.prompt_trend(tmp_path)) == pytest.approx(
        [-0.1, 0.4], abs=1e-9
    )  # a wrong draw is off by >= 0.1
    (tmp_path / "train_metrics.jsonl").write_text(json.dumps({"iteration": 0, "success": 0.5}) + "\n")
    assert ppo_milestone.prompt_trend(tmp_path) == []  # a log without prompts
    mixed = [
        {"a": [1, 4], "b": [2, 4]},
        {"a": [3, 4], "b": [2, 4]},
        {"a": [2, 4], "b": [1, 4]},
    ]  # every prompt each time
    (tmp_path / "train_metrics.jsonl").write_text(
        "".join(
            json.dumps({"iteration": i, "success": 0.0, "rl_prompt_success": {"T": m}}) + "\n"
            for i, m in enumerate(mixed)
        )
    )
    assert sorted(ppo_milestone.prompt_trend(tmp_path)) == pytest.approx([-0.25, 0.25], abs=1e-9)


def test_the_base_reference_is_its_evaluation_on_each_iterations_wave_prompts(tmp_path):
    base = [
        {"task": "T", "prompt": p, "success": s} for p, s in (("a", 1), ("a", 0), ("b", 1), ("c", 0))
    ]  # a .5, b 1, c 0
    logs = [
        {"iteration": 0, "success": 0.1, "rl_prompt_waves": [{"T": "a"}, {"T": "b"}]},
        {"iteration": 1, "success": 0.2, "rl_prompt": {"T": "c"}},  # one wave, the older log
        {"iteration": 2, "success": 0.3, "rl_prompt_waves": [{"T": "a"}, {"T": "z"}]},  # z: never evaluated
        {"iteration": 3, "success": 0.4, "rl_prompt_success": {"T": {"a": [0, 2], "b": [1, 6]}}},  # mixed: by episodes
    ]
    (tmp_path / "train_metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in logs))
    ref = ppo_milestone.base_on_iteration_prompts(tmp_path, base)
    assert ref[:2] == pytest.approx([0.75, 0.0], abs=1e-9) and ref[2] != ref[2]  # NaN
    assert ref[3] == pytest.approx((2 * 0.5 + 6 * 1.0) / 8, abs=1e-9)  # unweighted: 0.75


def test_a_run_counts_as_done_only_with_its_evaluation_and_whole_log(tmp_path):
    done = ppo_milestone.evaluated_run
    assert not done(tmp_path, 3)
    (tmp_path / "summary.json").write_text("{}")
    assert not done(tmp_path, 3)  # evaluated, log not yet copied: the run is retrained/resumed
    (tmp_path / "train_metrics.jsonl").write_text("".join(json.dumps({"iteration": i}) + "\n" for i in range(2)))
    assert not done(tmp_path, 3)  # a log shorter than the run asked for
    assert done(tmp_path, 2)


def test_the_summary_holds_the_gains_in_points_with_the_settings():
    s = ppo_milestone.milestone_summary(_d(0.16, 3.5), {"shuffle": _d(0.12, 3.1)}, [0, 1], 8, True, {"lr": 4e-6})
    assert s["gain"] == pytest.approx(16.0) and s["t"] == pytest.approx(3.5)
    assert s["gain_vs_control"] == {"shuffle": pytest.approx(12.0)} and s["t_vs_control"] == {
        "shuffle": pytest.approx(3.1)
    }
    assert s["seeds"] == [0, 1] and s["iterations"] == 8 and s["met"] and s["settings"] == {"lr": 4e-6}
    assert s["seeds_vs_control"] == {"shuffle": [0, 1]}  # by default the true run's seeds
    json.dumps(s)  # written as JSON


def _evaluation(d, success: list[int], iterations: int = 0) -> None:
    """A synthetic evaluation of mosar eval's columns (one prompt, 40 layouts) and, for a trained run, its log."""
    d.mkdir(parents=True)
    head = "task,protocol,prompt,prompt_type,seed,layout,distractors,success,steps,other_scorer,other_success,outcome"
    rows = [f"T,trained,p,S-PROP,7,{i},0,{s},10,,,{'success' if s else 'never_grasped'}" for i, s in enumerate(success)]
    (d / "episodes.csv").write_text("\n".join([head, *rows]) + "\n")
    (d / "summary.json").write_text("{}")
    if iterations:
        log = [{"iteration": i, "success": 0.5, "rl_prompt": {"T": "p"}} for i in range(iterations)]
        (d / "train_metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))


def test_report_only_pools_a_control_run_at_fewer_seeds_over_its_own_seeds(tmp_path):
    """A control added later at one seed of two (the constant control beside crossfit/): the report pools the true
    run over both seeds against the base and compares it with the control at the control's seed only, and the
    verdict counts the fewer seeds."""
    ev = tmp_path / "eval"
    _evaluation(ev / "base", [1] * 10 + [0] * 30)
    _evaluation(ev / "s0" / "none", [1] * 20 + [0] * 20, 3)
    _evaluation(ev / "s1" / "none", [1] * 16 + [0] * 24, 3)
    _evaluation(ev / "s0" / "constant", [0] * 40, 3)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "ppo_milestone.py"
    args = ["--out", str(tmp_path), "--seeds", "0", "1", "--controls", "constant", "--iterations", "3", "--report-only"]
    done = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["seeds"] == [0, 1] and s["gain"] == pytest.approx(100 * (0.45 - 0.25))  # both seeds pooled
    assert s["seeds_vs_control"] == {"constant": [0]}
    assert s["gain_vs_control"]["constant"] == pytest.approx(50.0)  # seed 0's 0.5 against 0.0, not the pooled 0.45
    assert "MISS 1 seed(s) pooled" in done.stdout


def test_drift_ratios_undo_the_cap_on_both_drift_and_update():
    logs = [
        {"iteration": 0, "drift": 0.0, "update_norm/expert": 0.0},  # the warm-up: no actor update
        {"iteration": 1, "drift": 2e-4, "update_norm/expert": 0.02},
        {"iteration": 2, "drift": 3e-4, "drift_uncapped": 1.2e-2, "drift_cap_factor": 0.1, "update_norm/expert": 2e-3},
    ]
    assert ppo_milestone.drift_ratios(logs) == pytest.approx([0.5, 30.0], rel=1e-9)  # capped: 3e-4 / 2e-3^2 = 75


def test_update_totals_are_the_path_length_and_the_random_walk_distance():
    logs = [{"iteration": 0}, {"iteration": 1, "update_norm/expert": 3.0}, {"iteration": 2, "update_norm/expert": 4.0}]
    path, walk = ppo_milestone.update_totals(logs)
    assert path == pytest.approx(7.0, rel=1e-9) and walk == pytest.approx(5.0, rel=1e-9)  # 3 + 4 and |(3, 4)|


def _trained_run(d, wins: int, norms: list[float]) -> str:
    _evaluation(d, [1] * wins + [0] * (40 - wins))
    log = [{"iteration": i, "update_norm/expert": n} for i, n in enumerate(norms)]
    (d / "train_metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    return str(d)


def test_step_vs_gain_pairs_each_run_with_the_base_and_ranks_gain_against_path_length(tmp_path):
    ev = tmp_path / "eval"
    _evaluation(ev / "base", [1] * 10 + [0] * 30)
    runs = [  # gain falls with the path length (0.03, 0.05, 0.08), not with the random walk (0.017, 0.05, 0.028)
        _trained_run(ev / "s0" / "none", 22, [0.01] * 3),
        _trained_run(ev / "s1" / "none", 16, [0.05]),
        _trained_run(ev / "s2" / "none", 4, [0.01] * 8),
    ]
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "step_vs_gain.py"
    run = lambda *args: subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True)  # noqa: E731
    done = run(*runs)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    diff = np.array([0.0] * 10 + [1.0] * 12 + [0.0] * 18)  # run s0 against the base, per paired episode
    t = diff.mean() / (diff.std(ddof=1) / np.sqrt(len(diff)))
    assert lines[1].split()[1:] == ["3", "0.030", "0.0173", "+30.0", f"{t:.2f}", "40"]
    assert lines[2].split()[1:5] == ["1", "0.050", "0.0500", "+15.0"]
    assert lines[3].split()[1:5] == ["8", "0.080", "0.0283", "-15.0"]
    assert "-1.00 (exact permutation p 0.333" in lines[-1]  # 2 of the 3! pairings reach |rho| = 1
    assert "need" in run(*runs[:2]).stdout.splitlines()[-1]  # two runs: no correlation claimed
    missing = run(str(tmp_path / "nope"))
    assert missing.returncode != 0 and "nope" in missing.stderr
    _evaluation(tmp_path / "short" / "eval" / "base", [1] * 10 + [0] * 20)  # 30 episodes against the run's 40
    unpaired = run(runs[0], "--base", str(tmp_path / "short" / "eval" / "base"))
    assert unpaired.returncode != 0 and "not a paired evaluation" in unpaired.stderr
    other = run(runs[0], "--protocol", "unseen")
    assert other.returncode != 0 and "no 'unseen' episodes" in other.stderr


def test_report_only_on_a_directory_without_an_evaluation_names_it(tmp_path):
    """--report-only on a mistyped --out: a clear error naming the missing evaluation, nothing written."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "ppo_milestone.py"
    out = tmp_path / "typo"
    done = subprocess.run(
        [sys.executable, str(script), "--out", str(out), "--report-only"], capture_output=True, text=True, timeout=300
    )
    assert done.returncode != 0 and "holds no evaluation" in done.stderr and str(out) in done.stderr
    assert not out.exists()
