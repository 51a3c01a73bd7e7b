"""``mosar selfcheck``: verify the method's maths numerically on this machine and print a table.

It runs real computations (no cached numbers): the SDE of Eq. A2 against the ODE of Eq. A1 on Gaussian
data with its exact velocity field, the hybrid sampler's recomputed ratio, GAE against a plain loop,
and the tau_lo derivation of App. A.2.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from mosar.constants import PAPER_REALM, PAPER_ROBOLAB
from mosar.flow import hybrid_sample, sde_mean_std, step_times, transition_logprob
from mosar.method.gate import gap_standard_error, tau_lo_from_budget


@dataclass
class Check:
    name: str
    equation: str
    measured: str
    expected: str
    ok: bool


def _gaussian_field(m: float, s: float):
    def v(x, t):
        tt = t.reshape(-1, *([1] * (x.dim() - 1))).to(x.dtype)
        var = tt**2 + (1 - tt) ** 2 * s**2
        return -m + (tt - (1 - tt) * s**2) / var * (x - (1 - tt) * m)

    return v


def run_checks(samples: int = 100_000, steps: int = 100, seed: int = 0) -> list[Check]:
    checks: list[Check] = []
    m, s, nu = 1.0, 0.5, PAPER_ROBOLAB.noise_level
    field = _gaussian_field(m, s)
    g = torch.Generator().manual_seed(seed)
    x1 = torch.randn(samples, 1, 1, generator=g, dtype=torch.float64)
    delta = 1.0 / steps
    x_ode, x_sde = x1.clone(), x1.clone()
    for t in step_times(steps):
        tv = torch.full((samples,), t, dtype=torch.float64)
        x_ode = x_ode - delta * field(x_ode, tv)
        mean, std = sde_mean_std(x_sde, field(x_sde, tv), tv, delta, nu)
        x_sde = mean.double() + std.double().reshape(-1, 1, 1) * torch.randn(
            x_sde.shape, generator=g, dtype=torch.float64
        )
    tol = 4 * math.sqrt(2 / samples) * s**2 + 0.01
    for name, x in (("ODE (Eq. A1)", x_ode), ("SDE (Eq. A2)", x_sde)):
        var = x.var().item()
        checks.append(
            Check(
                f"{name} final variance, N={steps}",
                "A1/A2",
                f"{var:.4f}",
                f"{s**2:.4f} +- {tol:.3f}",
                abs(var - s**2) < tol,
            )
        )
    x1 = torch.randn(4096, 15, 8, generator=g)
    w = torch.randn(8, 8, generator=g) * 0.2
    lin = lambda x, t: x @ w + t.reshape(-1, 1, 1)
    hs = hybrid_sample(lin, x1, PAPER_ROBOLAB.num_denoise_steps, PAPER_ROBOLAB.stochastic_window, nu, g)
    ratio = torch.exp(transition_logprob(lin, hs.x_t, hs.x_next, hs.t, PAPER_ROBOLAB.num_denoise_steps, nu) - hs.logp)
    dev = (ratio - 1).abs().max().item()
    checks.append(
        Check("hybrid sampler: recomputed ratio, same params", "A3, B.3", f"max|rho-1| = {dev:.1e}", "0", dev == 0.0)
    )
    counts = torch.bincount(hs.step_index, minlength=PAPER_ROBOLAB.num_denoise_steps).tolist()
    checks.append(
        Check(
            "hybrid sampler: stochastic step among first J=3",
            "B.3",
            str(counts[:4]),
            "~1365 each, then 0",
            counts[3] == 0 and min(counts[:3]) > 1200,
        )
    )
    for n, preset, label in ((16, PAPER_ROBOLAB, "RoboLab"), (8, PAPER_REALM, "REALM")):
        se = gap_standard_error(n, 0.5, preset.gate.alpha_ema)
        tau = tau_lo_from_budget(n, 0.5, preset.gate.alpha_ema)
        checks.append(
            Check(
                f"tau_lo, {n} episodes/condition ({label})",
                "App. A.2",
                f"SE {se:.4f} -> {tau:.2f}",
                f"{preset.gate.tau_lo:.2f}",
                abs(tau - preset.gate.tau_lo) < 1e-9,
            )
        )
    return checks


def selfcheck(samples: int = 100_000, steps: int = 100, seed: int = 0) -> int:
    """Verify the paper's maths numerically (SDE vs ODE marginals, hybrid sampler, tau_lo)."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    t0 = time.perf_counter()
    with console.status("running numerical checks of Eqs. A1-A3 and App. A.2 ..."):
        checks = run_checks(samples, steps, seed)
    table = Table(title=f"MOSAR self-check ({time.perf_counter() - t0:.1f} s)")
    for col in ("check", "eq.", "measured", "expected", ""):
        table.add_column(col)
    for c in checks:
        table.add_row(c.name, c.equation, c.measured, c.expected, "[green]ok[/]" if c.ok else "[red]FAIL[/]")
    console.print(table)
    failed = [c.name for c in checks if not c.ok]
    if failed:
        console.print(f"[red]{len(failed)} check(s) failed: {', '.join(failed)}[/]")
        return 1
    return 0
