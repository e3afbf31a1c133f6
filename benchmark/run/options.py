"""What `bench run` accepts, and every check of it that can be made before the first episode.

A mistake in the input (an unknown name, a missing file, a folder that is not a folder) is a
:class:`RunError`: the command line prints it on one line and exits with code 2, never a traceback.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from tasks.names import MODES

EXECUTORS = ("local", "ray")
RAY_MISSING = "--executor ray needs the optional dependency ray: pip install 'ray>=2.40' (or 'langfold[ray]')"
REFERENCE_CACHE_FILENAME = "references.sqlite"


class RunError(ValueError):
    """Bad input (unknown name, missing file, ...): reported to the user, exit code 2."""


class RunStopped(RuntimeError):
    """The run stopped early (too many policy failures, workers that cannot start or that die computing
    a reference); the store keeps what finished. Exit code 1."""


@dataclass(frozen=True)
class RunOptions:
    policy: str
    checkpoint: str | None = None
    policy_options: tuple[tuple[str, str], ...] = ()   # --policy-arg KEY=VALUE, in the order given
    families: tuple[str, ...] | None = None      # None: all five, or those the instruction file covers
    splits: tuple[str, ...] | None = None        # None: all three, or "custom" with `instructions`
    instances: int = 50
    # (family, split, instance) episodes to run instead of families x splits x range(instances), for a
    # fixed selection (the regression suite, benchmark/regress.py); not combined with `instructions`.
    episodes: tuple[tuple[str, str, int], ...] | None = None
    seed: int = 0
    mode: str = "arm"
    instructions: str | None = None
    workers: int | None = None                   # None: os.cpu_count()
    executor: str = "local"
    ray_address: str | None = None
    out: str | None = None
    record: int = 0
    max_failures: int = 50
    output: str = "bar"                          # "bar" | "quiet" | "jsonl"
    command: str = ""
    runs_root: str = "runs"
    # Oracle rollouts shared between runs: "" (default) puts them beside the run folder, in
    # <parent of the run folder>/references.sqlite, so runs under one folder share them; None: none.
    reference_cache: str | None = ""




def check_names(given: tuple[str, ...], accepted: tuple[str, ...], what: str) -> tuple[str, ...]:
    """The given names in canonical order, duplicates dropped ("half,corner" and "corner,half" are the same
    run); RunError naming the unknown ones and the accepted ones."""
    unknown = [name for name in given if name not in accepted]
    if unknown or not given:
        raise RunError(f"unknown {what} {', '.join(map(repr, unknown)) or '(none given)'}; "
                       f"accepted: {', '.join(accepted)}")
    return tuple(name for name in accepted if name in given)


def check_numbers(options: RunOptions) -> None:
    for name, value, low in (("instances", options.instances, 1), ("seed", options.seed, 0),
                             ("record", options.record, 0), ("max-failures", options.max_failures, 0)):
        if value < low:
            raise RunError(f"--{name} must be >= {low}, got {value}")
    if options.workers is not None and options.workers < 1:
        raise RunError(f"--workers must be >= 1, got {options.workers}")
    if options.mode not in MODES:
        raise RunError(f"unknown mode {options.mode!r}; accepted: {', '.join(MODES)}")
    if options.executor not in EXECUTORS:
        raise RunError(f"unknown executor {options.executor!r}; accepted: {', '.join(EXECUTORS)}")
    if options.executor == "ray" and importlib.util.find_spec("ray") is None:
        raise RunError(RAY_MISSING)


def check_folder(path: Path, what: str) -> None:
    """A folder the run will write into must be a folder (or not exist yet)."""
    if path.exists() and not path.is_dir():
        raise RunError(f"{what} {path} is a file, not a folder")


def checked_checkpoint(name: str, checkpoint: str | None) -> str | None:
    """The checkpoint a run loads: the one given, else the one the policy ships with (if any), so that the
    run's configuration records the file (path and SHA-256) whichever way it was chosen."""
    from policies.registry import PolicyLoadError, packaged_checkpoint

    if checkpoint is not None:
        return checkpoint
    try:
        return packaged_checkpoint(name)
    except PolicyLoadError as error:
        raise RunError(str(error)) from None


def load_checked_policy(name: str, checkpoint: str | None, options: tuple[tuple[str, str], ...] = ()):
    """load_policy, with every failure turned into a RunError that names the policy and the file."""
    from policies.registry import PolicyLoadError, load_policy

    if checkpoint is not None and not Path(checkpoint).is_file():
        raise RunError(f"checkpoint {checkpoint!r} not found (policy {name!r})")
    try:
        return load_policy(name, checkpoint, dict(options))
    except PolicyLoadError as error:
        raise RunError(str(error)) from None
    except Exception as error:  # noqa: BLE001 - a corrupt checkpoint can raise anything from its loader
        if checkpoint is not None:
            raise RunError(f"cannot load policy {name!r} from checkpoint {checkpoint!r}: "
                           f"{type(error).__name__}: {error}") from None
        given = ", ".join(f"{k}={v}" for k, v in options) or "no options"
        raise RunError(f"cannot create policy {name!r} ({given}): {type(error).__name__}: {error}") from None
