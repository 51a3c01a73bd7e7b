"""The console script exists, lists its subcommands and refuses bad input with a clear message."""

import ast
import inspect
import json
import os
import subprocess
import sys
from dataclasses import fields as dataclass_fields
from dataclasses import replace
from typing import get_args

import pytest

from mosar.cli import EvalActing, EvalCommand, EvalEpisodes, Protocol, main, parse_train_args
from mosar.eval.protocols import PROTOCOLS
from mosar.eval.run import evaluate
from mosar.configs import literal_choices
from mosar.pretrain.bc import PRETRAIN_GROUPS
from mosar.method.config import GROUPS, TrainConfig, train_preset
from mosar.pretrain import PretrainConfig


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "mosar.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for name in ("selfcheck", "constants", "tau-lo"):
        assert name in out.stdout


def test_constants_json(capsys):
    assert main(["constants", "--preset", "paper-realm", "--json-out"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["gate"]["tau_lo"] == 0.15 and data["optimizer_steps_per_iteration"] == 32


def test_unknown_preset_is_refused():
    out = subprocess.run(
        [sys.executable, "-m", "mosar.cli", "constants", "--preset", "nope"], capture_output=True, text=True
    )
    assert out.returncode != 0
    assert "nope" in out.stderr


def test_selfcheck_passes():
    assert main(["selfcheck", "--samples", "40000", "--steps", "100"]) == 0


def test_bad_arguments_get_one_line_before_any_start_up(tiny_base, tmp_path, capsys):
    """Each bad argument: exit 2 and one 'mosar: error:' line naming the value, no traceback, nothing left behind."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    cases = [
        (["train", "--checkpoint", tiny_base, "--out", str(blocker / "run")], "is not a writable directory"),
        (["eval", "--checkpoint", tiny_base, "--out", str(blocker / "ev")], "is not a writable directory"),
        (["train", "--checkpoint", tiny_base, "--out", str(tmp_path / "r1"), "--tasks"], "tasks is empty"),
        (
            ["train", "--checkpoint", tiny_base, "--out", str(tmp_path / "r2"), "--workers", "-2"],
            "workers must be >= 0",
        ),
        (
            ["train", "--checkpoint", tiny_base, "--out", str(tmp_path / "r3"), "--threads", "-1"],
            "threads must be >= 0",
        ),
        (["serve", "--checkpoint", tiny_base, "--port", "70000"], "--port must be in 0..65535, got 70000"),
        (
            ["eval", "--checkpoint", "x", "--server", "ws://127.0.0.1:9", "--out", str(tmp_path / "ev2")],
            "no policy server at",
        ),
        (
            ["calibrate", "--checkpoint", tiny_base, "--suite", "v9", "--out", str(tmp_path / "cal")],
            "unknown suite 'v9'",
        ),
        # issue 45: bad counts, tasks and sizes named at once, not accepted or a traceback
        (
            ["eval", "--checkpoint", tiny_base, "--out", str(tmp_path / "e3"), "--workers", "-3"],
            "--workers must be an integer >= 0",
        ),
        (
            ["eval", "--checkpoint", tiny_base, "--out", str(tmp_path / "e4"), "--protocols", "ood", "--trials", "-2"],
            "--trials must be an integer >= 1, got -2",
        ),
        (
            ["eval", "--checkpoint", tiny_base, "--out", str(tmp_path / "e5"), "--reps", "-1"],
            "--reps must be an integer >= 1",
        ),
        (
            [
                "eval",
                "--checkpoint",
                tiny_base,
                "--out",
                str(tmp_path / "e6"),
                "--protocols",
                "teacher",
                "--tasks",
                "NoSuch",
            ],
            "unknown training task 'NoSuch' in --tasks",
        ),
        (
            [
                "eval",
                "--checkpoint",
                tiny_base,
                "--out",
                str(tmp_path / "e7"),
                "--protocols",
                "goal-swap",
                "--tasks",
                "NoSuch",
            ],
            "unknown training task 'NoSuch'",
        ),
        (
            ["eval", "--checkpoint", tiny_base, "--out", str(tmp_path / "e7b"), "--protocols", "distractors"]
            + ["--tasks", "NoSuch"],
            "unknown training task 'NoSuch'",
        ),
        (
            [
                "eval",
                "--checkpoint",
                tiny_base,
                "--out",
                str(tmp_path / "e8"),
                "--protocols",
                "ood",
                "--tasks",
                "MustardInRightBin",
            ],
            "the ood protocol runs the held-out tasks",
        ),
        (["serve", "--checkpoint", tiny_base, "--max-message-mb", "inf"], "--max-message-mb must be in"),
        (["demo", "--out", str(blocker / "demo")], "is not a writable directory"),
        (["calibrate", "--checkpoint", tiny_base, "--out", str(blocker / "cal")], "is not a writable directory"),
        (["record", "--task", "MustardInRightBin", "--out", str(blocker / "x.gif")], "--out's directory"),
        (["expert", "--episodes", "1", "--out", str(blocker / "x.json")], "--out's directory"),
    ]
    for argv, message in cases:
        try:
            code = main(argv)
        except SystemExit as e:  # tyro reports a config's ValueError in its own box, exit 2
            code = e.code
        assert code == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "r1").exists() or not (tmp_path / "r1" / "config.json").exists()


def test_bad_prompt_files_are_named_with_what_is_wrong(tmp_path):
    import pytest

    from mosar.eval.protocols import load_prompt_file

    number = tmp_path / "n.yaml"
    number.write_text("MustardInRightBin:\n  - {text: 42}\n")
    binary = tmp_path / "b.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x81binary")
    for path, message in (
        (number, r"'text' must be a string, got int 42"),
        (binary, "is not UTF-8 text"),
        (tmp_path, "is a directory"),
    ):
        with pytest.raises(ValueError, match=message) as err:
            load_prompt_file(path)
        assert str(path) in str(err.value)


def test_ctrl_c_and_sigterm_end_in_one_line_with_the_signals_exit_code(monkeypatch, capsys):
    """Ctrl-C in eval (48 lines before) and SIGTERM in mosar demo (TrainingInterrupted uncaught): one line each."""
    import signal

    from mosar import cli
    from mosar.method.checkpointing import TrainingInterrupted

    def ctrl_c() -> int:
        raise KeyboardInterrupt

    def sigterm() -> int:
        raise TrainingInterrupted(signal.SIGTERM)

    monkeypatch.setitem(cli.COMMANDS, "constants", ctrl_c)
    assert cli.main(["constants"]) == 130
    err = capsys.readouterr().err
    assert "interrupted; what was written is kept" in err and "Traceback" not in err
    monkeypatch.setitem(cli.COMMANDS, "constants", sigterm)
    assert cli.main(["constants"]) == 143
    assert "interrupted by SIGTERM" in capsys.readouterr().err


def test_importing_mosar_sets_a_passive_openmp_wait_policy_unless_one_is_chosen():
    """Beside another torch job OpenMP's spinning cost 4.25x, a passive policy 1.85x (results/contention)."""
    code = "import os, mosar; print(os.environ.get('OMP_WAIT_POLICY'))"
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "MOSAR_OMP_DEFAULT")}
    run = lambda **extra: subprocess.run(  # noqa: E731
        [sys.executable, "-c", code], env={**env, **extra}, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert run() == "PASSIVE"
    assert run(OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"  # the user's choice stands
    assert run(MOSAR_OMP_DEFAULT="1") == "None"  # OpenMP's own default, on request


def fields_without_help(cls: type) -> list[str]:
    """The dataclass fields of ``cls`` with no docstring after them (tyro's --help line)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return [
        node.target.id
        for node, after in zip(body, body[1:] + [None])
        if isinstance(node, ast.AnnAssign)
        and not (isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and after.value.value.strip())
    ]


def test_every_train_option_has_a_help_line_and_the_string_choices_are_literals(capsys):
    """tyro reads a field's docstring (the string after it) as its --help line; a comment inside a wrapped default
    is lost (ruff's wrapping did that once), so every TrainConfig field carries a docstring; a group's help is its
    class docstring, and --help lists the fields by group under their own flat flags."""
    missing = [f for f in fields_without_help(TrainConfig) if f not in GROUPS]
    for group in GROUPS.values():
        missing += fields_without_help(group)
        assert group.__doc__.strip()
    assert not missing, f"TrainConfig fields without a help line: {missing}"
    literals = {name for cls in (TrainConfig, *GROUPS.values()) for name in literal_choices(cls)}
    assert {"method", "teacher", "logp_steps", "env_backend"} <= literals
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "{mosar,ppo,grpo,opsd-s,opsd-m}" in out and "m: chunks of each episode" in out
    for group in GROUPS:
        assert f"{group} options" in out
    assert "--rl.clip-eps" not in out and "--clip-eps FLOAT" in out
    with pytest.raises(ValueError, match="unknown logp_steps 'some'; choices: all, executed"):
        TrainConfig().override(logp_steps="some")


def test_every_pretrain_option_has_a_help_line():
    missing = [f for f in fields_without_help(PretrainConfig) if f not in PRETRAIN_GROUPS]
    for group in PRETRAIN_GROUPS.values():
        missing += fields_without_help(group)
        assert group.__doc__.strip()
    assert not missing, f"PretrainConfig fields without a help line: {missing}"


def test_train_configurations_are_named_first_and_fields_override_them():
    """`mosar train [NAME] [--FIELD VALUE]`: the name picks the defaults (cpu when none), a run label adds its method
    and overrides, later fields override those; the old --preset option is refused with the new spelling."""
    assert parse_train_args([]).config == train_preset("cpu")
    smoke_ppo = parse_train_args(["smoke:ppo", "--iterations", "3"]).config
    assert smoke_ppo == replace(train_preset("smoke:ppo"), iterations=3) and smoke_ppo.method == "ppo"
    assert parse_train_args(["--method", "grpo"]).config == replace(train_preset("cpu"), method="grpo")
    anchored = parse_train_args(["cpu:mosar-anchor", "--rl-anchor", "0.5"]).config
    assert (anchored.rl.rl_anchor, anchored.rl.anchor_prompt) == (0.5, "teacher")  # the label's other override stays
    with pytest.raises(ValueError, match="name the configuration first, as in 'mosar train smoke"):
        parse_train_args(["--preset", "smoke"])


def test_eval_offers_exactly_the_protocols_that_exist():
    assert get_args(Protocol) == PROTOCOLS
    assert [f for cls in (EvalEpisodes, EvalActing) for f in fields_without_help(cls)] == []
    assert [f for f in fields_without_help(EvalCommand) if f not in ("episodes", "acting")] == []
    fields = {f.name for cls in (EvalCommand, EvalEpisodes, EvalActing) for f in dataclass_fields(cls)}
    fields -= {"episodes", "acting"}
    assert set(inspect.signature(evaluate).parameters) >= fields - {"checkpoint", "server", "protocols", "out"}
