"""Policies by name, imported lazily so that listing them never loads torch.

Three ways to name a policy:
- a built-in name: `oracle`, `random` (learned policies register here as they arrive);
- a policy installed by another package under the entry-point group ``langfold.policies``;
- an import path ``package.module:ClassName``.
"""
from __future__ import annotations

import importlib
from importlib import metadata

from policies.base import Policy

ENTRY_POINT_GROUP = "langfold.policies"
BUILTIN: dict[str, str] = {
    "oracle": "policies.oracle:OraclePolicy",
    "random": "policies.random_policy:RandomPolicy",
}
LEARNED: frozenset[str] = frozenset()   # built-ins that need a checkpoint


class PolicyLoadError(ValueError):
    """An unknown policy name, an import path that does not resolve, or an unusable checkpoint."""


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    return sorted(set(BUILTIN) | set(_entry_points()))


def _import(path: str):
    module_name, _, attribute = path.partition(":")
    if not module_name or not attribute:
        raise PolicyLoadError(f"policy path {path!r} must look like package.module:ClassName")
    try:
        return getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError) as error:
        raise PolicyLoadError(f"cannot import policy {path!r}: {error}") from error


def resolve(name: str) -> type:
    """The policy class for a name, entry point or import path."""
    if name in BUILTIN:
        return _import(BUILTIN[name])
    entry_points = _entry_points()
    if name in entry_points:
        return entry_points[name].load()
    if ":" in name:
        return _import(name)
    raise PolicyLoadError(f"unknown policy {name!r}; accepted: {', '.join(available())}, "
                          f"or package.module:ClassName")


def load_policy(name: str, checkpoint: str | None = None) -> Policy:
    """Instantiates a policy; learned policies load their checkpoint here, before any episode runs."""
    cls = resolve(name)
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise PolicyLoadError(f"{name!r} resolves to {cls!r}, which is not a langfold Policy subclass")
    if checkpoint is not None:
        if not hasattr(cls, "from_checkpoint"):
            raise PolicyLoadError(f"policy {name!r} takes no checkpoint, but --checkpoint {checkpoint} was given")
        return cls.from_checkpoint(checkpoint)
    if name in LEARNED:
        raise PolicyLoadError(f"policy {name!r} needs --checkpoint PATH")
    return cls()
