"""Frozen configurations made of frozen groups (``TrainConfig``, ``PretrainConfig``): the checks every group runs on
its own fields, and the routing of a field named alone (``override(cfg, GROUPS, clip_eps=0.1)``, a flat saved
configuration) to the group that holds it. Every field name is unique across a configuration's groups."""

from __future__ import annotations

from dataclasses import fields, replace
from functools import cache
from typing import Annotated, Literal, Mapping, TypeVar, get_args, get_origin, get_type_hints

import tyro

C = TypeVar("C")


@cache
def literal_choices(cls: type) -> dict[str, tuple]:
    """The dataclass ``cls``'s fields typed ``Literal[...]``, each with its values (what ``check_choices`` checks and
    tyro offers as choices)."""
    return {f: get_args(t) for f, t in get_type_hints(cls).items() if get_origin(t) is Literal}


def check_choices(config) -> None:
    """Every ``Literal`` field of the dataclass instance ``config`` holds one of its values."""
    for name, choices in literal_choices(type(config)).items():
        value = getattr(config, name)
        if value not in choices:
            raise ValueError(f"unknown {name} {value!r}; choices: {', '.join(choices)}")


def check_at_least(config, names: tuple[str, ...], low: int = 1) -> None:
    """Each of ``config``'s fields ``names`` is >= ``low``."""
    for name in names:
        if getattr(config, name) < low:
            raise ValueError(f"{name} must be >= {low}, got {getattr(config, name)}")


def check_positive(config, names: tuple[str, ...]) -> None:
    """Each of ``config``'s fields ``names`` is > 0."""
    for name in names:
        if not getattr(config, name) > 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")


def groups_of(cls: type) -> dict[str, type]:
    """The groups of the configuration class ``cls``: its fields typed ``Annotated[Group, tyro.conf.OmitArgPrefixes]``
    (a group's fields keep their own flags), by attribute name. A nested dataclass with prefixed flags (TrainConfig's
    ``gate``) is a field, not a group."""
    return {
        name: get_args(hint)[0]
        for name, hint in get_type_hints(cls, include_extras=True).items()
        if get_origin(hint) is Annotated and tyro.conf.OmitArgPrefixes in get_args(hint)[1:]
    }


def field_groups(groups: Mapping[str, type]) -> dict[str, str]:
    """field name -> the name of the group that holds it; refuses a name two groups share."""
    owner: dict[str, str] = {}
    for group, cls in groups.items():
        for f in fields(cls):
            if f.name in owner:
                raise TypeError(f"field {f.name!r} is in groups {owner[f.name]!r} and {group!r}")
            owner[f.name] = group
    return owner


def override(config: C, groups: Mapping[str, type], **changes) -> C:
    """``config`` with ``changes`` made, each named by its field alone, wherever it lives: a group's fields are
    replaced in that group, the others at the top; every check runs once, on the result."""
    owner = field_groups(groups)
    top = {k: v for k, v in changes.items() if k not in owner}
    for group in dict.fromkeys(owner[k] for k in changes if k in owner):
        top[group] = replace(getattr(config, group), **{k: v for k, v in changes.items() if owner.get(k) == group})
    return replace(config, **top)


def flatten(saved: dict, groups: Mapping[str, type]) -> dict:
    """A saved configuration (nested by ``groups``, or flat as written before the groups) as one flat dict."""
    flat = {k: v for k, v in saved.items() if k not in groups}
    for group in groups:
        flat.update(saved.get(group, {}))
    return flat


def saved_field(saved: dict, name: str, default=None):
    """Field ``name`` of a saved configuration, at its top (flat, as written before the groups) or in one of its
    groups, without knowing which configuration wrote it; ``default`` where it has none."""
    if name in saved:
        return saved[name]
    for value in saved.values():
        if isinstance(value, dict) and name in value:
            return value[name]
    return default
