"""A tagged registry of the benchmark's tasks, in the spirit of dm_control's suite.

Each registered task is one family evaluated in one split, named ``"<family>/<split>"`` and tagged with
its family, its split and its cloth kind:

    from tasks import suite
    suite.names()                      # all 15
    suite.tagged("tshirt")             # ('tshirt/seen', 'tshirt/unseen-instructions', 'tshirt/unseen-tasks')
    env = suite.load("corner/seen", instance=3, mode="picker")
"""
from __future__ import annotations

from tasks.env import FoldingEnv, TaskSpec
from tasks.families import FAMILIES
from tasks.names import FAMILY_IDS, SPLITS

_TAGS: dict[str, frozenset[str]] = {
    f"{family}/{split}": frozenset({family, split, FAMILIES[family].cloth_kind})
    for family in FAMILY_IDS for split in SPLITS
}


def names() -> tuple[str, ...]:
    return tuple(_TAGS)


def tagged(*tags: str) -> tuple[str, ...]:
    """Names of the tasks carrying every one of `tags`."""
    known = set().union(*_TAGS.values())
    unknown = [t for t in tags if t not in known]
    if unknown:
        raise ValueError(f"unknown tag(s) {unknown}; accepted: {', '.join(sorted(known))}")
    return tuple(name for name, task_tags in _TAGS.items() if set(tags) <= task_tags)


def _check(name: str) -> str:
    if name not in _TAGS:
        raise ValueError(f"unknown task {name!r}; accepted: {', '.join(_TAGS)}")
    return name


def spec(name: str, instance: int, mode: str = "arm", seed: int = 0, stream: str = "eval") -> TaskSpec:
    family, split = _check(name).split("/")
    return TaskSpec(family, instance, split, mode, seed, stream)


def load(name: str, instance: int = 0, mode: str = "arm", seed: int = 0, stream: str = "eval", **env_kwargs) -> FoldingEnv:
    """A ready-to-reset environment for one instance of a registered task."""
    return FoldingEnv(spec(name, instance, mode, seed, stream), **env_kwargs)
