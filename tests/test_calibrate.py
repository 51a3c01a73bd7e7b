"""`mosar calibrate`: its episode requests, its summary and the premise verdict."""

import json
import math
from pathlib import Path

import pytest
from mosar.envs.scenes import TASKS, TRAINING_TASKS
from mosar.eval.calibrate import calibration_requests, premise, summarise
from mosar.eval.summary import language_share_of_failures as language_share
from mosar.eval.summary import read_episodes

ROOT = Path(__file__).resolve().parents[1]


def test_calibration_requests_cover_every_cell():
    reqs = calibration_requests(trials=8)
    by = {}
    for r in reqs:
        by[(r.task, r.protocol)] = by.get((r.task, r.protocol), 0) + 1
    for t in TRAINING_TASKS:
        assert (by[(t, "teacher")], by[(t, "trained")], by[(t, "unseen")]) == (8, 40, 100)
    others = [t for t in TASKS if t not in TRAINING_TASKS]
    assert all(by[(t, "default")] == 8 for t in others) and len(reqs) == 4 * 148 + 8 * len(others)


def _rows(task, protocol, outcomes, prompt="p"):
    return [
        {"task": task, "protocol": protocol, "prompt": f"{prompt}{i % 2}", "success": int(o == "success"), "outcome": o}
        for i, o in enumerate(outcomes)
    ]


def test_premise_numbers_against_a_hand_computation():
    rows = []
    teacher = {
        "SauceBottlesCrate": 9,
        "MustardInRightBin": 9,
        "LargerObjectRaisinBoxInBin": 6,
        "BowlStackingLeftOnRight": 10,
    }
    trained = {
        "SauceBottlesCrate": 4,
        "MustardInRightBin": 5,
        "LargerObjectRaisinBoxInBin": 6,
        "BowlStackingLeftOnRight": 5,
    }
    for t in TRAINING_TASKS:
        rows += _rows(t, "teacher", ["success"] * teacher[t] + ["dropped"] * (10 - teacher[t]))
        rows += _rows(t, "trained", ["success"] * trained[t] + ["never_grasped"] * (10 - trained[t]))
    # unseen failures: 3 wrong object, 1 wrong goal, 2 never grasped on Sauce; 2 dropped on the others
    rows += _rows(
        "SauceBottlesCrate", "unseen", ["success"] * 4 + ["wrong_object"] * 3 + ["wrong_goal"] + ["never_grasped"] * 2
    )
    for t in TRAINING_TASKS[1:]:
        rows += _rows(t, "unseen", ["success"] * 8 + ["dropped"] * 2)
    for t in TASKS:
        if t not in TRAINING_TASKS:
            rows += _rows(t, "default", ["success", "dropped"])
    pr = summarise(rows)["premise"]
    assert pr["teacher_min"] == pytest.approx(0.6)
    gaps = [0.9 - 0.4, 0.9 - 0.5, 0.6 - 0.6, 1.0 - 0.5]
    assert pr["gap_mean"] == pytest.approx(sum(gaps) / 4) and pr["gap_min"] == pytest.approx(0.0)
    assert pr["unseen_language_share"] == pytest.approx(4 / 12)  # 4 language of 6 + 3 x 2 failures
    assert pr["other_min"] == pytest.approx(0.5)
    assert pr["checks"] == {
        "teacher>=0.85 on every task": False,
        "gap>=0.20 on average": True,
        "gap>=0.10 on every task": False,
        "mirror/OOD>=0.20": True,
    }
    assert pr["holds"] is False
    # the raisin task lifted to a 9 / 10 teacher and a 5 / 10 mean: every target holds
    rows = [
        r for r in rows if not (r["task"] == "LargerObjectRaisinBoxInBin" and r["protocol"] in ("teacher", "trained"))
    ]
    rows += _rows("LargerObjectRaisinBoxInBin", "teacher", ["success"] * 9 + ["dropped"])
    rows += _rows("LargerObjectRaisinBoxInBin", "trained", ["success"] * 5 + ["dropped"] * 5)
    pr = summarise(rows)["premise"]
    assert pr["holds"] is True and pr["teacher_min"] == pytest.approx(0.9) and pr["gap_min"] == pytest.approx(0.4)
    rows = [r for r in rows if r["task"] != "SmallerObjectButterInBin"] + _rows(
        "SmallerObjectButterInBin", "default", ["success"] + ["dropped"] * 9
    )
    assert summarise(rows)["premise"]["checks"]["mirror/OOD>=0.20"] is False  # 10 % < 20 %
    assert math.isnan(language_share(_rows("SauceBottlesCrate", "unseen", ["success"] * 3)))  # no failures: nan


def test_summary_of_the_committed_calibration_reproduces_it():
    """The committed v4 calibration's numbers come back from its episodes; its premise verdict is a miss."""
    d = ROOT / "results" / "base_calibration"
    saved = json.loads((d / "calibration.json").read_text())
    again = summarise(read_episodes(d / "calibration_episodes.csv"))
    for t, s in saved["tasks"].items():
        for k in ("teacher", "train_mean", "unseen_mean", "unseen_cv"):
            assert again["tasks"][t][k] == pytest.approx(s[k])
    assert again["premise"]["holds"] is False and again["premise"]["teacher_min"] == pytest.approx(0.375)
    assert math.isnan(premise(again, [])["unseen_language_share"])  # no unseen episodes: nan
