"""The paper's evaluation protocols (App. A.6) as lists of episode requests.

Layouts follow App. A.1: an episode's layout is fixed by its layout seed and env index, and the
same request list is used for every policy, so results pair at the prompt level. Within a
protocol, repetition r of prompt j under seed s uses env index ``j * reps + r``: every prompt gets
its own layouts, the same for every method.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from mosar.data import INSTRUCTION_LEVELS, PERTURBATION_TYPES
from mosar.envs.suite import Suite, TabletopSuite, train_prompts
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


def _suite(suite: Suite | None) -> Suite:
    return TabletopSuite() if suite is None else suite


def trained(
    tasks: Sequence[str] | None = None, reps: int = 2, seeds: Sequence[int] = EVAL_SEEDS, suite: Suite | None = None
) -> list[EpisodeRequest]:
    """The 10 training prompts per task, each ``reps`` (2) times per seed, seeds 7-10 (tasks: the suite's training
    tasks)."""
    suite = _suite(suite)
    return [
        r
        for t in tasks or suite.tasks("train")
        for r in _prompt_cells("trained", t, [(p.text, p.type) for p in train_prompts(suite, t)], seeds, reps)
    ]


def unseen(
    tasks: Sequence[str] | None = None, reps: int = 1, seeds: Sequence[int] = EVAL_SEEDS, suite: Suite | None = None
) -> list[EpisodeRequest]:
    """The 25 held-out prompts per task, once per seed, seeds 7-10."""
    suite = _suite(suite)
    out = []
    for t in tasks or suite.tasks("train"):
        pool = suite.task(t).prompts
        if pool is None or not pool.unseen:
            raise ValueError(f"task {t!r} of suite {suite.name!r} has no unseen prompts")
        out += _prompt_cells("unseen", t, [(p.text, p.type) for p in pool.unseen], seeds, reps)
    return out


def teacher(
    tasks: Sequence[str] | None = None, trials: int = 40, seeds: Sequence[int] = EVAL_SEEDS, suite: Suite | None = None
) -> list[EpisodeRequest]:
    """The teacher prompt (the specific instruction), ``trials`` episodes per task over the seeds."""
    suite = _suite(suite)
    per_seed = -(-trials // len(seeds))
    out = []
    for t in tasks or suite.tasks("train"):
        cells = _prompt_cells("teacher", t, [(suite.task(t).instructions["specific"], "teacher")], seeds, per_seed)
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
    suite: Suite | None = None,
) -> list[EpisodeRequest]:
    suite = _suite(suite)
    out = []
    for t in tasks:
        for lv in levels:
            for i in range(trials):
                out.append(
                    EpisodeRequest(
                        t,
                        suite.task(t).instructions[lv],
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
    tasks: Sequence[str] | None = None,
    trials: int = 12,
    seed: int = 7,
    levels: Sequence[str] = INSTRUCTION_LEVELS,
    suite: Suite | None = None,
) -> list[EpisodeRequest]:
    """Unseen tasks (the suite's ood split) with their vague / default / specific instructions, 12 trials each,
    layout seed 7."""
    suite = _suite(suite)
    tasks = tasks or suite.tasks("ood")
    if not tasks:
        raise ValueError(f"suite {suite.name!r} has no held-out (ood) tasks")
    return _levels("ood", tasks, trials, seed, levels, suite=suite)


def goal_swap(
    tasks: Sequence[str] | None = None, trials: int = 24, seed: int = 7, suite: Suite | None = None
) -> list[EpisodeRequest]:
    """The mirror task's default instruction, scored on the swapped goal (the mirror task's own
    scorer), 24 trials per task, layout seed 7. The original task's scorer is recorded too, so the
    bowl pair's episodes that satisfy both scorers can be counted."""
    suite = _suite(suite)
    swap = suite.goal_swap()
    tasks = tasks or suite.tasks("train")
    missing = [t for t in tasks if t not in swap]
    if missing:
        raise ValueError(f"suite {suite.name!r} has no goal-swap mirror of {', '.join(missing)}")
    return _levels(
        "goal-swap",
        [swap[t] for t in tasks],
        trials,
        seed,
        ("default",),
        scorer_of=lambda mirror: {v: k for k, v in swap.items()}[mirror],
        suite=suite,
    )


def distractors(
    tasks: Sequence[str] | None = None, trials: int = 24, seed: int = 7, suite: Suite | None = None
) -> list[EpisodeRequest]:
    """The training scenes with the three visual distractors, default instruction, 24 trials."""
    suite = _suite(suite)
    return _levels("distractors", tasks or suite.tasks("train"), trials, seed, ("default",), True, suite=suite)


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


def load_prompt_file(path: str | Path, suite: Suite | None = None) -> dict[str, list[tuple[str, str]]]:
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
    known = _suite(suite).tasks()
    for task, entries in data.items():
        if not isinstance(task, str) or task not in known:
            raise ValueError(f"prompt file {str(p)!r}: unknown task {_short(task)}; known tasks: {', '.join(known)}")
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


def from_prompt_file(
    path: str | Path, reps: int = 1, seeds: Sequence[int] = EVAL_SEEDS, suite: Suite | None = None
) -> list[EpisodeRequest]:
    data = load_prompt_file(path, suite)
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
