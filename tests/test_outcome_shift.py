"""mosar.diagnostics.outcome_shift (benchmarks/outcome_shift.py drives it): outcome shares paired per prompt
and the base -> method transitions."""

from mosar.diagnostics import outcome_shift as shift


def _row(prompt, layout, outcome, protocol="unseen"):
    return {
        "task": "T",
        "protocol": protocol,
        "prompt": prompt,
        "seed": "7",
        "layout": str(layout),
        "success": int(outcome == "success"),
        "outcome": outcome,
    }


def test_outcome_rates_and_transitions_pair_the_same_episodes():
    base = [
        _row("a", 0, "success"),
        _row("a", 1, "wrong_object"),
        _row("b", 0, "never_grasped"),
        _row("b", 0, "success", "ood"),
    ]
    run0 = [_row("a", 0, "never_grasped"), _row("a", 1, "success"), _row("b", 0, "never_grasped")]
    run1 = [_row("a", 0, "success"), _row("a", 1, "success"), _row("b", 0, "wrong_object")]
    assert shift.outcome_rates(base, "unseen", "wrong_object") == {("T", "a"): 0.5, ("T", "b"): 0.0}
    assert shift.pooled([run0, run1], "unseen", "success") == {("T", "a"): 0.75, ("T", "b"): 0.0}
    moves = shift.transitions(base, [run0, run1], "unseen")
    assert moves == {
        ("success", "never_grasped"): 1,
        ("success", "success"): 1,
        ("wrong_object", "success"): 2,
        ("never_grasped", "never_grasped"): 1,
        ("never_grasped", "wrong_object"): 1,
    }
