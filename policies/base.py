"""The policy contract every registered policy implements.

A policy is reset at the start of each episode with the episode's seed, then asked for one
pick-and-place per move it has to execute:

    class MyPolicy(Policy):
        name = "my-policy"
        def act(self, observation, env=None):
            pick = observation.points[len(observation.points) // 2]       # any visible cloth point
            return PolicyOutput(PickPlace(pick, pick + [0.05, 0.0, 0.0]), done=0.0)

`observation` is a `tasks.env.Observation` (depth image, cloth mask, visible point cloud, camera,
instruction text). Only *privileged* policies (the oracle and the probes) also receive the environment,
to read the true cloth state; learned policies never do.

What the harness reads from a policy, and nothing else (tests/test_policies.py checks every registered
policy against it):

- ``name``, ``privileged``: class attributes;
- ``needs_checkpoint``: a class attribute; True for a learned policy, which is then only ever built by
  ``from_checkpoint(path, **options)``;
- ``info()``: what reports print about it (:class:`PolicyInfo`: demonstrations, text encoder, image size);
- ``torch_module()``: the network, for `bench capacity` (None when there is none);
- ``source_modules()``: the modules whose code decides what the policy does; their source is hashed into
  a run's configuration, so editing one policy never stops another policy's run folders from resuming.

docs/learned_policies.md describes how a learned policy's package is laid out.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from tasks.primitive import Action


class PolicyLoadError(ValueError):
    """An unknown policy name, an import path that does not resolve, or an unusable checkpoint."""


@dataclass(frozen=True)
class PolicyOutput:
    action: Action         # a PickPlace (one hand) or a TwoHanded (both hands at once)
    done: float = 0.0      # the policy's estimate that the instruction is complete after this action (0..1)


@dataclass(frozen=True)
class PolicyInfo:
    """What a run's summary and the report's tables say about a policy (schema: benchmark.report.summary)."""
    demos: int | None = None            # demonstrations per family the checkpoint was trained on
    text_encoder: str | None = None     # the language encoder, e.g. "clip-rn50" or "all-minilm-l6-v2"
    image_size: int | None = None       # the depth image size the network takes; None: the observation's
    # A learned policy's parts as its checkpoint measured them on held-out demonstrations (None: no such
    # part): {"accuracy", "examples"} for the success classifier, {"precision", "recall", "graphs",
    # "edges"} for the frozen edge GNN.
    success_classifier: dict | None = None
    edge_gnn: dict | None = None


class Policy:
    name: ClassVar[str] = "policy"
    privileged: ClassVar[bool] = False         # True: act() receives the environment (ground truth)
    needs_checkpoint: ClassVar[bool] = False   # True: built by from_checkpoint only (a learned policy)
    # Modules besides the policy's own whose code decides its actions (e.g. policies.shared.graph).
    shared_modules: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def from_checkpoint(cls, path: str, **options: Any) -> "Policy":
        """A learned policy loaded from its checkpoint file; `options` as for the constructor."""
        raise PolicyLoadError(f"policy {cls.name!r} takes no checkpoint, but --checkpoint {path} was given")

    def reset(self, seed: int) -> None:
        """Called at the start of every episode; `seed` is derived from the episode, for stochastic policies."""

    def act(self, observation, env=None) -> PolicyOutput:
        raise NotImplementedError

    def info(self) -> PolicyInfo:
        return PolicyInfo()

    def torch_module(self):
        """The torch.nn.Module behind a learned policy (for capacity measurement), or None."""
        return None

    @classmethod
    def source_modules(cls) -> tuple[str, ...]:
        """The modules whose source decides this policy's actions: its own module (a learned policy's whole
        package: configuration and modeling), this contract, and `shared_modules`. tasks/ is hashed
        separately, for every policy."""
        own = cls.__module__
        package = own.rpartition(".")[0]
        if package.startswith("policies.learned."):
            own = package
        return tuple(dict.fromkeys((own, __name__, *cls.shared_modules)))


def module_files(module: str) -> list[str]:
    """The source files of a module, or of every module of a package, without importing it."""
    from pathlib import Path

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return []
    origin = Path(spec.origin)
    if spec.submodule_search_locations:          # a package: all of it
        return sorted(str(p) for location in spec.submodule_search_locations for p in Path(location).rglob("*.py"))
    return [str(origin)]


def episode_rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(seed))
