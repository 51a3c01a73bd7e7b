"""Tests of the task gate (Eqs. 6-8, App. A.2) and the tau_lo derivation."""

import math

import numpy as np
import pytest

from mosar.method.gate import (
    GateConfig,
    TaskGate,
    ema,
    gap_standard_error,
    gap_weight,
    rise_fall,
    tau_lo_from_budget,
    teacher_brake,
)

C = GateConfig()


def test_gap_weight_cases():
    assert gap_weight(0.05, 0.1, 0.3, 1, 10) == 0.0  # below tau_lo -> 0
    assert gap_weight(-0.5, 0.1, 0.3, 1, 10) == 0.0
    assert gap_weight(0.10, 0.1, 0.3, 1, 10) == pytest.approx(1.0)  # g_min at tau_lo
    assert gap_weight(0.20, 0.1, 0.3, 1, 10) == pytest.approx(5.5)  # midpoint -> g_mid
    assert gap_weight(0.30, 0.1, 0.3, 1, 10) == pytest.approx(10.0)
    assert gap_weight(0.90, 0.1, 0.3, 1, 10) == pytest.approx(10.0)  # saturates at g_max


def test_brake_cases():
    assert teacher_brake(0.0, 0.0, 0.75) == 1.0  # b = 1 while r_max = 0
    assert teacher_brake(0.8, 0.8, 0.75) == 1.0  # at the best
    assert teacher_brake(0.6, 0.8, 0.75) == 0.0  # r_T <= zeta r_max -> brake fully on
    assert teacher_brake(0.5, 0.8, 0.75) == 0.0
    assert teacher_brake(0.7, 0.8, 0.75) == pytest.approx((0.875 - 0.75) / 0.25)


def test_rise_gradual_fall_immediate():
    assert rise_fall(2.0, 10.0, 0.5) == pytest.approx(6.0)  # moves half the way up
    assert rise_fall(6.0, 1.0, 0.5) == pytest.approx(1.0)  # drops at once
    assert rise_fall(6.0, 0.0, 0.5) == 0.0


def test_ema_initialised_by_first_measurement():
    assert ema(None, 0.4, 0.5) == 0.4
    assert ema(0.4, 0.8, 0.5) == pytest.approx(0.6)


def test_gate_sequence_against_hand_computation():
    gate = TaskGate(C)
    assert gate.weight("t") == pytest.approx(1.0)  # lambda starts at g_mid -> w = 1
    # iteration 1: r_T = 0.6, r_S = 0.2 (first measurement initialises the EMA)
    w = gate.update("t", 0.6, 0.2)
    # delta = 0.4 >= tau_hi -> g = 10; b = 1; lambda = min(10, 0.5*5.5 + 0.5*10) = 7.75
    assert gate.states["t"].lam == pytest.approx(7.75)
    assert w == pytest.approx(7.75 / 5.5)
    # iteration 2: teacher collapses to 0.2 -> r_T = 0.4 (r_max 0.6), r_S = 0.2; delta 0.2
    w = gate.update("t", 0.2, 0.2)
    b = min(max((0.4 / 0.6 - 0.75) / 0.25, 0), 1)  # = 0 (0.667 < 0.75)
    assert b == 0.0 and gate.states["t"].brake == 0.0
    assert w == 0.0  # the brake switches distillation off immediately
    # iteration 3: teacher recovers to 0.8 -> r_T = 0.6, r_S = 0.2 -> delta 0.4, b = 1, rise
    w = gate.update("t", 0.8, 0.2)
    assert gate.states["t"].lam == pytest.approx(5.0)  # 0.5 * 0 + 0.5 * 10
    # gap below tau_lo -> 0
    g2 = TaskGate(C)
    assert g2.update("u", 0.5, 0.45) == 0.0


def test_gate_normalisation_and_saturation():
    gate = TaskGate(C)
    for _ in range(30):
        w = gate.update("t", 1.0, 0.0)
    assert w == pytest.approx(10.0 / 5.5, rel=1e-6)  # saturated at g_max / g_mid
    gate_mid = TaskGate(C)
    for _ in range(30):
        w = gate_mid.update("m", 0.7, 0.5)  # delta = 0.2 = midpoint -> lambda -> g_mid
    assert w == pytest.approx(1.0, rel=1e-6)


def test_gate_rejects_bad_rates_and_config():
    with pytest.raises(ValueError, match="teacher_rate"):
        TaskGate(C).update("t", 1.5, 0.0)
    with pytest.raises(ValueError, match="tau_lo"):
        GateConfig(tau_lo=0.3, tau_hi=0.1)
    with pytest.raises(ValueError, match="zeta"):
        GateConfig(zeta=1.0)


def test_gate_state_round_trip():
    g = TaskGate(C)
    g.update("a", 0.5, 0.1)
    h = TaskGate(C)
    h.load_state_dict(g.state_dict())
    assert h.update("a", 0.6, 0.2) == g.update("a", 0.6, 0.2)


def test_tau_lo_reproduces_paper_values():
    assert gap_standard_error(16) == pytest.approx(math.sqrt(2 * 0.25 / 16 / 3))
    assert tau_lo_from_budget(16) == pytest.approx(0.10)  # RoboLab
    assert tau_lo_from_budget(8) == pytest.approx(0.15)  # REALM
    assert gap_standard_error(16, alpha_ema=None) == pytest.approx(0.1768, abs=1e-4)


def test_tau_lo_standard_error_by_simulation():
    # Independent check of the smoothed-gap SE: simulate the EMA of binomial gaps at p = 0.5.
    rng = np.random.default_rng(0)
    n, iters, runs = 16, 60, 20000
    r_t = rng.binomial(n, 0.5, size=(runs, iters)) / n
    r_s = rng.binomial(n, 0.5, size=(runs, iters)) / n
    sm = r_t[:, 0] - r_s[:, 0]
    for i in range(1, iters):
        sm = 0.5 * sm + 0.5 * (r_t[:, i] - r_s[:, i])
    assert sm.std() == pytest.approx(gap_standard_error(16), rel=0.03)
