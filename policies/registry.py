"""Policies by name, imported lazily so that listing them never loads torch.

Three ways to name a policy:
- a built-in name: `oracle`, `random`, the probes `noisy-oracle`, `noop`, `skip`, `mirror`, `offset`
  (learned policies register here as they arrive, pointing at their light configuration module,
  `policies.learned.<name>.configuration:<Class>`, which imports the heavy model only when loading a
  checkpoint; docs/learned_policies.md);
- a policy installed by another package under the entry-point group ``langfold.policies``;
- an import path ``package.module:ClassName``.
"""
from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from importlib import metadata
from typing import Any

from policies.base import Policy, PolicyLoadError

ENTRY_POINT_GROUP = "langfold.policies"
BUILTIN: dict[str, str] = {
    "oracle": "policies.oracle:OraclePolicy",
    "random": "policies.random_policy:RandomPolicy",
    # Probes: checks of the benchmark itself (see policies/probes.py), not methods.
    "noisy-oracle": "policies.probes:NoisyOracle",
    "noop": "policies.probes:Noop",
    "skip": "policies.probes:Skip",
    "mirror": "policies.probes:Mirror",
    "offset": "policies.probes:Offset",
    "ceiling": "policies.probes:Ceiling",
    # Learned policies: the light configuration module; the network loads with the checkpoint.
    "ours": "policies.learned.ours.configuration:OursPolicy",
    "ours-nograph": "policies.learned.ours.configuration:OursNoGraphPolicy",
}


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


def packaged_checkpoint(name: str) -> str | None:
    """The checkpoint file a learned policy ships with (its class's `default_checkpoint()`), if it has one
    and the file is installed; None for a policy that takes no checkpoint or ships none."""
    cls = resolve(name)
    finder = getattr(cls, "default_checkpoint", None)
    if not getattr(cls, "needs_checkpoint", False) or finder is None:
        return None
    path = finder()
    return str(path) if path.is_file() else None


def load_policy(name: str, checkpoint: str | None = None, options: Mapping[str, str] | None = None) -> Policy:
    """Instantiates a policy; learned policies load their checkpoint here, before any episode runs.

    `options` (from ``--policy-arg KEY=VALUE``) become keyword arguments of the policy's constructor,
    each converted to the type of that argument's default; an unknown key is refused with the accepted ones.
    """
    cls = resolve(name)
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise PolicyLoadError(f"{name!r} resolves to {cls!r}, which is not a langfold Policy subclass")
    kwargs = _constructor_options(cls, name, dict(options or {}))
    if checkpoint is not None:
        return cls.from_checkpoint(checkpoint, **kwargs)
    if cls.needs_checkpoint:
        checkpoint = packaged_checkpoint(name)
        if checkpoint is None:
            raise PolicyLoadError(f"policy {name!r} is a learned policy and ships no checkpoint: "
                                  f"it needs --checkpoint PATH")
        return cls.from_checkpoint(checkpoint, **kwargs)
    try:
        return cls(**kwargs)
    except PolicyLoadError:
        raise
    except ValueError as error:   # an option of the right type but out of range, said by the policy itself
        raise PolicyLoadError(f"policy {name!r}: {error}") from error


def policy_options(name: str) -> dict[str, Any]:
    """The options a policy accepts, with their defaults (for `bench list` and error messages)."""
    return {p.name: p.default for p in _option_parameters(resolve(name))}


def _option_parameters(cls: type) -> list[inspect.Parameter]:
    signature = inspect.signature(cls.__init__)
    return [p for p in list(signature.parameters.values())[1:]
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.default is not p.empty]


def _constructor_options(cls: type, name: str, options: dict[str, str]) -> dict[str, Any]:
    accepted = {p.name: p.default for p in _option_parameters(cls)}
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        listed = ", ".join(f"{k} (default {v!r})" for k, v in accepted.items()) or "none"
        raise PolicyLoadError(f"policy {name!r} has no option {', '.join(map(repr, unknown))}; accepted: {listed}")
    kwargs = {}
    for key, text in options.items():
        default = accepted[key]
        kind = type(default) if default is not None else str
        try:
            if kind is bool:
                if str(text).lower() not in ("true", "false", "1", "0"):
                    raise ValueError("expected true or false")
                kwargs[key] = str(text).lower() in ("true", "1")
            else:
                kwargs[key] = kind(text)
        except (TypeError, ValueError) as error:
            raise PolicyLoadError(f"policy {name!r} option {key}={text!r}: expected a {kind.__name__} "
                                  f"({error})") from None
    return kwargs
