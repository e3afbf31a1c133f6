"""The report's matplotlib figures: success by family and split, latency against FLOPs.

matplotlib (the "report" extra) is imported only when a figure is drawn; figures are bound to the
Agg canvas and never touch pyplot's global state.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from benchmark.report.tables import FAMILY_TITLES, SPLIT_TITLES, Run
from tasks.names import CUSTOM_SPLIT, FAMILY_IDS, SPLITS


def _new_figure(width: float, height: float) -> Any:
    """A figure bound to the Agg canvas, without touching pyplot's global backend state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(figure)
    return figure


def plot_success_by_family(runs: list[Run], path: Path) -> None:
    """One panel per standard split, and one for custom instructions when a run evaluated them."""
    has_custom = any(run.row(family, CUSTOM_SPLIT) for run in runs for family in FAMILY_IDS)
    splits = SPLITS + ((CUSTOM_SPLIT,) if has_custom else ())
    figure = _new_figure(11.0, 3.0 * len(splits))
    axes = figure.subplots(len(splits), 1, sharex=True)
    width = 0.8 / max(len(runs), 1)
    positions = list(range(len(FAMILY_IDS)))
    legend: dict[str, Any] = {}  # label -> first bar container; a run may be absent from some panels
    for axis, split in zip(axes, splits):
        for index, run in enumerate(runs):
            heights, lower, upper, xs = [], [], [], []
            for position, family in zip(positions, FAMILY_IDS):
                row = run.row(family, split)
                if row is None:
                    continue  # not evaluated: no bar rather than a fake zero
                rate = row["success_rate"]
                xs.append(position - 0.4 + width * (index + 0.5))
                heights.append(100.0 * rate)
                # Clamp: validation allows 1e-9 slack and matplotlib rejects negative error bars.
                lower.append(max(0.0, 100.0 * (rate - row["ci95"][0])))
                upper.append(max(0.0, 100.0 * (row["ci95"][1] - rate)))
            if not xs:
                continue
            bars = axis.bar(xs, heights, width=width * 0.95, yerr=[lower, upper], capsize=2, color=f"C{index % 10}")
            legend.setdefault(f"{run.run_id}: {run.label}", bars)
        axis.set_title(SPLIT_TITLES[split])
        axis.set_ylabel("success (%)")
        axis.set_ylim(0, 105)
        axis.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(positions, [FAMILY_TITLES[f] for f in FAMILY_IDS])
    # One legend below the panels, so it never hides a 100% bar.
    figure.legend(list(legend.values()), list(legend), loc="lower center", ncol=min(len(runs), 4), fontsize="small")
    figure.suptitle("Success rate by family and split (error bars: Wilson 95% CI)")
    legend_rows = math.ceil(len(runs) / 4)
    figure.tight_layout(rect=(0.0, 0.03 * legend_rows + 0.01, 1.0, 1.0))
    figure.savefig(path)


def plot_latency_vs_flops(runs: list[Run], path: Path) -> None:
    figure = _new_figure(7.0, 5.0)
    axis = figure.subplots()
    gflops = []
    for run in runs:
        capacity = run.summary["capacity"]
        x = capacity["flops"] / 1e9
        median, p95 = capacity["latency_ms_median"], capacity["latency_ms_p95"]
        gflops.append(x)
        axis.errorbar([x], [median], yerr=[[0.0], [max(0.0, p95 - median)]], fmt="o", capsize=3,
                      label=f"{run.run_id}: {run.label} ({capacity['threads']} thr)")
        axis.annotate(run.run_id, (x, median), textcoords="offset points", xytext=(5, 5), fontsize="small")
    positive = [x for x in gflops if x > 0]
    # Policies span orders of magnitude (CLIPort vs a small ViT); log axes keep them all readable.
    if positive and len(positive) == len(gflops) and max(positive) / min(positive) > 20:
        axis.set_xscale("log")
    else:
        axis.set_xlim(left=0.0)
    axis.set_ylim(bottom=0.0)  # a zero baseline keeps latency ratios honest to the eye
    axis.set_xlabel("GFLOPs per action (FlopCounterMode, 2 FLOPs per MAC)")
    axis.set_ylabel("latency per action (ms): median, bar to p95")
    axis.set_title("Latency vs FLOPs (compare as ratios within one run)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path)
