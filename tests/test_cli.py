"""The console script exists, lists its subcommands and refuses bad input with a clear message."""

import json
import subprocess
import sys

from mosar.cli import main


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
    out = subprocess.run([sys.executable, "-m", "mosar.cli", "constants", "--preset", "nope"], capture_output=True, text=True)
    assert out.returncode != 0
    assert "nope" in out.stderr


def test_selfcheck_passes():
    assert main(["selfcheck", "--samples", "40000", "--steps", "100"]) == 0
