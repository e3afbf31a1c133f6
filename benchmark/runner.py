"""`bench run`: evaluate one policy on families x splits x instances, resumably, on local processes or Ray.

The run folder (default ``runs/<policy>-<mode>-<hash8>``, hash of the configuration) holds the SQLite
store, ``summary.json`` and optional videos. Everything that can be wrong with the input is checked
before the first episode. Episodes are pure functions of their task spec (benchmark.episode), so the
results do not depend on the executor, the number of workers or the completion order; only the parent
process writes the store.

Crash handling: a worker process that dies takes its pool down with every episode in flight, and which
of them killed it is unknown. Those episodes are retried one at a time (isolated), so a second death is
attributed exactly: that episode is recorded as failed "worker died twice" and the run goes on. The
executors themselves (in-process, process pool, Ray) are in benchmark.executors.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

from benchmark.episode import POLICY_FAILURE_KINDS, failed_record, reference_key
from benchmark.executors import EXECUTORS, RAY_MISSING, Executor, RunError, RunStopped, Task, WorkerDied, make_executor
from benchmark.store import ConfigMismatchError, Reference, ReferenceCache, Store, config_hash
from benchmark.summary import make_summary, write_summary
from tasks.env import TaskSpec, custom_subtasks, plan_episode
from tasks.instructions import Instruction, InstructionFileError, load_instruction_file
from tasks.scene import SceneConfig   # episodes run in the default scene; its depth image size goes in the summary
from tasks.names import CUSTOM_SPLIT, FAMILY_IDS, MODES, SPLITS

WORKER_DIED_TWICE = "worker died twice"
REFERENCE_CACHE_FILENAME = "references.sqlite"


@dataclass(frozen=True)
class RunOptions:
    policy: str
    checkpoint: str | None = None
    policy_options: tuple[tuple[str, str], ...] = ()   # --policy-arg KEY=VALUE, in the order given
    families: tuple[str, ...] | None = None      # None: all five, or those the instruction file covers
    splits: tuple[str, ...] | None = None        # None: all three, or "custom" with `instructions`
    instances: int = 50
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


@dataclass(frozen=True)
class Job:
    index: int                 # position in the deterministic episode order
    spec: TaskSpec
    reference_key: str
    record_path: str | None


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


# ---------------------------------------------------------------------------------------------------
# Validation and configuration
# ---------------------------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def code_version() -> str:
    """langfold's version plus a hash of the code that determines episode results (simulator, tasks,
    policies, scoring), so that a folder is never resumed with different code."""
    import benchmark
    import policies
    import tasks

    files = [p for pkg in (tasks, policies) for p in sorted(Path(pkg.__path__[0]).rglob("*.py"))]
    files += [Path(benchmark.__path__[0]) / name for name in ("episode.py", "store.py")]
    return f"{_version('langfold')}+src.{_source_digest(files)}"


def _source_digest(files: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def simulator_version() -> str:
    """A hash of tasks/ (scenes, physics, oracle): what the oracle's rollouts depend on."""
    import tasks

    return f"{_version('langfold')}+tasks.{_source_digest(sorted(Path(tasks.__path__[0]).rglob('*.py')))}"


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def package_versions() -> dict[str, str]:
    """Versions for the run table, read from package metadata (importing torch would cost seconds)."""
    versions = {"python": sys.version.split()[0]}
    for package in ("langfold", "mujoco", "dm_control", "numpy", "torch"):
        if (found := _version(package)) is not None:
            versions[package] = found
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        versions["git_commit"] = commit
    except (OSError, subprocess.SubprocessError):
        pass   # not a git checkout (an installed wheel): the source hash in the config still identifies it
    return versions


def _check_names(given: tuple[str, ...], accepted: tuple[str, ...], what: str) -> tuple[str, ...]:
    unknown = [name for name in given if name not in accepted]
    if unknown or not given:
        raise RunError(f"unknown {what} {', '.join(map(repr, unknown)) or '(none given)'}; "
                       f"accepted: {', '.join(accepted)}")
    # Canonical order, duplicates dropped: "half,corner" and "corner,half" are the same run.
    return tuple(name for name in accepted if name in given)


def _check_numbers(options: RunOptions) -> None:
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
        source = f"from checkpoint {checkpoint!r}" if checkpoint is not None else f"with options {dict(options)}"
        raise RunError(f"cannot load policy {name!r} {source}: {type(error).__name__}: {error}") from None


def prepare(options: RunOptions) -> Prepared:
    """Checks everything, loads the policy once, builds the configuration and the episode list."""
    _check_numbers(options)
    families = _check_names(FAMILY_IDS if options.families is None else tuple(options.families), FAMILY_IDS, "family")
    custom = None
    if options.instructions is not None:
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
        splits: tuple[str, ...] = (CUSTOM_SPLIT,)
    else:
        splits = _check_names(SPLITS if options.splits is None else tuple(options.splits), SPLITS, "split")
    policy = load_checked_policy(options.policy, options.checkpoint, options.policy_options)

    def file_entry(path: str | None) -> dict | None:
        return None if path is None else {"path": str(Path(path).resolve()), "sha256": _sha256(Path(path))}

    config = {
        "policy": options.policy, "policy_options": dict(options.policy_options),
        "checkpoint": file_entry(options.checkpoint),
        "families": list(families), "splits": list(splits), "instances": options.instances,
        "seed": options.seed, "mode": options.mode, "instructions": file_entry(options.instructions),
        "code_version": code_version(),
        "simulator": {p: _version(p) for p in ("mujoco", "dm_control", "numpy")},
    }
    digest = config_hash(config)
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in options.policy)
    run_dir = Path(options.out) if options.out else Path(options.runs_root) / f"{safe_name}-{options.mode}-{digest[:8]}"
    prepared = Prepared(options, config, digest, package_versions(), run_dir, policy, custom)
    prepared.jobs = _episode_jobs(prepared, families, splits)
    return prepared


def _episode_jobs(prepared: Prepared, families: tuple[str, ...], splits: tuple[str, ...]) -> list[Job]:
    options, jobs = prepared.options, []
    for family in families:
        for split in splits:
            for instance in range(options.instances):
                spec = TaskSpec(family, instance, split, options.mode, options.seed)
                index = len(jobs)
                video = None
                if index < options.record:
                    video = str(prepared.run_dir / "videos" / f"{family}-{split}-{instance:03d}-seed{options.seed}.gif")
                jobs.append(Job(index, spec, reference_key(spec, plan_episode(spec, prepared.custom)), video))
    return jobs


def episode_key(spec: TaskSpec) -> tuple[str, str, int, int]:
    return spec.family, spec.split, int(spec.instance), int(spec.seed)


# ---------------------------------------------------------------------------------------------------
# Scheduling: references first, episodes as their reference lands, isolated retries after a crash
# ---------------------------------------------------------------------------------------------------
class _Progress:
    """tqdm bar on stderr (episodes done, successes so far, ETA) and/or JSON lines on stdout."""

    def __init__(self, output: str, total: int, done: int, successes: int, stdout: TextIO, stderr: TextIO):
        from tqdm import tqdm

        self._jsonl = output == "jsonl"
        self._stdout = stdout
        self._successes, self._finished = successes, done
        self._bar = tqdm(total=total, initial=done, desc="episodes", unit="ep", file=stderr,
                         disable=output == "quiet", dynamic_ncols=True)
        self._bar.set_postfix_str(self._postfix())

    def _postfix(self) -> str:
        return f"success {self._successes}/{self._finished}"

    def episode(self, record: dict) -> None:
        self._finished += 1
        self._successes += bool(record["success"])
        if self._jsonl:
            self._stdout.write(json.dumps(record, allow_nan=False) + "\n")
            self._stdout.flush()
        self._bar.set_postfix_str(self._postfix(), refresh=False)
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


@dataclass
class _Tally:
    episodes: int = 0          # episodes finished (and stored) by this invocation
    actions: int = 0           # moves executed in them, by either actor
    policy_failures: int = 0


class Scheduler:
    """Feeds tasks to an executor and stores what comes back. References are computed first (each once);
    an episode becomes ready when its reference lands. After a worker death the suspects run one at a
    time, and nothing else runs beside them, until they are cleared or recorded as failed."""

    def __init__(self, prepared: Prepared, store: Store, executor: Executor, progress: _Progress,
                 cache: ReferenceCache | None = None):
        self.prepared, self.store, self.executor, self.progress = prepared, store, executor, progress
        self.cache = cache
        self.tally = _Tally()
        self.references: dict[str, Reference] = {}
        self.waiting: dict[str, list[Job]] = {}
        self.ready: deque[Task] = deque()
        self.suspects: deque[Task] = deque()
        self.deaths: dict[str, int] = {}
        self.isolated: str | None = None      # ident of the task running alone, if any
        self.stop_message: str | None = None

    def run(self, jobs: list[Job]) -> None:
        for job in jobs:
            if job.reference_key in self.references:
                self.ready.append(self._episode_task(job))
                continue
            if job.reference_key not in self.waiting:
                stored = self.store.get_reference(job.reference_key)
                if stored is None and self.cache is not None:
                    stored = self.cache.get(job.reference_key)
                    if stored is not None:
                        self.store.put_reference(job.reference_key, stored)
                if stored is not None:
                    self.references[job.reference_key] = stored
                    self.ready.append(self._episode_task(job))
                    continue
                self.waiting[job.reference_key] = []
                self.ready.append(Task("reference", job.spec, job.reference_key))
            self.waiting[job.reference_key].append(job)
        # Once stopping, only what is already in flight is collected (and stored).
        while (self.stop_message is None and (self.ready or self.suspects)) or self.executor.in_flight():
            self._submit()
            for task, outcome in self.executor.next_done():
                self._handle(task, outcome)

    def _episode_task(self, job: Job) -> Task:
        return Task("episode", job.spec, job.reference_key, self.references[job.reference_key],
                    job.record_path, job.index)

    def _submit(self) -> None:
        if self.isolated is not None:
            return
        if self.suspects:
            # Suspects of a crash run alone, so that a second death has exactly one possible culprit.
            if not self.executor.in_flight():
                task = self.suspects.popleft()
                self.isolated = task.ident
                self.executor.submit(task)
            return
        while self.ready and self.stop_message is None and self.executor.in_flight() < self.executor.capacity:
            self.executor.submit(self.ready.popleft())

    def _handle(self, task: Task, outcome: Any) -> None:
        if self.isolated == task.ident:
            self.isolated = None
        if isinstance(outcome, WorkerDied):
            self.deaths[task.ident] = self.deaths.get(task.ident, 0) + 1
            if self.deaths[task.ident] < 2:
                self.suspects.append(task)
                return
            if task.kind == "reference":
                # The oracle's rollout never calls the policy: this is the machine (memory?), not a result.
                raise RunStopped(f"the worker computing the oracle reference {task.key} died twice; "
                                   f"stopping (finished episodes are kept in {self.store.path})")
            record = failed_record(task.spec, task.reference, self.prepared.custom, "worker",
                                   f"{WORKER_DIED_TWICE} while running this episode", WORKER_DIED_TWICE)
            self._episode_done(record, kind="worker")
            return
        if task.kind == "reference":
            self._reference_done(task, outcome)
        else:
            self._episode_done(outcome, outcome["failure_kind"])

    def _reference_done(self, task: Task, reference: Reference) -> None:
        self.store.put_reference(task.key, reference)
        if self.cache is not None:
            self.cache.put(task.key, reference)
        self.references[task.key] = reference
        # Unlocked episodes go first: results land early, and in-process runs interleave ref/episode.
        self.ready.extendleft(self._episode_task(job) for job in reversed(self.waiting.pop(task.key)))

    def _episode_done(self, record: dict, kind: str | None) -> None:
        particles = record.pop("final_particles")
        self.store.put_episode(record, particles)
        self.tally.episodes += 1
        self.tally.actions += int(record["moves_done"])
        self.progress.episode(record)
        if kind in POLICY_FAILURE_KINDS:
            self.tally.policy_failures += 1
            if self.tally.policy_failures > self.prepared.options.max_failures and self.stop_message is None:
                self.stop_message = (
                    f"stopping: {self.tally.policy_failures} policy/action failures in this run exceed "
                    f"--max-failures {self.prepared.options.max_failures} (last: {record['failure_reason']}); "
                    f"finished episodes are kept in {self.store.path}")
                self.ready.clear()
                self.suspects.clear()


# ---------------------------------------------------------------------------------------------------
# The run, its summary and the printed table
# ---------------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    run_dir: Path
    computed: int              # episodes computed by this invocation
    total: int                 # episodes of the configuration
    summary_path: Path
    summary: dict


def run(options: RunOptions, stdout: TextIO | None = None, stderr: TextIO | None = None) -> RunResult:
    """Runs (or resumes) the evaluation; RunError for bad input, RunStopped past --max-failures."""
    # Resolved per call, not as defaults: pytest and callers swap sys.stdout after import.
    stdout, stderr = stdout or sys.stdout, stderr or sys.stderr
    prepared = prepare(options)
    try:
        store = Store(prepared.run_dir, prepared.config, prepared.versions)
    except ConfigMismatchError as error:
        raise RunError(str(error)) from None
    with store:
        finished = store.finished_keys()
        pending = [job for job in prepared.jobs if episode_key(job.spec) not in finished]
        successes = sum(bool(r["success"]) for r in store.records())
        started_utc = datetime.now(timezone.utc).isoformat(timespec="seconds")
        started = time.perf_counter()
        progress = _Progress(options.output, len(prepared.jobs), len(prepared.jobs) - len(pending), successes,
                             stdout, stderr)
        scheduler = None
        try:
            if pending:
                executor = make_executor(options.executor, options.workers, options.policy, options.checkpoint,
                                         prepared.policy, prepared.custom, options.ray_address,
                                         options.policy_options)
                cache = None
                if options.reference_cache is not None:
                    path = options.reference_cache or prepared.run_dir.parent / REFERENCE_CACHE_FILENAME
                    cache = ReferenceCache(path, simulator_version())
                try:
                    scheduler = Scheduler(prepared, store, executor, progress, cache)
                    scheduler.run(pending)
                finally:
                    executor.close()
                    if cache is not None:
                        cache.close()
        finally:
            progress.close()
            if scheduler is not None and scheduler.tally.episodes:   # also after a crash or Ctrl-C
                store.add_invocation(started_utc, time.perf_counter() - started, scheduler.tally.episodes,
                                     scheduler.tally.actions, options.executor, scheduler.executor.capacity)
        computed = scheduler.tally.episodes if scheduler else 0
        records = list(store.records())
        if scheduler is not None and scheduler.stop_message:
            if len(records) < len(prepared.jobs):   # no summary of a partial run: it could pass for a full one
                raise RunStopped(scheduler.stop_message)
            stderr.write(scheduler.stop_message.replace("stopping: ", "warning: ") + "\n")
        summary, summary_path = _write_summary(prepared, records, store.invocations(), stderr)
    out = stderr if options.output == "jsonl" else stdout   # stdout carries only JSON lines with --jsonl
    out.write(format_results(prepared, records, summary, computed, summary_path) + "\n")
    out.flush()
    return RunResult(prepared.run_dir, computed, len(prepared.jobs), summary_path, summary)


def throughput(invocations: list[dict]) -> dict[str, float]:
    """Over every invocation that computed episodes (a resumed run adds up its parts)."""
    wall = sum(i["wall_s"] for i in invocations)
    minutes = wall / 60.0
    return {"episodes_per_min": sum(i["episodes"] for i in invocations) / minutes if minutes else 0.0,
            "actions_per_min": sum(i["actions"] for i in invocations) / minutes if minutes else 0.0,
            "wall_s": wall}


def scored(records: list[dict]) -> list[dict]:
    """What the summary counts: episodes whose plan gives the policy at least one move (an episode the
    oracle executes alone says nothing about the policy). Failed ones stay in, as non-successes; they are
    counted by failure category (the full reason of each is in the store)."""
    return [{"family": r["family"], "split": r["split"], "success": r["success"],
             "paper_success": r["paper_success"], "iou_success": r["iou_success"],
             "final_error_m": r["final_error_m"], "failure_reason": r["failure_category"]}
            for r in records if r["policy_moves_planned"] > 0]


def _capacity(prepared: Prepared, stderr: TextIO) -> dict | None:
    """Capacity of a torch policy, measured on a real first observation of this run."""
    module = prepared.policy.torch_module()
    if module is None:
        return None
    try:
        return measure_policy_capacity(prepared.policy, prepared.jobs[0].spec, prepared.custom).to_dict()
    except ImportError as error:
        stderr.write(f"capacity not measured: {error}\n")
        return None


def measure_policy_capacity(policy: Any, spec: TaskSpec, custom: tuple[Instruction, ...] | None = None,
                            threads: int | None = None):
    """benchmark.capacity on one `policy.act` call, on the observation after reset of `spec`, captioned
    with the instruction of the first move the policy would execute."""
    from benchmark.capacity import measure_capacity
    from tasks.env import FoldingEnv

    env = FoldingEnv(spec, custom_instructions=custom)
    try:
        observation = env.reset().observation
        instruction = next((p.instruction for p in env.plan if p.actor == "policy"), observation.instruction)
        observation = replace(observation, instruction=instruction)
        privileged_env = env if policy.privileged else None
        return measure_capacity(policy.torch_module(), lambda: policy.act(observation, privileged_env),
                                threads=threads)
    finally:
        env.close()


def _write_summary(prepared: Prepared, records: list[dict], invocations: list[dict], stderr: TextIO) -> tuple[dict, Path]:
    options, policy = prepared.options, prepared.policy
    summary = make_summary(
        policy=options.policy, policy_options=dict(options.policy_options), privileged=bool(policy.privileged),
        checkpoint=options.checkpoint, demos=getattr(policy, "demos", None), mode=options.mode,
        config_hash=prepared.config_hash, versions=prepared.versions, command=options.command,
        episodes=scored(records), capacity=_capacity(prepared, stderr), throughput=throughput(invocations),
        text_encoder=getattr(policy, "text_encoder", None), image_size=getattr(policy, "image_size", SceneConfig().image_size))
    return summary, write_summary(prepared.run_dir, summary)


def custom_line_usage(custom: tuple[Instruction, ...], records: list[dict], instances: int) -> list[str]:
    """How many episodes each line of an instruction file produced; a line that produced none is named."""
    used: dict[tuple[str, str], int] = {}
    for record in records:
        for text in set(record["instructions"]):
            used[(record["family"], text)] = used.get((record["family"], text), 0) + 1
    lines = ["instruction file: episodes per line"]
    unused = 0
    for number, line in enumerate(custom, start=1):
        count = used.get((line.family, line.text), 0)
        unused += count == 0
        lines.append(f"  line {number} ({line.family}/{line.subtask}): {count} episode{'s' * (count != 1)}"
                     f"{'  <- not evaluated' if count == 0 else ''}")
    if unused:
        # plan_episode cycles through a family's covered sub-tasks, then through each one's lines.
        lines_per_subtask = Counter((i.family, i.subtask) for i in custom)
        needed = max(len(custom_subtasks(family, custom)) * count for (family, _), count in lines_per_subtask.items())
        lines.append(f"warning: {unused} line(s) produced no episode; --instances {needed} evaluates every line "
                     f"(now {instances})")
    return lines


def format_results(prepared: Prepared, records: list[dict], summary: dict, computed: int, summary_path: Path) -> str:
    rules = summary["rules"]
    lines = [f"run {prepared.run_dir}: {len(records)}/{len(prepared.jobs)} episodes, {computed} computed now",
             f"success: {rules['success']['name']} ({rules['success']['text']}); paper: {rules['paper']['text']}"]
    iou = f"IoU>{rules['iou']['iou']:g}"
    header = (f"{'family':<10}{'split':<21}{'episodes':>8}{'success':>9}  {'95% CI':<15}{'paper':>8}{iou:>8}"
              f"{'error m':>9}{'failed':>7}")
    lines += [header, "-" * len(header)]
    for row in summary["rows"]:
        low, high = row["ci95"]
        error = "—" if row["mean_error_m"] is None else f"{row['mean_error_m']:.4f}"
        lines.append(f"{row['family']:<10}{row['split']:<21}{row['episodes']:>8}{100 * row['success_rate']:>8.1f}%  "
                     f"[{100 * low:5.1f},{100 * high:5.1f}]  {100 * row['paper_success_rate']:>7.1f}%"
                     f"{100 * row['iou_success_rate']:>7.1f}%{error:>9}"
                     f"{row['failed_episodes']:>7}")
        for reason, count in sorted(row["failure_reasons"].items()):
            lines.append(f"{'':<31}failed: {count} x {reason}")
    if prepared.custom is not None:
        lines += custom_line_usage(prepared.custom, records, prepared.options.instances)
    rate = summary["throughput"]
    lines.append(f"throughput: {rate['episodes_per_min']:.2f} episodes/min, {rate['actions_per_min']:.2f} "
                 f"actions/min, wall {rate['wall_s']:.1f} s")
    lines.append(f"summary: {summary_path}")
    return "\n".join(lines)
