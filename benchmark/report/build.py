"""`bench report`: paper-style tables, figures, a README and index.html from benchmark run folders.

``bench report RUN_DIR... --out reports/`` loads each run's ``summary.json`` (schema and loading:
benchmark.report.summary) and calls :func:`build_reports`, which writes Tables I-III (benchmark.report.tables,
rendered by benchmark.report.render) as Markdown and LaTeX, the figures (benchmark.report.figures) and a
README.md that says which command and which run folder produced every number, and index.html
(benchmark.report.html: the same tables, the figures, and the episode browser its caller fills). Numbers in the
tables come only from those summaries, or from benchmark.report.paper, which quotes the paper and is
always labelled "paper".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmark.report.figures import plot_latency_vs_flops, plot_success_by_family
from benchmark.report.render import render_latex, render_markdown
from benchmark.report.summary import load_summary
from benchmark.report.tables import (
    NO_VALUE,
    PRIVILEGED_MARK,
    InstructionCounts,
    Run,
    demos_text,
    resolve_instruction_counts,
    rule_notes,
    table_components,
    table_one,
    table_three,
    table_two,
)


def _sources_text(runs: list[Run]) -> str:
    if not runs:
        return "Source run folders: none."
    listed = "; ".join(f"{run.run_id} `{run.path}` (config hash `{run.summary['config_hash']}`)" for run in runs)
    return f"Source run folders: {listed}."


def _runs_section(runs: list[Run]) -> list[str]:
    lines = [
        "## Runs",
        "",
        "| Run | Folder | Policy | Demos | Mode | Checkpoint | Config hash | Episodes/min | Actions/min | Wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        s, t = run.summary, run.summary["throughput"]
        lines.append(
            f"| {run.run_id} | `{run.path}` | {s['policy']} | {demos_text(s['demos'])} | {s['mode']} | "
            f"{NO_VALUE if s['checkpoint'] is None else '`' + s['checkpoint'] + '`'} | `{s['config_hash']}` | "
            f"{t['episodes_per_min']:.2f} | {t['actions_per_min']:.2f} | {t['wall_s']:.1f} |"
        )
    lines.append("")
    for run in runs:
        versions = ", ".join(f"{name} {version}" for name, version in run.summary["versions"].items())
        lines.append(f"- {run.run_id} command: `{run.summary['command']}`; versions: {versions or NO_VALUE}")
    return lines


def _per_run_values(runs: list[Run], key: str) -> list[tuple[Run, Any]]:
    return [(run, run.summary[key]) for run in runs if run.summary.get(key) is not None]


def _image_size_text(value: Any) -> str:
    return f"{value}x{value}" if isinstance(value, int) else f"{value[0]}x{value[1]}"


def _differences_section(runs: list[Run]) -> list[str]:
    mujoco_versions = sorted({run.summary["versions"]["mujoco"] for run in runs if "mujoco" in run.summary["versions"]})
    mujoco_text = f" (MuJoCo {', '.join(mujoco_versions)} as recorded in the summaries)" if mujoco_versions else ""
    lines = [
        "## Differences from the paper",
        "",
        f"- Simulator: MuJoCo flex cloth{mujoco_text} instead of SoftGym on NVIDIA FleX.",
        "- Garments: procedurally generated T-shirt and trousers meshes with randomised proportions instead of "
        "CLOTH3D garments.",
        "- Success rule (Table II): each move the policy executed is scored against the oracle's move from the "
        "very state the policy acted on, over the vertices that move is meant to move, as the summaries record "
        "it (" + "; ".join(rule_notes(runs, "success")) + "); `bench validate` (validity.md) shows it passes "
        "the oracle with 1.5-3 mm of noise and fails doing nothing, skipping a move, the mirrored sub-task and "
        "a fold 3 cm off. The paper's rule (" + "; ".join(rule_notes(runs, "paper")) + ") is Table II-b; its "
        "public code also compares after every step and credits steps executed by the oracle, which inflates "
        "scores. The mask IoU rule, the paper's real-robot metric (" + "; ".join(rule_notes(runs, "iou")) +
        "), is Table II-c.",
        "- Hands: two-handed steps where the paper moves two pickers at once; in arm mode two Kinova Jaco arms.",
    ]
    for key, label, paper, show in (
        ("text_encoder", "Text encoder", "the paper uses a frozen CLIP text encoder; its public code uses RN50", str),
        ("image_size", "Image size", "the paper uses 224x224 top-down depth", _image_size_text),
    ):
        values = _per_run_values(runs, key)
        if values:
            listed = "; ".join(f"{run.run_id} {show(value)}" for run, value in values)
            lines.append(f"- {label}: {listed} ({paper}).")
        else:
            lines.append(f"- {label}: no summary reports one (`{key}`); {paper}.")
    modes = "; ".join(f"{run.run_id} {run.summary['mode']}" for run in runs)
    lines.append(f"- Action mode as recorded by the harness: {modes}.")
    lines.append(
        "- Model capacity: FLOPs counted with FlopCounterMode (2 FLOPs per MAC) and shown beside MACs, while the "
        "paper's Table III mixes MAC and FLOP conventions; latencies come from this machine, not the paper's."
    )
    return lines


def _label_runs(runs: list[Run]) -> None:
    """Legend labels 'policy (N demos)'; add the folder name where two runs would look the same."""
    for run in runs:
        run.label = run.policy if run.demos is None else f"{run.policy} ({run.demos} demos)"
        if run.summary.get("privileged"):
            run.label += f" {PRIVILEGED_MARK}"
    labels = [run.label for run in runs]
    for run in runs:
        if labels.count(run.label) > 1:
            run.label = f"{run.label} [{run.path.name}]"


def build_reports(
    run_dirs: list[Path],
    out_dir: Path,
    command: str,
    *,
    instruction_counts: InstructionCounts | None = None,
    episodes=None,
) -> list[Path]:
    """Write Tables I-III (Markdown + LaTeX), figures and README.md into ``out_dir``.

    ``run_dirs`` are run folders holding ``summary.json`` (loaded and validated; a broken file
    raises :class:`SummaryError` naming the file and key). ``command`` is the command line that
    invoked the report; it is printed under each table. ``instruction_counts`` (a mapping
    ``family -> split -> int`` or a callable returning one) supplies Table I; by default the
    counts come from ``tasks.instructions.instruction_set``.

    ``episodes(runs, out_dir) -> (entries, bytes of pictures)`` fills index.html's episode browser; the
    report itself reads only summaries, so the caller that may read run stores passes it
    (`bench report` passes benchmark.episodes.browser_episodes); without it the page has no episodes.

    Returns the written paths (tables, figures, README.md, then index.html).
    """
    if not run_dirs:
        raise ValueError("build_reports needs at least one run folder")
    runs = [Run(f"R{index}", Path(path), load_summary(path)) for index, path in enumerate(run_dirs, start=1)]
    _label_runs(runs)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def write(name: str, text: str) -> Path:
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
        return path

    counts, counts_source = resolve_instruction_counts(instruction_counts)
    table_sets = {
        "table1": [table_one(counts, counts_source)],
        "table2": table_two(runs),
        "table3": table_three(runs),
        "components": table_components(runs),
    }
    markdown: dict[str, str] = {}
    for name, tables in table_sets.items():
        markdown[name] = render_markdown(tables)
        write(f"{name}.md", markdown[name])
        write(f"{name}.tex", render_latex(tables))

    capacity_runs = [run for run in runs if run.summary["capacity"] is not None]
    figure_lines: list[str] = ["## Figures", ""]
    try:
        import matplotlib  # noqa: F401  (optional dependency: the "report" extra)
    except ImportError:
        figure_lines.append("Figures skipped: matplotlib is not installed (`pip install matplotlib`).")
    else:
        success_path = out_dir / "success_by_family.png"
        plot_success_by_family(runs, success_path)
        written.append(success_path)
        figure_lines += [
            "![Success rate by family and split](success_by_family.png)",
            "",
            f"`success_by_family.png`: {_sources_text(runs)}",
            "",
        ]
        if capacity_runs:
            latency_path = out_dir / "latency_vs_flops.png"
            plot_latency_vs_flops(capacity_runs, latency_path)
            written.append(latency_path)
            figure_lines += [
                "![Latency vs FLOPs](latency_vs_flops.png)",
                "",
                f"`latency_vs_flops.png`: {_sources_text(capacity_runs)}",
            ]
        else:
            figure_lines.append("`latency_vs_flops.png` skipped: no run in this report measured capacity.")

    produced = f"Produced by: `{command}`"
    readme = [
        "# langfold benchmark report",
        "",
        produced,
        "",
        "## How to read these tables",
        "",
        "- `index.html` (open it in a browser) holds everything below plus every episode of every run: filter "
        "them by policy, family, split, outcome and failure, open one to see its moves as depth images beside "
        "the oracle's move from the same state.",
        "- Table II is laid out as the paper's: a block per split, a row per run (policy, demonstrations, mode), "
        "a column per family, success in percent under the headline rule; n, the episodes per cell, is in the "
        "column head. A \"paper:\" row follows ours only where the paper has a number for that method and "
        "demonstration count (SoftGym, its own rule: context, not like for like).",
        "- Table II-i gives each cell's successes/episodes and Wilson 95% interval; II-b and II-c the same cells "
        "under the paper's final-state rule and the mask-IoU rule; II-d errors and failed episodes; II-t the policy's "
        "moves by the sentence structure of their instruction. Table I "
        "counts instructions, Table III capacity per action; Learned components the success classifier's "
        "accuracy and the edge GNN's precision and recall on held-out demonstrations.",
        "",
        *_runs_section(runs),
        "",
        "## Table I",
        "",
        markdown["table1"],
        produced,
        "",
        f"Source of our counts: {counts_source}. No run folder is involved.",
        "",
        "## Table II",
        "",
        markdown["table2"],
        produced,
        "",
        _sources_text([run for run in runs if run.summary["rows"]]),
        "",
        "## Table III",
        "",
        markdown["table3"],
        produced,
        "",
        _sources_text(capacity_runs),
        "",
        "## Learned components",
        "",
        markdown["components"],
        produced,
        "",
        _sources_text([run for run in runs if run.summary.get("success_classifier") or run.summary.get("edge_gnn")]),
        "",
        *figure_lines,
        "",
        *_differences_section(runs),
        "",
    ]
    write("README.md", "\n".join(readme))
    written.append(_write_html(runs, out_dir, command, table_sets, written, episodes))
    return written


def _write_html(runs: list[Run], out_dir: Path, command: str, table_sets: dict, written: list[Path],
                episodes) -> Path:
    import json

    from benchmark.report.html import write_index
    from benchmark.report.render import Table

    sections = [("Table I", table_sets["table1"]), ("Table II", table_sets["table2"]), ("Table III", table_sets["table3"]),
                ("Learned components", table_sets["components"])]
    validity = out_dir / "validity.json"
    if validity.is_file():   # written by `bench validate` into the same folder
        sections.append(("Validity", [Table.from_dict(t) for t in json.loads(validity.read_text())["tables"]]))
    figures = [p.name for p in written if p.suffix == ".png" and p.parent == out_dir]
    entries, weight = episodes(runs, out_dir) if episodes is not None else ([], 0)
    return write_index(out_dir, command, sections, figures, entries, weight)
