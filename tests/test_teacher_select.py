"""--teacher-selection auto: the selector picks the best candidate by its lower confidence bound, re-picks
when a student overtakes by more than tau_hi at two consecutive iterations (not one), and resumes exactly."""

import json
import math

import numpy as np
import pytest

from mosar.method.teacher_select import TeacherSelector, wilson_interval

CANDS = [f"prompt {i}" for i in range(10)]
TABLE = dict(zip(CANDS, [0.2, 0.35, 0.5, 0.3, 0.9, 0.45, 0.4, 0.25, 0.5, 0.3]))  # a stub policy: success per prompt


def test_wilson_interval_against_the_closed_form():
    lo, hi = wilson_interval(8, 10, 1.96)
    # independent: the roots of (p - 0.8)^2 = z^2 p (1 - p) / n
    z, n, ph = 1.96, 10, 0.8
    a, b, c = 1 + z * z / n, -(2 * ph + z * z / n), ph * ph
    roots = sorted(((-b - math.sqrt(b * b - 4 * a * c)) / (2 * a), (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)))
    assert (lo, hi) == pytest.approx(tuple(roots), abs=1e-12)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _explore(sel, rng, iterations, envs=32, table=TABLE):
    chosen = None
    for it in range(iterations):
        prompts = sel.exploration_prompts("T", it, envs)
        out = {}
        for p in prompts:
            h, n = out.get(p, (0, 0))
            out[p] = (h + float(rng.random() < table[p]), n + 1)
        chosen = sel.observe("T", it, out) or chosen
    return chosen


def test_auto_picks_the_best_candidate_after_exploration():
    """3 iterations x 32 envs (9-10 episodes per candidate): the 0.9 prompt in at least 19 of 20 runs."""
    hits = 0
    for seed in range(20):
        sel = TeacherSelector({"T": CANDS}, explore_iterations=3, tau_hi=0.3, alpha_ema=0.5)
        rng = np.random.default_rng(seed)
        assert _explore(sel, rng, 2) is None and sel.teacher("T") is None  # still exploring
        hits += _explore_from(sel, rng, 2, 3) == "prompt 4"
    assert hits >= 19


def _explore_from(sel, rng, start, stop, envs=32):
    chosen = None
    for it in range(start, stop):
        out = {}
        for p in sel.exploration_prompts("T", it, envs):
            h, n = out.get(p, (0, 0))
            out[p] = (h + float(rng.random() < TABLE[p]), n + 1)
        chosen = sel.observe("T", it, out) or chosen
    return chosen


def test_the_lower_bound_not_the_point_estimate_decides():
    sel = TeacherSelector({"T": ["few", "many", "bad"]}, explore_iterations=1, tau_hi=0.3, alpha_ema=0.5)
    # 'few' 3 / 3 (estimate 1.0, LCB 0.44) against 'many' 45 / 50 (0.9, LCB 0.79)
    assert sel.observe("T", 0, {"few": (3, 3), "many": (45, 50), "bad": (1, 10)}) == "many"
    assert sel.history[-1]["why"] == "lcb" and sel.history[-1]["lcb"] == pytest.approx(wilson_interval(45, 50)[0])


def test_a_student_that_overtakes_becomes_teacher_after_two_iterations_not_one():
    sel = TeacherSelector({"T": ["a", "b", "c"]}, explore_iterations=1, tau_hi=0.3, alpha_ema=0.5)
    assert sel.observe("T", 0, {"a": (9, 10), "b": (5, 10), "c": (2, 10)}) == "a"
    # the policy changes: 'b' now succeeds always, 'a' never
    assert sel.observe("T", 1, {"a": (0, 16), "b": (6, 6)}) is None  # b 0.75 vs a 0.45: lead 0.3, not > 0.3
    assert sel.observe("T", 2, {"a": (0, 16), "b": (6, 6)}) is None  # lead 0.65: first iteration in a row
    assert sel.teacher("T") == "a"
    assert sel.observe("T", 3, {"a": (0, 16), "b": (6, 6)}) == "b"  # second in a row
    assert sel.history[-1]["why"] == "overtook" and sel.students("T") == ["a", "c"]


def test_state_round_trip_chooses_what_the_uninterrupted_selector_chooses():
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    a = TeacherSelector({"T": CANDS}, explore_iterations=3, tau_hi=0.3, alpha_ema=0.5)
    _explore(a, rng_a, 3)
    b = TeacherSelector({"T": CANDS}, explore_iterations=3, tau_hi=0.3, alpha_ema=0.5)
    _explore(b, rng_b, 2)
    c = TeacherSelector({"T": CANDS}, explore_iterations=3, tau_hi=0.3, alpha_ema=0.5)
    c.load_state_dict(b.state_dict())
    _explore_from(c, rng_b, 2, 3)
    assert c.teacher("T") == a.teacher("T") and json.dumps(c.state_dict()) == json.dumps(a.state_dict())


def test_bad_candidates_are_refused():
    with pytest.raises(ValueError, match="at least two distinct candidate prompts"):
        TeacherSelector({"T": ["same", "same"]}, 1, 0.3, 0.5)


def test_auto_teacher_in_the_trainer_explores_chooses_logs_plots_and_resumes_exactly(make, tmp_path):
    """Exploration iterations roll out candidates only (all students, no distillation); then a teacher is
    chosen and logged; the checkpoint carries the choice (resume = uninterrupted); the report plots it."""
    import json

    from mosar.eval.report import _plot_training

    tr = make(teacher_selection="auto", teacher_explore_iterations=1, iterations=3)
    plans, teachers = tr.plan()
    assert teachers == {} and all(p.is_student and p.condition == "explore" for p in plans)
    full = tr.run()
    assert "teacher" in full[0] and all(full[0]["teacher"][t]["prompt"] for t in tr.cfg.tasks)
    assert {c["task"] for c in full[0]["teacher_changes"]} == set(tr.cfg.tasks)
    assert all(full[0][f"{t}/w"] == 0.0 for t in tr.cfg.tasks)  # nothing distilled while exploring
    chosen = {t: full[0]["teacher"][t]["prompt"] for t in tr.cfg.tasks}
    plans, teachers = tr.plan()
    assert {tr.cfg.tasks[k]: p for k, p in teachers.items()} == chosen
    assert all(p.prompt != chosen[tr.cfg.tasks[p.task]] for p in plans if p.is_student)
    cut = make(teacher_selection="auto", teacher_explore_iterations=1, iterations=2)
    cut.run()
    from dataclasses import replace

    from mosar.method.trainer import Trainer

    again = Trainer(replace(cut.cfg, iterations=3, resume=True), progress=False)
    try:
        rest = again.run()
    finally:
        again.close()
    assert rest[-1]["teacher"] == full[-1]["teacher"] and rest[-1]["success"] == full[-1]["success"]
    assert json.dumps(again.selector.state_dict()) == json.dumps(tr.selector.state_dict())  # NaN-safe equality
    assert "teacher_selection.png" in _plot_training(tr.out / "metrics.jsonl", tmp_path)
    with pytest.raises(ValueError, match="teacher_selection 'auto' chooses MOSAR's teacher prompt"):
        make(method="ppo", teacher_selection="auto")
