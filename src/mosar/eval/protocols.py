"""The paper's evaluation protocols (App. A.6) as lists of episode requests.

Layouts follow App. A.1: an episode's layout is fixed by its layout seed and env index, and the
same request list is used for every policy, so results pair at the prompt level. Within a
protocol, repetition r of prompt j under seed s uses env index ``j * reps + r``: every prompt gets
its own layouts, the same for every method.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from mosar.data import INSTRUCTION_LEVELS, PERTURBATION_TYPES, task_prompts
from mosar.envs.scenes import GOAL_SWAP, OOD_TASKS, TASKS, TRAINING_TASKS
from mosar.eval.rollout import EpisodeRequest

EVAL_SEEDS = (7, 8, 9, 10)
PROTOCOLS = ("trained", "unseen", "ood", "goal-swap", "distractors", "teacher", "prompts")


def _prompt_cells(
    protocol: str,
    task: str,
    prompts: Sequence[tuple[str, str]],
    seeds: Sequence[int],
    reps: int,
    distractors: bool = False,
) -> list[EpisodeRequest]:
    out = []
    for j, (text, ptype) in enumerate(prompts):
        for s in seeds:
            for r in range(reps):
                out.append(EpisodeRequest(task, text, ptype, s, j * reps + r, distractors, protocol))
    return out


def trained(
    tasks: Sequence[str] = TRAINING_TASKS, reps: int = 2, seeds: Sequence[int] = EVAL_SEEDS
) -> list[EpisodeRequest]:
    """The 10 training prompts per task, each ``reps`` (2) times per seed, seeds 7-10."""
    return [
        r
        for t in tasks
        for r in _prompt_cells("trained", t, [(p.text, p.type) for p in task_prompts(t).train], seeds, reps)
    ]


def unseen(
    tasks: Sequence[str] = TRAINING_TASKS, reps: int = 1, seeds: Sequence[int] = EVAL_SEEDS
) -> list[EpisodeRequest]:
    """The 25 held-out prompts per task, once per seed, seeds 7-10."""
    return [
        r
        for t in tasks
        for r in _prompt_cells("unseen", t, [(p.text, p.type) for p in task_prompts(t).unseen], seeds, reps)
    ]


def teacher(
    tasks: Sequence[str] = TRAINING_TASKS, trials: int = 40, seeds: Sequence[int] = EVAL_SEEDS
) -> list[EpisodeRequest]:
    """The teacher prompt (the specific instruction), ``trials`` episodes per task over the seeds."""
    per_seed = -(-trials // len(seeds))
    out = []
    for t in tasks:
        cells = _prompt_cells("teacher", t, [(TASKS[t].instructions["specific"], "teacher")], seeds, per_seed)
        out += cells[:trials]
    return out


def _levels(
    protocol: str,
    tasks: Sequence[str],
    trials: int,
    seed: int,
    levels: Sequence[str],
    distractors: bool = False,
    scorer_of=None,
) -> list[EpisodeRequest]:
    out = []
    for t in tasks:
        for lv in levels:
            for i in range(trials):
                out.append(
                    EpisodeRequest(
                        t,
                        TASKS[t].instructions[lv],
                        lv,
                        seed,
                        i,
                        distractors,
                        protocol,
                        scorer_of(t) if scorer_of else None,
                    )
                )
    return out


def ood(
    tasks: Sequence[str] = OOD_TASKS, trials: int = 12, seed: int = 7, levels: Sequence[str] = INSTRUCTION_LEVELS
) -> list[EpisodeRequest]:
    """Unseen tasks with their vague / default / specific instructions, 12 trials each, layout seed 7."""
    return _levels("ood", tasks, trials, seed, levels)


def goal_swap(tasks: Sequence[str] = TRAINING_TASKS, trials: int = 24, seed: int = 7) -> list[EpisodeRequest]:
    """The mirror task's default instruction, scored on the swapped goal (the mirror task's own
    scorer), 24 trials per task, layout seed 7. The original task's scorer is recorded too, so the
    bowl pair's episodes that satisfy both scorers can be counted."""
    return _levels(
        "goal-swap",
        [GOAL_SWAP[t] for t in tasks],
        trials,
        seed,
        ("default",),
        scorer_of=lambda mirror: {v: k for k, v in GOAL_SWAP.items()}[mirror],
    )


def distractors(tasks: Sequence[str] = TRAINING_TASKS, trials: int = 24, seed: int = 7) -> list[EpisodeRequest]:
    """The training scenes with the three visual distractors, default instruction, 24 trials."""
    return _levels("distractors", tasks, trials, seed, ("default",), distractors=True)


PROMPT_TYPES = set(PERTURBATION_TYPES) | set(INSTRUCTION_LEVELS) | {"teacher", "custom"}


#: bounds on a user prompt file, checked before it is parsed or any episode is planned
MAX_PROMPT_FILE_BYTES = 1 << 20  # 1 MiB: ~10,000 prompts of 100 characters
MAX_PROMPT_CHARS = 1000  # one instruction; the built-in encoder reads far fewer
MAX_PROMPTS_PER_TASK = 1000


def _short(x, limit: int = 80) -> str:
    """``repr(x)`` cut to ``limit`` characters: an error message never echoes a megabyte of input."""
    r = repr(x)
    return r if len(r) <= limit else r[:limit] + f"... ({len(r)} characters)"


def _no_alias_loader():
    """yaml's safe loader without aliases: a 400-byte alias bomb expands to gigabytes; prompt files need none."""
    import yaml

    class NoAliases(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                mark = self.peek_event().start_mark
                raise yaml.YAMLError(f"YAML aliases (*name) are not allowed in a prompt file (line {mark.line + 1})")
            return super().compose_node(parent, index)

    return NoAliases


def load_prompt_file(path: str | Path) -> dict[str, list[tuple[str, str]]]:
    """A user prompt file (YAML or JSON): ``{task: [{text: ..., type: ...}, ...]}``, validated;
    an unknown task, an empty, over-long or non-UTF-8 text or an unknown type raises naming the entry. At most
    ``MAX_PROMPT_FILE_BYTES``, no YAML aliases, ``MAX_PROMPTS_PER_TASK`` entries of ``MAX_PROMPT_CHARS``."""
    import yaml

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"prompt file {str(p)!r} does not exist")
    if p.is_dir():
        raise ValueError(f"prompt file {str(p)!r} is a directory; pass a YAML or JSON file")
    size = p.stat().st_size
    if size > MAX_PROMPT_FILE_BYTES:
        raise ValueError(f"prompt file {str(p)!r} is {size:,} bytes; at most {MAX_PROMPT_FILE_BYTES:,} are read")
    try:
        data = yaml.load(p.read_text(encoding="utf-8"), Loader=_no_alias_loader())
    except UnicodeDecodeError as err:
        raise ValueError(
            f"prompt file {str(p)!r} is not UTF-8 text (byte {err.start}); pass a YAML or JSON file"
        ) from None
    except yaml.YAMLError as err:
        raise ValueError(
            f"prompt file {str(p)!r} is not valid YAML/JSON: {_short(' '.join(str(err).split()), 300)}"
        ) from None
    if not isinstance(data, dict) or not data:
        raise ValueError(f"prompt file {str(p)!r} must map task names to lists of {{text, type}} entries")
    out: dict[str, list[tuple[str, str]]] = {}
    for task, entries in data.items():
        if not isinstance(task, str) or task not in TASKS:
            raise ValueError(f"prompt file {str(p)!r}: unknown task {_short(task)}; known tasks: {', '.join(TASKS)}")
        if not isinstance(entries, list) or not entries:
            raise ValueError(f"prompt file {str(p)!r}: task {task!r} needs a non-empty list of entries")
        if len(entries) > MAX_PROMPTS_PER_TASK:
            raise ValueError(
                f"prompt file {str(p)!r}: task {task!r} has {len(entries)} entries; at most {MAX_PROMPTS_PER_TASK}"
            )
        out[task] = []
        for i, e in enumerate(entries):
            where = f"prompt file {str(p)!r}: {task}[{i}]"
            if isinstance(e, str):
                e = {"text": e, "type": "custom"}
            if not isinstance(e, dict) or "text" not in e:
                raise ValueError(f"{where} must be a mapping with 'text' (and optionally 'type'), got {_short(e)}")
            text, ptype = e.get("text"), e.get("type", "custom")
            if not isinstance(text, str):
                raise ValueError(f"{where}: 'text' must be a string, got {type(text).__name__} {_short(text)}")
            if not text.strip():
                raise ValueError(f"{where} has an empty text")
            if len(text) > MAX_PROMPT_CHARS:
                raise ValueError(f"{where}: 'text' is {len(text):,} characters; at most {MAX_PROMPT_CHARS}")
            try:
                text.encode("utf-8")
            except UnicodeEncodeError as err:
                raise ValueError(
                    f"{where}: 'text' holds {_short(text[err.start : err.end])}, which is not valid Unicode "
                    f"text (a lone surrogate)"
                ) from None
            if not isinstance(ptype, str) or ptype not in PROMPT_TYPES:
                raise ValueError(f"{where} has unknown type {_short(ptype)}; types: {', '.join(sorted(PROMPT_TYPES))}")
            out[task].append((text.strip(), ptype))
    return out


def from_prompt_file(path: str | Path, reps: int = 1, seeds: Sequence[int] = EVAL_SEEDS) -> list[EpisodeRequest]:
    data = load_prompt_file(path)
    return [r for task, prompts in data.items() for r in _prompt_cells("prompts", task, prompts, seeds, reps)]


def build(protocol: str, **kw) -> list[EpisodeRequest]:
    """The requests of a named protocol; ``trials`` / ``reps`` overridable."""
    builders = {
        "trained": trained,
        "unseen": unseen,
        "ood": ood,
        "goal-swap": goal_swap,
        "distractors": distractors,
        "teacher": teacher,
    }
    if protocol == "prompts":
        if "path" not in kw:
            raise ValueError("protocol 'prompts' needs a prompt file (--prompts FILE.yaml)")
        return from_prompt_file(kw.pop("path"), **kw)
    if protocol not in builders:
        raise ValueError(f"unknown protocol {protocol!r}; protocols: {', '.join(PROTOCOLS)}")
    return builders[protocol](**kw)
