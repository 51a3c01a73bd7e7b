"""The ``mosar`` command line (tyro). ``mosar --help`` lists the subcommands that exist."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from typing import Literal

import tyro


def constants(preset: Literal["paper-robolab", "paper-realm"] = "paper-robolab", json_out: bool = False) -> int:
    """Print the paper's constants (Table A1, or the REALM deltas of App. A.6)."""
    from mosar.constants import get_preset

    c = get_preset(preset)
    data = asdict(c) | {"rollout_batch": c.rollout_batch, "optimizer_steps_per_iteration": c.optimizer_steps_per_iteration}
    if json_out:
        print(json.dumps(data, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{preset} constants")
    table.add_column("field")
    table.add_column("value")
    for key, value in data.items():
        table.add_row(key, str(value))
    Console().print(table)
    return 0


def tau_lo(episodes: int = 16, success_rate: float = 0.5, alpha_ema: float = 0.5) -> int:
    """Derive the gate threshold tau_lo from the rollout budget (App. A.2)."""
    from mosar.method.gate import gap_standard_error, tau_lo_from_budget

    se = gap_standard_error(episodes, success_rate, alpha_ema)
    raw = gap_standard_error(episodes, success_rate, None)
    tau = tau_lo_from_budget(episodes, success_rate, alpha_ema)
    print(f"episodes per condition: {episodes}, p = {success_rate}, alpha_ema = {alpha_ema}")
    print(f"SE of one gap measurement: {raw:.4f}; SE of the smoothed gap: {se:.4f}")
    print(f"tau_lo = {tau:.2f} (0.05 grid), tau_hi = 3 tau_lo = {3 * tau:.2f}")
    return 0


def _selfcheck(samples: int = 100_000, steps: int = 100, seed: int = 0) -> int:
    """Verify the paper's maths numerically: SDE vs ODE marginals, hybrid sampler, tau_lo."""
    from mosar.selfcheck import selfcheck

    return selfcheck(samples, steps, seed)


COMMANDS = {"selfcheck": _selfcheck, "constants": constants, "tau-lo": tau_lo}


def main(argv: list[str] | None = None) -> int:
    try:
        code = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv, prog="mosar", description="MOSAR: prompt-robust post-training of flow-matching VLAs.")
    except ValueError as err:  # bad input: one clear line, no traceback
        print(f"mosar: error: {err}", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
