"""`bench validate`: run the probe policies (policies/probes.py) and show that the success rule is valid.

A benchmark's score is only worth something if a near-perfect policy passes and a wrong one fails.
Each probe has a target success rate per (family, split) cell; `bench validate` runs every probe over
the chosen families and splits, in arm mode by default, and writes ``validity.md`` / ``validity.tex``
into the report folder: per probe and cell, the successes under the headline rule and under the paper's
rule, with Wilson 95 % intervals, whether the target is met, and the command and time it took.

The probe runs are ordinary `bench run` folders under ``<runs-root>/validate/`` (resumable), and they
share their oracle references through the runs' reference cache.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from benchmark.report.render import Table, render_latex, render_markdown
from benchmark.report.stats import wilson_interval
from benchmark.report.summary import SummaryError, load_summary
from benchmark.run.options import RunError, RunOptions
from benchmark.run.runner import run


@dataclass(frozen=True)
class Probe:
    policy: str
    options: tuple[tuple[str, str], ...]
    instances: int           # per cell, the protocol
    minimum: float | None    # success rate that every cell must reach ...
    maximum: float | None    # ... or must not exceed (neither: a ceiling that is measured, not judged)

    @property
    def label(self) -> str:
        return self.policy + "".join(f" {k}={v}" for k, v in self.options)

    @property
    def target(self) -> str:
        if self.minimum is None and self.maximum is None:
            return "measured"
        return f">= {100 * self.minimum:g} %" if self.minimum is not None else f"<= {100 * self.maximum:g} %"

    def meets(self, rate: float) -> bool:
        return (self.minimum is None or rate >= self.minimum) and (self.maximum is None or rate <= self.maximum)


PROBES: tuple[Probe, ...] = (
    Probe("noisy-oracle", (("sigma_mm", "1.5"),), 20, 0.95, None),
    Probe("noisy-oracle", (("sigma_mm", "3"),), 50, 0.90, None),
    Probe("noop", (), 20, None, 0.02),
    Probe("skip", (), 20, None, 0.02),
    Probe("mirror", (), 20, None, 0.02),
    Probe("offset", (("offset_mm", "30"), ("direction", "along")), 20, None, 0.10),
    # Ceilings of the learned policies' action spaces: the oracle's action as each can express it.
    Probe("ceiling", (("action_space", "offset"),), 20, 0.98, None),
    Probe("ceiling", (("action_space", "node"), ("nodes", "100")), 20, None, None),
    Probe("ceiling", (("action_space", "patch"),), 20, None, None),
)


@dataclass(frozen=True)
class ValidateOptions:
    families: tuple[str, ...] | None = None
    splits: tuple[str, ...] | None = None
    mode: str = "arm"
    instances: int | None = None        # None: each probe's own count (PROBES)
    workers: int | None = None
    runs_root: str = "runs"
    out: str = "reports"
    command: str = ""
    tables_only: bool = False           # rebuild the tables from finished probe runs, simulate nothing


def validate(options: ValidateOptions, stdout: TextIO) -> tuple[bool, list[Path]]:
    """Runs every probe (resuming finished episodes), writes the validity table; True when all targets hold."""
    results = []
    started = time.perf_counter()
    for probe in PROBES:
        instances = options.instances or probe.instances
        folder = Path(options.runs_root) / "validate" / f"{probe.label.replace(' ', '_').replace('=', '')}-{options.mode}-{instances}"
        if options.tables_only:
            try:
                summary = load_summary(folder)
            except (FileNotFoundError, SummaryError) as error:
                raise RunError(f"--tables-only needs the finished probe run {folder}: {error}") from None
            results.append((probe, summary, folder))
            continue
        run_options = RunOptions(
            policy=probe.policy, policy_options=probe.options, families=options.families, splits=options.splits,
            instances=instances, mode=options.mode, workers=options.workers, out=str(folder), output="quiet",
            command=options.command, runs_root=options.runs_root)
        tic = time.perf_counter()
        result = run(run_options, stdout=_Null(), stderr=_Null())
        stdout.write(f"{probe.label}: {result.total} episodes ({result.computed} computed now, "
                     f"{time.perf_counter() - tic:.0f} s) in {folder}\n")
        results.append((probe, result.summary, folder))
    elapsed = time.perf_counter() - started
    tables, all_met = validity_tables(results, options, elapsed)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "validity.md", out / "validity.tex", out / "validity.json"]
    paths[0].write_text(render_markdown(tables) + f"\nProduced by: `{options.command}`\n", encoding="utf-8")
    paths[1].write_text(render_latex(tables), encoding="utf-8")
    # For `bench report`'s index.html, which shows the validity table beside Tables I-III.
    paths[2].write_text(json.dumps({"command": options.command, "tables": [t.to_dict() for t in tables]}, indent=1)
                        + "\n", encoding="utf-8")
    stdout.write(render_markdown(tables[:1]) + "\n")   # the overview; the cells are in the file
    stdout.write(("all targets met" if all_met else "some targets NOT met") + f"; wrote {paths[0]}, {paths[1]} "
                 f"and {paths[2]} (bench report puts it into index.html)\n")
    return all_met, paths


def validity_tables(results: list[tuple[Probe, dict, Path]], options: ValidateOptions,
                    elapsed_s: float) -> tuple[list[Table], bool]:
    """The validity table (headline rule, target met per cell) and the paper rule's counterpart."""
    header = ["Probe", "Target", "Family", "Split", "Success (headline rule)", "Met", "Paper's rule", "Met"]
    rows, all_met, breaks = [], True, set()
    for probe, summary, _ in results:
        if rows:
            breaks.add(len(rows))
        for row in summary["rows"]:
            met = probe.meets(row["success_rate"])
            paper_met = probe.meets(row["paper_success_rate"])
            all_met &= met
            rows.append([probe.label, probe.target, row["family"], row["split"],
                         _cell(row["successes"], row["episodes"]), _met(probe, met, "NO"),
                         _cell(row["paper_successes"], row["episodes"]), _met(probe, paper_met, "no")])
    rules = results[0][1]["rules"] if results else {}
    wall = sum(summary["throughput"]["wall_s"] for _, summary, _ in results)
    commands = dict.fromkeys(summary["command"] for _, summary, _ in results)
    notes = [
        f"Headline rule `{rules.get('success', {}).get('name', '?')}`: {rules.get('success', {}).get('text', '?')}.",
        f"Paper's rule `{rules.get('paper', {}).get('name', '?')}`: {rules.get('paper', {}).get('text', '?')}.",
        "Cells: success rate (successes/episodes, Wilson 95% CI in %). Probes are checks of the benchmark "
        "(policies/probes.py), not methods; all but noop read the true simulator state.",
        f"Mode {options.mode}; simulation time of the probe runs {wall / 60:.1f} min (sum of their invocations); "
        + ("this command rebuilt the tables from the finished runs." if options.tables_only
           else f"this command {elapsed_s / 60:.1f} min."),
        "Probe runs produced by: " + ", ".join(f"`{command}`" for command in commands) + ".",
        "Runs: " + "; ".join(f"{probe.label} -> `{folder}` (config {summary['config_hash'][:8]})"
                             for probe, summary, folder in results) + ".",
    ]
    table = Table("Validity of the success rule: probe policies against their targets", header, rows, notes,
                  breaks, wide=True)
    return [overview_table(results), table], all_met


def overview_table(results: list[tuple[Probe, dict, Path]]) -> Table:
    """One line per probe: in how many cells each rule meets the target, and the pooled success rate."""
    header = ["Probe", "Target", "Cells meeting it: headline rule", "Paper's rule",
              "All cells pooled: headline rule", "Paper's rule"]
    rows = []
    for probe, summary, _ in results:
        cells = summary["rows"]
        episodes = sum(r["episodes"] for r in cells)
        rows.append([probe.label, probe.target,
                     f"{sum(probe.meets(r['success_rate']) for r in cells)}/{len(cells)}",
                     f"{sum(probe.meets(r['paper_success_rate']) for r in cells)}/{len(cells)}",
                     _cell(sum(r["successes"] for r in cells), episodes),
                     _cell(sum(r["paper_successes"] for r in cells), episodes)])
    return Table("Validity overview: per probe, the cells that meet the target under each rule", header, rows,
                 ["A cell is one (family, split); its target applies to its own success rate (table below)."])


def _met(probe: Probe, met: bool, missed: str) -> str:
    if probe.minimum is None and probe.maximum is None:
        return "-"
    return "yes" if met else missed


def _cell(successes: int, episodes: int) -> str:
    low, high = wilson_interval(successes, episodes)
    return f"{100 * successes / episodes:.1f}% ({successes}/{episodes}, CI {100 * low:.1f}–{100 * high:.1f})"


class _Null:
    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass
