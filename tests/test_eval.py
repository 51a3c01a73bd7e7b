"""Protocols, prompt-file validation, a tiny end-to-end evaluation and report generation."""

import json
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosar.envs.tabletop import EnvConfig
from mosar.eval import protocols as P
from mosar.eval.report import report, training_log
from mosar.eval.summary import COLUMNS, read_episodes, summarise, write_episodes


def test_protocol_sizes_follow_the_paper():
    assert len(P.trained()) == 4 * 10 * 2 * 4  # 320 trials per policy
    assert len(P.unseen()) == 4 * 25 * 4  # 400
    assert len(P.ood()) == 3 * 3 * 12  # 108
    assert len(P.goal_swap()) == 4 * 24
    assert len(P.distractors()) == 4 * 24 and all(r.distractors for r in P.distractors())
    tr = P.trained()
    per_prompt = {}
    for r in tr:
        per_prompt.setdefault((r.task, r.prompt), set()).add((r.seed, r.env_index))
    assert all(len(v) == 8 for v in per_prompt.values())  # eight trials, eight layouts per prompt
    gs = P.goal_swap()
    assert {r.task for r in gs} == {
        "SaladDressingCrate",
        "MustardInLeftBin",
        "SmallerObjectButterInBin",
        "BowlStackingRightOnLeft",
    }
    assert all(r.seed == 7 and r.prompt_type == "default" and r.scorer for r in gs)


def test_prompt_file_validation(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text(
        "SauceBottlesCrate:\n  - {text: 'Put the sauce in the crate', type: S-LANG}\n  - 'Sauce into crate'\n"
    )
    data = P.load_prompt_file(good)
    assert data["SauceBottlesCrate"] == [("Put the sauce in the crate", "S-LANG"), ("Sauce into crate", "custom")]
    assert len(P.from_prompt_file(good)) == 2 * 4
    cases = {
        "NoTask:\n  - {text: a}\n": "unknown task 'NoTask'",
        "SauceBottlesCrate:\n  - {text: '  '}\n": r"SauceBottlesCrate\[0\] has an empty text",
        "SauceBottlesCrate:\n  - {text: ok, type: S-XYZ}\n": r"unknown type 'S-XYZ'",
        "SauceBottlesCrate: []\n": "non-empty list",
        "[1, 2]\n": "must map task names",
        "SauceBottlesCrate: [\n": "not valid YAML",
        "SauceBottlesCrate:\n  - {text: ok, type: [a]}\n": r"unknown type \['a'\]",  # a list, not a TypeError
        'SauceBottlesCrate:\n  - "bad \\ud800 text"\n': "lone surrogate",
        "SauceBottlesCrate:\n  - &a ok\n  - *a\n": "aliases .* are not allowed",
        "SauceBottlesCrate:\n  - " + "x" * 1001 + "\n": "1,001 characters; at most 1000",
    }
    for i, (text, msg) in enumerate(cases.items()):
        f = tmp_path / f"bad{i}.yaml"
        f.write_text(text)
        with pytest.raises(ValueError, match=msg):
            P.load_prompt_file(f)
    with pytest.raises(FileNotFoundError):
        P.load_prompt_file(tmp_path / "missing.yaml")
    big = tmp_path / "big.yaml"
    big.write_text("SauceBottlesCrate:\n" + "  - 'put the sauce in the crate'\n" * 40_000)
    with pytest.raises(ValueError, match="bytes; at most 1,048,576 are read"):
        P.load_prompt_file(big)
    bomb = tmp_path / "bomb.yaml"  # the 435-byte billion-laughs shape: refused at its first alias, in no time
    bomb.write_text(
        "a: &a ['x','x','x','x','x','x','x','x','x']\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
        "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\nd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\nSauceBottlesCrate: [*d]\n"
    )
    with pytest.raises(ValueError, match="aliases"):
        P.load_prompt_file(bomb)
    with pytest.raises(ValueError, match="unknown protocol"):
        P.build("everything")


def _fixture_run(path, rates):
    rows = []
    for (task, prompt), k in rates.items():
        for i in range(4):
            rows.append(
                {
                    "task": task,
                    "protocol": "unseen",
                    "prompt": prompt,
                    "prompt_type": "S-LANG",
                    "seed": 7 + i,
                    "layout": 0,
                    "distractors": 0,
                    "success": int(i < k),
                    "steps": 10,
                    "other_scorer": "",
                    "other_success": "",
                }
            )
    path.mkdir(parents=True)
    write_episodes(path / "episodes.csv", rows)
    return rows


def test_summary_and_report_from_fixture_runs(tmp_path):
    _fixture_run(
        tmp_path / "base",
        {("SauceBottlesCrate", "p1"): 1, ("SauceBottlesCrate", "p2"): 2, ("MustardInRightBin", "p3"): 0},
    )
    _fixture_run(
        tmp_path / "mosar",
        {("SauceBottlesCrate", "p1"): 3, ("SauceBottlesCrate", "p2"): 2, ("MustardInRightBin", "p3"): 4},
    )
    s = summarise(read_episodes(tmp_path / "base" / "episodes.csv"))
    assert s["unseen"]["tasks"]["SauceBottlesCrate"]["success"] == pytest.approx(3 / 8)
    assert s["unseen"]["prompt_mean"] == pytest.approx((0.25 + 0.5 + 0.0) / 3)
    metrics = tmp_path / "train"
    metrics.mkdir()
    (metrics / "metrics.jsonl").write_text(
        "\n".join(
            json.dumps(
                {
                    "iteration": i,
                    "success": 0.1 * i,
                    "clip_fraction": 0.05,
                    "s": 1.0,
                    "SauceBottlesCrate/w": 1.0,
                    "SauceBottlesCrate/lambda": 5.5 + i,
                    "SauceBottlesCrate/r_T_raw": 0.5,
                    "SauceBottlesCrate/r_S_raw": 0.2,
                }
            )
            for i in range(3)
        )
        + "\n"
    )
    out = report([str(tmp_path / "base"), str(tmp_path / "mosar")], str(tmp_path / "report"), train_logs=[str(metrics)])
    text = out.read_text()
    assert "Prompt-level comparison" in text and "| unseen | mosar | 3 | +50.0 |" in text
    assert "2 / 0 / 1" in text  # won / lost / tied
    assert "another benchmark" in text  # the paper's numbers, labelled
    for png in ("prompt_distribution_unseen.png", "training_curves.png", "gate_lambda.png"):
        assert (tmp_path / "report" / png).stat().st_size > 1000
    comp = json.loads((tmp_path / "report" / "comparisons.json").read_text())
    assert comp["unseen/mosar"]["mean_difference"] == pytest.approx(0.5)
    with pytest.raises(FileNotFoundError, match="episodes.csv"):
        report([str(tmp_path / "nothing")], str(tmp_path / "r2"))


def test_report_reads_a_studys_training_log_beside_its_episodes(tmp_path):
    _fixture_run(tmp_path / "base", {("SauceBottlesCrate", "p1"): 1})
    study_eval = tmp_path / "eval" / "mosar_s0"  # mosar study copies each run's log here as train_metrics.jsonl
    _fixture_run(study_eval, {("SauceBottlesCrate", "p1"): 3})
    log = study_eval / "train_metrics.jsonl"
    log.write_text(
        "\n".join(json.dumps({"iteration": i, "success": 0.2 * i, "clip_fraction": 0.0, "s": 1.0}) for i in range(3))
        + "\n"
    )
    assert training_log(str(study_eval)) == log and training_log(str(log)) == log
    out = report([str(tmp_path / "base"), str(study_eval)], str(tmp_path / "r"), train_logs=[str(study_eval)])
    assert (tmp_path / "r" / "training_curves.png").stat().st_size > 1000 and "training_curves.png" in out.read_text()
    with pytest.raises(FileNotFoundError, match="no training log at .*nowhere"):
        report([str(tmp_path / "base")], str(tmp_path / "r3"), train_logs=[str(tmp_path / "nowhere")])
    assert not (tmp_path / "r3").exists()  # refused before writing anything


def test_tiny_evaluation_end_to_end(tmp_path):
    from mosar.eval.run import evaluate
    from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
    from mosar.policy.checkpoint import save_policy

    torch.manual_seed(0)
    ck = save_policy(
        tmp_path / "ck",
        BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=8)),
    )
    prompts = tmp_path / "p.yaml"
    prompts.write_text("BowlStackingLeftOnRight:\n  - {text: 'stack the left bowl on the right one', type: S-LANG}\n")
    s = evaluate(str(ck), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False)
    rows = read_episodes(tmp_path / "ev" / "episodes.csv")
    assert len(rows) == 4 and list(rows[0]) == COLUMNS
    assert s["protocols"]["prompts"]["episodes"] == 4
    assert (tmp_path / "ev" / "report.md").exists()
    # a second call finds the finished protocol in episodes.csv, runs nothing again and keeps the time it took
    written = (tmp_path / "ev" / "episodes.csv").stat().st_mtime_ns
    s2 = evaluate(str(ck), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False)
    assert s2["episodes"] == 4 and (tmp_path / "ev" / "episodes.csv").stat().st_mtime_ns == written
    assert s2["seconds"] >= s["seconds"] and s2["sampler"] == "euler"
    # the rollouts' hybrid sampler: its episodes never resume into (or mix with) the Euler ones
    with pytest.raises(ValueError, match="differs in sampler: sampler 'euler' there, 'hybrid \\(J 3, nu 0.5\\)' now"):
        evaluate(
            str(ck),
            ["prompts"],
            str(tmp_path / "ev"),
            prompts=str(prompts),
            reps=1,
            workers=1,
            progress=False,
            sampler="hybrid",
        )
    with pytest.raises(ValueError, match="unknown sampler 'sde'"):
        evaluate(str(ck), ["prompts"], str(tmp_path / "ev2"), prompts=str(prompts), progress=False, sampler="sde")
    s3 = evaluate(
        str(ck),
        ["prompts"],
        str(tmp_path / "ev3"),
        prompts=str(prompts),
        reps=1,
        workers=1,
        progress=False,
        sampler="hybrid",
    )
    assert s3["episodes"] == 4 and s3["sampler"] == "hybrid (J 3, nu 0.5)"
    # another protocol into the same directory adds its episodes; the earlier ones stay
    s4 = evaluate(
        str(ck),
        ["teacher"],
        str(tmp_path / "ev"),
        trials=1,
        tasks=["BowlStackingLeftOnRight"],
        workers=1,
        progress=False,
    )
    assert set(s4["protocols"]) == {"prompts", "teacher"} and s4["episodes"] == 5
    assert {r["protocol"] for r in read_episodes(tmp_path / "ev" / "episodes.csv")} == {"prompts", "teacher"}
    # another time limit, or another checkpoint (even at the same path), never reports the kept episodes as its own
    with pytest.raises(ValueError, match="differs in time_limit"):
        evaluate(
            str(ck),
            ["teacher"],
            str(tmp_path / "ev"),
            trials=1,
            tasks=["BowlStackingLeftOnRight"],
            workers=1,
            progress=False,
            time_limit=8,
        )
    torch.manual_seed(1)
    other = save_policy(
        tmp_path / "other",
        BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=8)),
    )
    with pytest.raises(ValueError, match="differs in policy"):
        evaluate(str(other), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False)
    with pytest.raises(ValueError, match="differs in num_steps"):
        evaluate(
            str(ck),
            ["prompts"],
            str(tmp_path / "ev"),
            prompts=str(prompts),
            reps=1,
            workers=1,
            progress=False,
            num_steps=2,
        )
    # a directory from before identities: accepted only when its summary names this checkpoint and setting
    (tmp_path / "ev" / "identity.json").unlink()
    with pytest.raises(ValueError, match="recorded no identity"):
        evaluate(str(other), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False)
    assert (
        evaluate(str(ck), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False)[
            "episodes"
        ]
        == 5
    )
    assert (tmp_path / "ev" / "identity.json").exists()
    # another prompt file into the same directory: refused, not reported as one run's prompts (issue 45, case 2)
    other_prompts = tmp_path / "q.yaml"
    other_prompts.write_text("BowlStackingLeftOnRight:\n  - {text: 'put one bowl onto the other', type: S-LANG}\n")
    with pytest.raises(ValueError, match="differs in prompts"):
        evaluate(
            str(ck), ["prompts"], str(tmp_path / "ev"), prompts=str(other_prompts), reps=1, workers=1, progress=False
        )
    for garbage in ("[1]", "{not json", b"\xff\xfe"):  # a list, broken JSON, not UTF-8: each named in one line
        path = tmp_path / "ev" / "identity.json"
        path.write_bytes(garbage) if isinstance(garbage, bytes) else path.write_text(garbage)
        with pytest.raises(ValueError, match="identity.json' is not an evaluation identity"):
            evaluate(
                str(ck), ["prompts"], str(tmp_path / "ev"), prompts=str(prompts), reps=1, workers=1, progress=False
            )


def test_episode_noise_does_not_depend_on_the_batch():
    import numpy as np

    from mosar.eval.rollout import EpisodeRequest, episode_seed
    from mosar.policy.act import policy_actions
    from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig

    torch.manual_seed(0)
    pol = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    a = EpisodeRequest("SauceBottlesCrate", "put the sauce in the crate", "custom", 7, 3)
    b = EpisodeRequest("SauceBottlesCrate", "sauce to crate", "custom", 7, 4)
    assert episode_seed(a) == episode_seed(a) != episode_seed(b)
    rng = np.random.default_rng(0)
    obs = {
        "external": rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
        "state": rng.normal(size=(2, 6)).astype(np.float32),
    }
    gen = lambda r: torch.Generator().manual_seed(episode_seed(r))
    alone = policy_actions(pol, obs, [a.prompt], [gen(a)], 4, np.array([1]))
    paired = policy_actions(pol, obs, [b.prompt, a.prompt], [gen(b), gen(a)], 4, np.array([0, 1]))
    assert np.allclose(alone[0], paired[1], atol=1e-5)
    # the hybrid sampler's draws (step index, Gaussian) are the episode's own too, and do change the chunk
    sde = (3, 0.5)
    alone_h = policy_actions(pol, obs, [a.prompt], [gen(a)], 4, np.array([1]), sde=sde)
    paired_h = policy_actions(pol, obs, [b.prompt, a.prompt], [gen(b), gen(a)], 4, np.array([0, 1]), sde=sde)
    assert np.allclose(alone_h[0], paired_h[1], atol=1e-5)
    assert not np.allclose(alone_h[0], alone[0], atol=1e-3)


def test_evaluation_takes_n_and_time_limit_from_the_checkpoint_and_arguments(tmp_path):
    from mosar.eval.run import eval_settings
    from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
    from mosar.policy.checkpoint import save_policy

    policy = BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4))
    trained = str(
        save_policy(tmp_path / "trained", policy, {"kind": "posttrained", "train_config": {"num_denoise_steps": 4}})
    )
    base = str(save_policy(tmp_path / "base", policy))
    n, env = eval_settings(trained, policy)
    assert n == 4 and env.image_size == 32 and env.time_limit == 150
    assert eval_settings(base, policy)[0] == 10
    n, env = eval_settings(trained, policy, num_steps=6, time_limit=40)
    assert (n, env.time_limit) == (6, 40)
    with pytest.raises(ValueError, match="num_steps"):
        eval_settings(trained, policy, num_steps=0)
    from mosar.method.config import SMOKE_TRAIN

    grouped = SMOKE_TRAIN.override(num_denoise_steps=5).to_dict()  # what the trainer writes today: N in "rollout"
    nested = str(save_policy(tmp_path / "nested", policy, {"kind": "posttrained", "train_config": grouped}))
    assert eval_settings(nested, policy)[0] == 5


def test_episodes_are_written_as_waves_end_and_a_cut_protocol_resumes_where_it_stopped(tmp_path):
    """A server or evaluation killed mid-protocol keeps the waves it finished; the next call runs only
    the rest (per-episode keys, not per-protocol)."""
    from mosar.eval.rollout import run_episodes
    from mosar.eval.run import build_requests, evaluate
    from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
    from mosar.policy.checkpoint import load_policy, save_policy

    torch.manual_seed(0)
    ck = save_policy(
        tmp_path / "ck",
        BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=8)),
    )
    reqs = build_requests(["teacher"], trials=1, tasks=["BowlStackingLeftOnRight", "SauceBottlesCrate"])
    seen = []
    run_episodes(
        load_policy(ck),
        reqs,
        workers=1,
        wave=1,
        progress=False,
        on_wave=lambda res: seen.append(len(res)),
        env_config=EnvConfig(image_size=32, time_limit=8),
    )
    assert seen == [1, 2]
    full = evaluate(
        str(ck),
        ["teacher"],
        str(tmp_path / "ev"),
        trials=1,
        tasks=["BowlStackingLeftOnRight", "SauceBottlesCrate"],
        workers=1,
        progress=False,
        time_limit=8,
    )
    rows = read_episodes(tmp_path / "ev" / "episodes.csv")
    write_episodes(tmp_path / "ev" / "episodes.csv", rows[:1])  # as if killed after the first wave
    again = evaluate(
        str(ck),
        ["teacher"],
        str(tmp_path / "ev"),
        trials=1,
        tasks=["BowlStackingLeftOnRight", "SauceBottlesCrate"],
        workers=1,
        progress=False,
        time_limit=8,
    )
    assert again["episodes"] == full["episodes"] == 2
    assert read_episodes(tmp_path / "ev" / "episodes.csv") == rows


def test_report_keeps_every_run_and_says_when_settings_differ(tmp_path, capsys):
    """Two runs whose directories share a name are both reported (issue 45, case 3); duplicate labels are refused;
    runs evaluated under other settings (identity.json) are compared with a warning."""
    from mosar.eval.identity import eval_identity
    from mosar.eval.report import report

    _fixture_run(tmp_path / "X" / "a" / "eval", {("SauceBottlesCrate", "p1"): 0})
    _fixture_run(tmp_path / "Y" / "b" / "eval", {("SauceBottlesCrate", "p1"): 4})
    runs = [str(tmp_path / "X" / "a" / "eval"), str(tmp_path / "Y" / "b" / "eval")]
    text = report(runs, str(tmp_path / "r")).read_text()
    assert "| unseen | 0.0 | 100.0 |" in text and "`a/eval`" in text and "`b/eval`" in text
    with pytest.raises(ValueError, match="labels must differ, got x twice"):
        report(runs, str(tmp_path / "r2"), labels=["x", "x"])
    with pytest.raises(ValueError, match="given twice"):
        report([runs[0], runs[0]], str(tmp_path / "r3"))
    for run, limit in zip(runs, (16, 150)):
        (Path(run) / "identity.json").write_text(json.dumps(eval_identity("d", "euler", 10, 4, "v1", limit)))
    text = report(runs, str(tmp_path / "r4")).read_text()
    assert "**Warning**: `b/eval` was evaluated under other settings than `a/eval`: time_limit 16 vs 150" in text
    assert "time_limit 16 vs 150" in capsys.readouterr().err


def test_a_second_evaluation_into_a_busy_out_fails_at_once(tmp_path):
    """Two evaluations into one --out lost rows (issue 45, case 6): the second now fails, naming the holder."""
    from mosar.eval.run import evaluate
    from mosar.io import exclusive_dir
    from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
    from mosar.policy.checkpoint import save_policy

    ck = save_policy(
        tmp_path / "ck",
        BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)),
    )
    out = tmp_path / "ev"
    out.mkdir()
    with exclusive_dir(out, "evaluation"):  # as another process's running evaluation holds it
        with pytest.raises(ValueError, match="is in use by another evaluation"):
            evaluate(str(ck), ["teacher"], str(out), trials=1, tasks=["MustardInRightBin"], workers=1, progress=False)
    assert not (out / "episodes.csv").exists()


_yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=30),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=12), kids, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.dictionaries(
        st.sampled_from(["SauceBottlesCrate", "MustardInRightBin", "NoSuchTask"]) | st.text(max_size=8),
        _yaml_values,
        max_size=3,
    )
)
def test_prompt_file_loading_accepts_or_names_the_problem_in_one_bounded_line(tmp_path, data):
    """Property: whatever a YAML prompt file holds, loading returns valid prompts or raises ValueError with a short
    message, never another exception (issue 45's property test for prompt files)."""
    import yaml

    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump(data, allow_unicode=True))
    try:
        out = P.load_prompt_file(f)
    except ValueError as e:
        assert len(str(e)) < 1000 and "\n" not in str(e)
    else:
        for task, entries in out.items():
            assert task in data and all(isinstance(t, str) and t.strip() and ty in P.PROMPT_TYPES for t, ty in entries)


def test_report_on_a_torn_or_foreign_csv_names_the_file_in_one_line(tmp_path):
    from mosar.eval.report import report

    rows = _fixture_run(tmp_path / "a", {("SauceBottlesCrate", "p1"): 2})
    text = (tmp_path / "a" / "episodes.csv").read_text()
    (tmp_path / "a" / "episodes.csv").write_text(text[: len(text) - 12])  # a write killed mid-line
    with pytest.raises(ValueError, match=r"episodes.csv', row \d+: success / steps must be integers"):
        report([str(tmp_path / "a")], str(tmp_path / "r"))
    (tmp_path / "a" / "episodes.csv").write_text("task,prompt\nA,b\n")
    with pytest.raises(ValueError, match="lacks the column.*protocol, success, steps"):
        report([str(tmp_path / "a")], str(tmp_path / "r"))
    assert rows
