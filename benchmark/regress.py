"""`bench regress`: CI's guard on the numbers. A fixed set of episodes is run for the oracle, every probe
of `bench validate` and every policy that ships a checkpoint, and compared with the committed baseline
in ``reports/regression/`` (one sorted CSV per policy, one line per episode, plus ``baseline.json``:
the CPU, the versions and the checkpoint each baseline was made with).

The simulator repeats bit for bit on one kind of CPU, so on the baseline's CPU an episode's success
must match exactly and its errors within ``TOLERANCE_MM``; on another kind of CPU the differences are
printed as expected, not failed. A policy whose checkpoint changed, or that has no baseline yet (a
checkpoint that just landed), fails with the command that makes its baseline: no code names the
learned policies, the registry's packaged checkpoints do.

The episodes (``SUITE``) were chosen for coverage (tests/test_regress.py checks it): every sub-task of
every family is executed by the policy at least once, one- and two-handed steps, every split, both
modes (arm: all splits; picker: the seen split), and a custom instruction file.
"""
from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TextIO

from benchmark.run.options import RunError, RunOptions
from benchmark.run.provenance import file_entry, package_versions
from benchmark.run.runner import run
from benchmark.run.store import read_finished
from benchmark.validate import PROBES
from policies.shared.hardware import same_cpu_kind

BASELINE_DIR = Path(__file__).resolve().parent.parent / "reports" / "regression"
TOLERANCE_MM = 0.001         # errors agree to 1 micrometre on one kind of CPU (they repeat bit for bit)
COLUMNS = ("case", "family", "split", "instance", "success", "paper_success", "final_error_mm",
           "move_errors_mm", "failure")


@dataclass(frozen=True)
class Case:
    """One `bench run` of the suite: a mode and its episodes, or a custom instruction file."""
    name: str
    mode: str
    episodes: tuple[tuple[str, str, int], ...] | None = None
    instructions: str | None = None      # a file under BASELINE_DIR, one instance per family


_ARM_EPISODES = (
    ("corner", "seen", 0), ("corner", "unseen-instructions", 1), ("corner", "unseen-tasks", 0),
    # the triangle's six seen corner pairs, then both unseen ones
    ("triangle", "seen", 0), ("triangle", "unseen-instructions", 1), ("triangle", "seen", 2),
    ("triangle", "unseen-instructions", 4), ("triangle", "seen", 6), ("triangle", "unseen-instructions", 8),
    ("triangle", "seen", 26), ("triangle", "unseen-tasks", 0), ("triangle", "unseen-tasks", 2),
    ("half", "seen", 0), ("half", "unseen-instructions", 1), ("half", "seen", 2), ("half", "unseen-tasks", 0),
    ("tshirt", "seen", 0), ("tshirt", "unseen-instructions", 1), ("tshirt", "unseen-tasks", 0),
    ("trousers", "seen", 0), ("trousers", "unseen-instructions", 1), ("trousers", "unseen-tasks", 0),
)
SUITE: tuple[Case, ...] = (
    Case("arm", "arm", _ARM_EPISODES),
    Case("picker", "picker", tuple((f, "seen", 3) for f in ("corner", "triangle", "half", "tshirt", "trousers"))),
    Case("custom", "arm", instructions="instructions.jsonl"),
)


@dataclass(frozen=True)
class SuitePolicy:
    policy: str
    options: tuple[tuple[str, str], ...] = ()
    checkpoint: str | None = None

    @property
    def label(self) -> str:
        return self.policy + "".join(f" {k}={v}" for k, v in self.options)

    @property
    def slug(self) -> str:
        return self.policy + "".join(f"_{k}-{v}" for k, v in self.options)


def suite_policies() -> list[SuitePolicy]:
    """The oracle, every probe of `bench validate`, and every registered policy with a packaged checkpoint."""
    from policies.registry import (
        PolicyLoadError,
        available,
        packaged_checkpoint,
        resolve,
    )

    out = [SuitePolicy("oracle")] + [SuitePolicy(p.policy, p.options) for p in PROBES]
    for name in available():
        try:
            if getattr(resolve(name), "needs_checkpoint", False):
                out.append(SuitePolicy(name, checkpoint=packaged_checkpoint(name)))
        except PolicyLoadError:
            continue   # no packaged checkpoint (or not importable here): nothing to guard yet
    return out


def select(policies: list[SuitePolicy], wanted: tuple[str, ...] | None) -> list[SuitePolicy]:
    """Those named by label or by policy name (a probe's name selects all its variants)."""
    if not wanted:
        return policies
    chosen = [p for p in policies if p.label in wanted or p.policy in wanted]
    unknown = [w for w in wanted if not any(w in (p.label, p.policy) for p in policies)]
    if unknown:
        raise RunError(f"unknown suite policy {', '.join(map(repr, unknown))}; accepted: "
                       f"{', '.join(dict.fromkeys([p.policy for p in policies] + [p.label for p in policies]))}")
    return chosen


# -- running ---------------------------------------------------------------------------------------------
def _row(case: str, record: dict) -> dict[str, str]:
    moves = [m.get("moved_error_m") for m in record["move_scores"]]
    mm = lambda x: "" if x is None else f"{1000.0 * x:.4f}"
    return {"case": case, "family": record["family"], "split": record["split"], "instance": str(record["instance"]),
            "success": str(int(record["success"])), "paper_success": str(int(record["paper_success"])),
            "final_error_mm": mm(record["final_error_m"]), "move_errors_mm": " ".join(mm(x) for x in moves),
            "failure": record["failure_category"] or ""}


def run_suite(policy: SuitePolicy, runs_root: str, workers: int | None, record: bool = False,
              command: str = "", suite: tuple[Case, ...] = SUITE) -> list[dict[str, str]]:
    """Every episode of the suite for one policy (resumable: ordinary run folders under `runs_root`)."""
    rows = []
    for case in suite:
        instructions = None if case.instructions is None else str(BASELINE_DIR / case.instructions)
        options = RunOptions(policy=policy.policy, checkpoint=policy.checkpoint, policy_options=policy.options,
                             mode=case.mode, episodes=case.episodes, instructions=instructions,
                             instances=1, workers=workers, output="quiet", runs_root=runs_root,
                             record=1000 if record else 0, command=command,
                             reference_cache=str(Path(runs_root) / "references.sqlite"))
        result = run(options, stdout=io.StringIO())
        rows += [_row(case.name, record) for record, _ in read_finished(result.run_dir)]
    return sorted(rows, key=_key)


def _key(row: dict[str, str]) -> tuple:
    return row["case"], row["family"], row["split"], int(row["instance"])


# -- the baseline ----------------------------------------------------------------------------------------
def write_baseline(policy: SuitePolicy, rows: list[dict[str, str]], directory: Path, command: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{policy.slug}.csv"
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    index_path = directory / "baseline.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {}
    versions = package_versions()
    index[policy.label] = {
        "file": path.name, "episodes": len(rows), "cpu": versions["cpu"],
        "versions": {k: v for k, v in versions.items() if k not in ("cpu", "git_commit")},
        "checkpoint_sha256": None if policy.checkpoint is None else file_entry(policy.checkpoint)["sha256"],
        "made_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "command": command}
    index_path.write_text(json.dumps(dict(sorted(index.items())), indent=1) + "\n")
    return path


def read_baseline(policy: SuitePolicy, directory: Path) -> tuple[dict | None, list[dict[str, str]]]:
    index_path = directory / "baseline.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {}
    entry = index.get(policy.label)
    if entry is None or not (directory / entry["file"]).exists():
        return None, []
    with (directory / entry["file"]).open(newline="") as handle:
        return entry, list(csv.DictReader(handle))


@dataclass(frozen=True)
class Moved:
    policy: str
    episode: str                 # "arm corner/seen/0"
    what: str                    # "success", "final error", "move errors", "failure", "missing", "new"
    before: str
    after: str


def _numbers(text: str) -> list[float]:
    return [float(x) for x in text.split()]


def compare(label: str, baseline: list[dict[str, str]], rows: list[dict[str, str]],
            tolerance_mm: float = TOLERANCE_MM) -> list[Moved]:
    """Every way the new rows differ from the baseline, episode by episode."""
    old = {_key(r): r for r in baseline}
    new = {_key(r): r for r in rows}
    out: list[Moved] = []
    for key in sorted(set(old) | set(new)):
        name = f"{key[0]} {key[1]}/{key[2]}/{key[3]}"
        if key not in new:
            out.append(Moved(label, name, "missing", "in baseline", "not run"))
            continue
        if key not in old:
            out.append(Moved(label, name, "new", "not in baseline", "run"))
            continue
        a, b = old[key], new[key]
        for field, what in (("success", "success"), ("paper_success", "paper success"), ("failure", "failure")):
            if a[field] != b[field]:
                out.append(Moved(label, name, what, a[field] or "-", b[field] or "-"))
        for field, what in (("final_error_mm", "final error (mm)"), ("move_errors_mm", "move errors (mm)")):
            x, y = _numbers(a[field]), _numbers(b[field])
            if len(x) != len(y) or any(abs(p - q) > tolerance_mm for p, q in zip(x, y)):
                out.append(Moved(label, name, what, a[field] or "-", b[field] or "-"))
    return out


def format_moved(moved: list[Moved]) -> str:
    rows = [("policy", "episode", "what", "baseline", "now")] + [(m.policy, m.episode, m.what, m.before, m.after)
                                                                  for m in moved]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)


def _advice(policy: SuitePolicy, moved: list[Moved], suite: tuple[Case, ...]) -> str:
    quoted = f"'{policy.label}'" if " " in policy.label else policy.label
    lines = []
    for m in moved[:3]:
        case, cell = m.episode.split(" ")
        family, split, instance = cell.split("/")
        if case != "custom":
            mode = next(c.mode for c in suite if c.name == case)
            lines.append(f"  the oracle's fold of {m.episode}: bench show --family {family} --split {split} "
                         f"--instance {instance} --mode {mode} --out {family}-{split}-{instance}-oracle.gif")
    lines.append(f"  this code's episodes of {policy.label} as GIFs: bench regress --policies {quoted} --record "
                 f"(written to runs/regress-record/*/videos/)")
    lines.append(f"  if the change is intended, re-baseline: bench regress --update --policies {quoted}")
    return "\n".join(dict.fromkeys(lines))


# -- the command -------------------------------------------------------------------------------------------
def regress(wanted: tuple[str, ...] | None = None, update: bool = False, workers: int | None = None,
            runs_root: str = "runs/regress", record: bool = False, baseline_dir: Path = BASELINE_DIR,
            command: str = "", stdout: TextIO | None = None, policies: list[SuitePolicy] | None = None,
            suite: tuple[Case, ...] = SUITE) -> int:
    """Runs the suite; with `update` writes the baselines, else compares. 0: nothing moved (or only on
    another kind of CPU), 1: a regression (or a baseline to make)."""
    import sys

    stdout = stdout or sys.stdout
    chosen = select(policies if policies is not None else suite_policies(), wanted)
    cpu = package_versions()["cpu"]
    if record:
        runs_root = runs_root.rstrip("/") + "-record"
    failed, started = [], time.perf_counter()
    for policy in chosen:
        began = time.perf_counter()
        rows = run_suite(policy, runs_root, workers, record, command, suite)
        took = time.perf_counter() - began
        if update:
            path = write_baseline(policy, rows, baseline_dir, command)
            stdout.write(f"{policy.label}: {len(rows)} episodes, {sum(r['success'] == '1' for r in rows)} successes "
                         f"({took:.0f} s) -> baseline {path}\n")
            continue
        entry, baseline = read_baseline(policy, baseline_dir)
        if entry is None:
            failed.append(policy.label)
            stdout.write(f"{policy.label}: NO BASELINE ({len(rows)} episodes run, {took:.0f} s); make it with: "
                         f"bench regress --update --policies '{policy.label}'\n")
            continue
        sha = None if policy.checkpoint is None else file_entry(policy.checkpoint)["sha256"]
        if sha != entry.get("checkpoint_sha256"):
            failed.append(policy.label)
            stdout.write(f"{policy.label}: the checkpoint changed ({str(entry.get('checkpoint_sha256'))[:12]} -> "
                         f"{str(sha)[:12]}): re-baseline with bench regress --update --policies '{policy.label}'\n")
            continue
        moved = compare(policy.label, baseline, rows)
        if not moved:
            stdout.write(f"{policy.label}: {len(rows)} episodes as in the baseline ({took:.0f} s)\n")
        elif not same_cpu_kind(entry["cpu"], cpu):
            stdout.write(f"{policy.label}: {len(moved)} differences, expected: the baseline was made on "
                         f"{entry['cpu']!r}, this is {cpu!r} (results repeat bit for bit on one kind of CPU "
                         f"only); not failed\n{format_moved(moved)}\n")
        else:
            failed.append(policy.label)
            stdout.write(f"{policy.label}: REGRESSION, {len(moved)} differences from the baseline "
                         f"({baseline_dir / entry['file']}, made on this kind of CPU):\n{format_moved(moved)}\n"
                         f"{_advice(policy, moved, suite)}\n")
    total = time.perf_counter() - started
    if update:
        stdout.write(f"bench regress: {len(chosen)} baselines written in {total:.0f} s to {baseline_dir} "
                     f"(review them with git diff {baseline_dir})\n")
        return 0
    verdict = "FAILED for " + ", ".join(failed) if failed else "passed"
    stdout.write(f"bench regress: {verdict} ({len(chosen)} policies, {total:.0f} s; runs in {runs_root})\n")
    return 1 if failed else 0
