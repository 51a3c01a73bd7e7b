"""mosar.diagnostics.prompt_geometry (benchmarks/prompt_geometry.py drives it): nearest-instruction margins
against the scene's mirror task, per-prompt rates."""

import numpy as np
import pytest

from mosar.envs.pretrain_instructions import pretrain_instructions
from mosar.diagnostics import prompt_geometry as geo
from mosar.envs.scenes import TASKS
from mosar.policy.builtin.text import TextEncoder


@pytest.fixture(scope="module")
def encoder():
    return TextEncoder(lora_rank=4, lora_alpha=4.0, max_tokens=40)


def test_rivals_are_the_other_tasks_of_the_scene():
    assert geo.rivals("SauceBottlesCrate") == ["SaladDressingCrate"]
    assert geo.rivals("MustardInRightBin") == ["MustardInLeftBin"]
    for task in ("LargerObjectRaisinBoxInBin", "BowlStackingLeftOnRight"):
        assert geo.rivals(task) and task not in geo.rivals(task)
        assert all(TASKS[r].scene == TASKS[task].scene for r in geo.rivals(task))


def test_margins_against_a_direct_cosine(encoder):
    task = "MustardInRightBin"
    own_specific = TASKS[task].instructions["specific"]
    probe = "carry the yellow bottle over to the right bin"
    got = geo.prompt_margins(encoder, task, "unseen", [own_specific, probe])
    # an instruction of the task's own pool is its own nearest neighbour (cosine 1); the mirror's differs
    assert got[0].own == pytest.approx(1.0, abs=1e-5) and got[0].rival < 1.0 - 1e-4 and got[0].margin > 0

    # independent computation for the probe: mean-pooled features by hand, every cosine, the maxima
    def vec(text):
        feats, mask = encoder._encode([text])
        v = feats[0][mask[0]].mean(0).detach().numpy()
        return v / np.linalg.norm(v)

    p = vec(probe)
    own = max(float(p @ vec(i)) for i in pretrain_instructions(task))
    rival = max(float(p @ vec(i)) for i in pretrain_instructions("MustardInLeftBin"))
    assert got[1].own == pytest.approx(own, abs=1e-5) and got[1].rival == pytest.approx(rival, abs=1e-5)
    assert got[1].margin == pytest.approx(own - rival, abs=1e-5)


def test_per_prompt_rates_count_language_failures():
    rows = [
        {"task": "T", "protocol": "unseen", "prompt": "a", "outcome": o, "success": int(o == "success")}
        for o in ("success", "wrong_object", "wrong_goal", "never_grasped")
    ]
    rows.append({"task": "T", "protocol": "unseen", "prompt": "b", "outcome": "dropped", "success": 0})
    rates = geo.per_prompt_rates(rows)
    assert rates[("T", "unseen", "a")] == (0.5, 0.25, 4)
    assert rates[("T", "unseen", "b")] == (0.0, 0.0, 1)
