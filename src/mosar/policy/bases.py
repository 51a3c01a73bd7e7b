"""The packaged bases by name: each a checkpoint shipped in ``mosar.data``, the suite it acts in and how it was made
(``docs/base.md`` has the commands). ``--checkpoint NAME`` takes a name or an alias (``base`` is the current one);
``mosar bases`` lists them."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

WEIGHTS = "model.safetensors"  # the same name as mosar.policy.checkpoint.WEIGHTS (that module imports this one)


@dataclass(frozen=True)
class PackagedBase:
    name: str  # what a user passes: base-v9a
    directory: str  # its folder in mosar.data
    suite: str  # the tabletop suite version it was trained on and acts in (its config.json says the same)
    made: str  # how, in one line (docs/base.md#how-the-packaged-base-was-made has the commands)
    aliases: tuple[str, ...] = ()

    @property
    def path(self) -> Path:
        return Path(str(resources.files("mosar.data").joinpath(self.directory)))


#: the current base first: ``base`` names it
PACKAGED_BASES: tuple[PackagedBase, ...] = (
    PackagedBase(
        "base-v9a",
        "base",
        "v1",
        "base-v4 + one round of success-filtered self-imitation under the specific instruction (47 min, 2 cores)",
        ("base",),
    ),
    PackagedBase(
        "base-v4",
        "base_v4",
        "v1",
        "flow-matching BC on 1,562 expert demos in three stages, + 388 recovery demonstrations (v1 to v4)",
        ("base_v4",),
    ),
)


def find_base(name: str) -> PackagedBase | None:
    """The packaged base a name or alias means (None: no such name)."""
    for b in PACKAGED_BASES:
        if name == b.name or name in b.aliases:
            return b
    return None


def packaged_base(name: str = "base") -> Path | None:
    """The directory of the packaged base ``name`` (a name or alias of ``PACKAGED_BASES``; ``base`` is the current
    one); None when no base has that name or its weights are not installed."""
    b = find_base(name)
    return b.path if b is not None and (b.path / WEIGHTS).exists() else None


def base_names() -> list[str]:
    return [n for b in PACKAGED_BASES for n in (b.name, *b.aliases)]
