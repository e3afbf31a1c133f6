"""Provenance of a run: its configuration (and the hash that names and guards its folder), the source of
the code that decides its results, and the package versions it ran with.

A run folder is resumed only with the configuration it was started with (benchmark.run.store). The
configuration holds a digest of the code that decides episode results, in two parts: ``code_version``
(tasks/, the scoring of benchmark/run/episode.py and the store) and ``policy_code`` (only the modules of
the evaluated policy, from its ``source_modules()``), so that editing one policy leaves every other
policy's run folders resumable.
"""
from __future__ import annotations

import hashlib
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from policies.base import module_files
from policies.shared.hardware import cpu_kind


def file_entry(path: str | None) -> dict | None:
    """An input file as the configuration records it: absolute path and content hash."""
    if path is None:
        return None
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return {"path": str(Path(path).resolve()), "sha256": digest.hexdigest()}


def _tasks_files() -> list[Path]:
    import tasks

    return sorted(Path(tasks.__path__[0]).rglob("*.py"))


def code_version() -> str:
    """langfold's version plus a hash of the harness code that decides episode results (the simulator and
    tasks, the episode's scoring, the store), so that a folder is never resumed with different code."""
    here = Path(__file__).parent
    files = _tasks_files() + [here / "episode.py", here / "store.py"]
    return f"{_version('langfold')}+src.{source_digest(files)}"


def policy_code(policy_class: type) -> dict[str, str]:
    """The digest of the evaluated policy's own source (its `source_modules()`), by module."""
    return {module: source_digest([Path(f) for f in module_files(module)])
            for module in policy_class.source_modules()}


def source_digest(files: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def simulator_version() -> str:
    """What the oracle's rollouts depend on: a hash of tasks/ (scenes, physics, oracle) and the simulator's
    package versions, so a cached reference never serves a run on another MuJoCo."""
    packages = "+".join(f"{name}.{version}" for name, version in simulator_packages().items())
    return f"{_version('langfold')}+tasks.{source_digest(_tasks_files())}+{packages}"


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def simulator_packages() -> dict[str, str | None]:
    return {p: _version(p) for p in ("mujoco", "dm_control", "numpy")}


def package_versions() -> dict[str, str]:
    """Versions for the run table, read from package metadata (importing torch would cost seconds)."""
    versions = {"python": sys.version.split()[0]}
    for package in ("langfold", "mujoco", "dm_control", "numpy", "torch"):
        if (found := _version(package)) is not None:
            versions[package] = found
    # Results repeat bit for bit on one kind of CPU, not across kinds (math libraries choose their code by
    # CPU features): the same code and packages on another machine ended two noisy T-shirt episodes of
    # 300 (sigma 1.5 mm) differently.
    versions["cpu"] = cpu_kind()
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        versions["git_commit"] = commit
    except (OSError, subprocess.SubprocessError):
        pass   # not a git checkout (an installed wheel): the source hash in the config still identifies it
    return versions


def run_config(*, policy: str, policy_class: type, policy_options: dict[str, Any], checkpoint: str | None,
               families: tuple[str, ...], splits: tuple[str, ...], instances: int, seed: int, mode: str,
               instructions: str | None, episodes: list[list] | None = None) -> dict:
    """Everything that decides a run's results; its hash names the run folder."""
    selection = {} if episodes is None else {"episodes": episodes}
    return {**selection,
        "policy": policy, "policy_options": dict(policy_options),
        "checkpoint": file_entry(checkpoint),
        "families": list(families), "splits": list(splits), "instances": instances,
        "seed": seed, "mode": mode, "instructions": file_entry(instructions),
        "code_version": code_version(), "policy_code": policy_code(policy_class),
        "simulator": simulator_packages(),
    }
