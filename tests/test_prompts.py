"""The packaged prompt sets match the paper's tables and the suite's tasks."""

import pytest

from mosar.data import PERTURBATION_TYPES, paper_results, task_prompts
from mosar.envs.scenes import TASKS, TRAINING_TASKS


@pytest.mark.parametrize("task", TRAINING_TASKS)
def test_prompt_pools_have_the_paper_shape(task):
    tp = task_prompts(task)
    assert len(tp.train) == 10 and len(tp.unseen) == 25
    for t in PERTURBATION_TYPES:
        assert sum(p.type == t for p in tp.train) == 2
        assert sum(p.type == t for p in tp.unseen) == 5
    assert tp.teacher == TASKS[task].instructions["specific"]  # the teacher is the specific instruction
    assert tp.instructions == TASKS[task].instructions  # Table A4 as in the suite
    assert not {p.text for p in tp.train} & {p.text for p in tp.unseen}


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="NoSuchTask"):
        task_prompts("NoSuchTask")


def test_paper_results_are_packaged():
    assert "table1_trained_unseen" in paper_results()


def test_pretraining_instructions_exclude_the_paper_prompts():
    from mosar.data import all_paper_prompts, normalise
    from mosar.envs.pretrain_instructions import pretrain_instructions

    paper = all_paper_prompts()
    assert len(paper) == 4 * 35
    for task in TASKS:
        pool = pretrain_instructions(task)
        assert TASKS[task].instructions["specific"] in pool
        leaked = [p for p in pool if normalise(p) in paper]
        assert not leaked, leaked


def test_table_a4_pool_holds_the_three_built_in_instructions_only():
    from mosar.envs.pretrain_instructions import OWN, pretrain_instructions
    from mosar.pretrain import PretrainConfig

    for task in TASKS:
        table = {TASKS[task].instructions[k] for k in ("vague", "default", "specific")}
        assert set(pretrain_instructions(task, "table-a4")) == table
        assert set(pretrain_instructions(task)) == table | set(OWN[task])
    with pytest.raises(ValueError, match="unknown instruction pool 'own'"):
        pretrain_instructions("SauceBottlesCrate", "own")
    with pytest.raises(ValueError, match="unknown instruction_pool 'own'"):
        PretrainConfig().override(instruction_pool="own")
