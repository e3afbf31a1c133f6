"""`bench run`: evaluate one policy on families x splits x instances, resumably, on local processes or Ray.

The run folder (default ``runs/<policy>-<mode>-<hash8>``, hash of the configuration) holds the SQLite
store, ``summary.json`` and optional videos. Everything that can be wrong with the input is checked
before the first episode (benchmark.run.options). Episodes are pure functions of their task spec
(benchmark.run.episode), so the results do not depend on the executor, the number of workers, the
completion order or the number of processes sharing the folder; within a process only the parent
writes the store.

The parts: options.py (input), provenance.py (configuration, its hash, versions), plan.py (the episode
list), scheduler.py (references first, crash retries, claims), executors.py (where tasks run),
progress.py, store.py, results.py (summary and printed table).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TextIO

from benchmark.run.executors import make_executor
from benchmark.run.options import (REFERENCE_CACHE_FILENAME, RunError, RunOptions, RunStopped, check_folder,
                                   check_names, check_numbers, checked_checkpoint, load_checked_policy)
from benchmark.run.plan import Job, episode_jobs
from benchmark.run.progress import Progress
from benchmark.run.provenance import package_versions, run_config, simulator_version
from benchmark.run.results import format_results, run_summary
from benchmark.run.scheduler import Scheduler
from benchmark.run.store import Claimant, ConfigMismatchError, ReferenceCache, Store, StoreError, config_hash
from tasks.instructions import Instruction, InstructionFileError, load_instruction_file
from tasks.names import CUSTOM_SPLIT, FAMILY_IDS, SPLITS

# How often a process waits for episodes that another process sharing the run folder is computing.
WAIT_FOR_OTHERS_S = 2.0

__all__ = ["RunError", "RunOptions", "RunResult", "RunStopped", "prepare", "run"]


@dataclass
class Prepared:
    options: RunOptions
    config: dict
    config_hash: str
    versions: dict[str, str]
    run_dir: Path
    policy: Any
    custom: tuple[Instruction, ...] | None
    jobs: list[Job] = field(default_factory=list)


@dataclass
class RunResult:
    run_dir: Path
    computed: int              # episodes computed by this invocation
    total: int                 # episodes of the configuration
    summary_path: Path
    summary: dict


def _families_and_splits(options: RunOptions) -> tuple[tuple[str, ...], tuple[str, ...], tuple[Instruction, ...] | None]:
    if options.episodes is not None:
        return _checked_episodes(options)
    families = check_names(FAMILY_IDS if options.families is None else tuple(options.families), FAMILY_IDS, "family")
    if options.instructions is None:
        splits = check_names(SPLITS if options.splits is None else tuple(options.splits), SPLITS, "split")
        return families, splits, None
    if options.splits is not None:
        raise RunError("--splits and --instructions exclude each other: a custom instruction file "
                       f"is evaluated as its own split, '{CUSTOM_SPLIT}'")
    try:
        custom = load_instruction_file(options.instructions)
    except InstructionFileError as error:
        raise RunError(f"malformed instruction file: {error}") from None
    covered = {i.family for i in custom}
    if options.families is None:
        families = tuple(f for f in FAMILY_IDS if f in covered)
    if missing := [f for f in families if f not in covered]:
        raise RunError(f"instruction file {options.instructions} has no instruction for famil"
                       f"{'y' if len(missing) == 1 else 'ies'} {', '.join(missing)}; it covers: "
                       f"{', '.join(f for f in FAMILY_IDS if f in covered)} (choose with --families)")
    return families, (CUSTOM_SPLIT,), custom


def _checked_episodes(options: RunOptions) -> tuple[tuple[str, ...], tuple[str, ...], None]:
    if options.instructions is not None:
        raise RunError("an episode selection is run on the benchmark's splits, not with an instruction file")
    if not options.episodes:
        raise RunError("the episode selection is empty")
    for family, split, instance in options.episodes:
        check_names((family,), FAMILY_IDS, "family")
        check_names((split,), SPLITS, "split")
        if not isinstance(instance, int) or instance < 0:
            raise RunError(f"episode ({family}, {split}, {instance!r}): the instance must be an integer >= 0")
    if len(set(options.episodes)) != len(options.episodes):
        raise RunError("the episode selection names an episode twice")
    return (check_names(tuple(e[0] for e in options.episodes), FAMILY_IDS, "family"),
            check_names(tuple(e[1] for e in options.episodes), SPLITS, "split"), None)


def prepare(options: RunOptions) -> Prepared:
    """Checks everything, loads the policy once, builds the configuration and the episode list."""
    check_numbers(options)
    families, splits, custom = _families_and_splits(options)
    if options.out:
        check_folder(Path(options.out), "--out")
    options = replace(options, checkpoint=checked_checkpoint(options.policy, options.checkpoint))
    policy = load_checked_policy(options.policy, options.checkpoint, options.policy_options)
    config = run_config(policy=options.policy, policy_class=type(policy), policy_options=dict(options.policy_options),
                        checkpoint=options.checkpoint, families=families, splits=splits, instances=options.instances,
                        seed=options.seed, mode=options.mode, instructions=options.instructions,
                        episodes=None if options.episodes is None else [list(e) for e in options.episodes])
    digest = config_hash(config)
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in options.policy)
    run_dir = Path(options.out) if options.out else Path(options.runs_root) / f"{safe_name}-{options.mode}-{digest[:8]}"
    check_folder(run_dir, "run folder")
    prepared = Prepared(options, config, digest, package_versions(), run_dir, policy, custom)
    prepared.jobs = episode_jobs(run_dir, families, splits, options.instances, options.seed, options.mode,
                                 options.record, custom, options.episodes)
    return prepared


def _open_store(prepared: Prepared) -> Store:
    try:
        return Store(prepared.run_dir, prepared.config, prepared.versions)
    except (ConfigMismatchError, StoreError) as error:
        raise RunError(str(error)) from None


def _reference_cache(options: RunOptions, run_dir: Path) -> ReferenceCache | None:
    if options.reference_cache is None:
        return None
    path = Path(options.reference_cache or run_dir.parent / REFERENCE_CACHE_FILENAME)
    try:
        return ReferenceCache(path, simulator_version())
    except StoreError as error:
        raise RunError(f"--reference-cache: {error}") from None


def run(options: RunOptions, stdout: TextIO | None = None, stderr: TextIO | None = None) -> RunResult:
    """Runs (or resumes, or joins) the evaluation; RunError for bad input, RunStopped past --max-failures."""
    # Resolved per call, not as defaults: pytest and callers swap sys.stdout after import.
    stdout, stderr = stdout or sys.stdout, stderr or sys.stderr
    prepared = prepare(options)
    claimant = Claimant.this_process()
    with _open_store(prepared) as store:
        finished = store.finished_keys()
        pending = [job for job in prepared.jobs if job.key not in finished]
        successes = sum(bool(r["success"]) for r in store.records())
        progress = Progress(options.output, len(prepared.jobs), len(prepared.jobs) - len(pending), successes,
                            stdout, stderr)
        scheduler = None
        started = time.perf_counter()
        invocation = None
        try:
            if pending:
                cache = _reference_cache(options, prepared.run_dir)
                executor = make_executor(options.executor, options.workers, options.policy, options.checkpoint,
                                         prepared.policy, prepared.custom, options.ray_address,
                                         options.policy_options)
                invocation = store.start_invocation(datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
                                                    options.executor, executor.capacity, claimant)
                try:
                    scheduler = Scheduler(store, executor, progress, claimant, prepared.custom,
                                          options.max_failures, cache,
                                          invocation=lambda: (invocation, time.perf_counter() - started))
                    _run_until_done(prepared, store, scheduler, progress)
                finally:
                    executor.close()
                    if cache is not None:
                        cache.close()
        finally:
            progress.close()
            if invocation is not None:   # also after a crash or Ctrl-C
                store.end_invocation(invocation, time.perf_counter() - started)
                store.release_claims(claimant)
        computed = scheduler.tally.episodes if scheduler else 0
        records = list(store.records())
        if scheduler is not None and scheduler.stop_message:
            if len(records) < len(prepared.jobs):   # no summary of a partial run: it could pass for a full one
                raise RunStopped(scheduler.stop_message)
            stderr.write(scheduler.stop_message.replace("stopping: ", "warning: ") + "\n")
        summary, summary_path = run_summary(prepared, records, store.invocations(), stderr)
    out = stderr if options.output == "jsonl" else stdout   # stdout carries only JSON lines with --jsonl
    out.write(format_results(prepared, records, summary, computed, summary_path) + "\n")
    out.flush()
    return RunResult(prepared.run_dir, computed, len(prepared.jobs), summary_path, summary)


def _run_until_done(prepared: Prepared, store: Store, scheduler: Scheduler, progress: Progress) -> None:
    """Passes of the scheduler until every episode is stored: between passes, the episodes other
    processes hold are waited for (and taken over once their claims go stale)."""
    done_before = store.finished_keys()
    while True:
        pending = [job for job in prepared.jobs if job.key not in done_before]
        if not pending or scheduler.stop_message:
            return
        scheduler.run(pending)
        if not scheduler.held_elsewhere or scheduler.stop_message:
            return
        holders = sorted(set(h for h in scheduler.held_elsewhere.values() if h != "finished"))
        if holders:
            progress.note(f"waiting for {len(scheduler.held_elsewhere)} episode(s) held by {', '.join(holders)}")
            time.sleep(WAIT_FOR_OTHERS_S)
        done_now = store.finished_keys()
        elsewhere = done_now - done_before - scheduler.stored
        if elsewhere:
            records = [r for r in store.records() if (r["family"], r["split"], r["instance"], r["seed"]) in elsewhere]
            progress.elsewhere(len(records), sum(bool(r["success"]) for r in records))
        scheduler.stored |= elsewhere
        done_before = done_now
