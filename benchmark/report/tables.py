"""Paper-style Tables I-III as :class:`benchmark.render.Table` objects, built from loaded run summaries.

Table I counts instructions per family and split; Table II (with II-b and II-c) reports success per
family and split; Table III reports model capacity. Our numbers come only from the summaries (see
benchmark.report.summary); columns marked "paper" quote benchmark.paper.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Union

from benchmark.report.paper import PAPER_DEMOS, PAPER_TABLE_I, PAPER_TABLE_III, POLICY_TO_PAPER_METHOD, paper_success
from benchmark.report.render import Table
from benchmark.report.stats import wilson_interval
from benchmark.report.summary import is_int
from tasks.names import CUSTOM_SPLIT, EPISODE_SPLITS, FAMILY_IDS, SPLITS

FAMILY_TITLES = {
    "corner": "corner",
    "triangle": "triangle",
    "half": "half",
    "tshirt": "T-shirt",
    "trousers": "trousers",
}
SPLIT_TITLES = {
    "seen": "seen instructions",
    "unseen-instructions": "unseen instructions",
    "unseen-tasks": "unseen tasks",
    CUSTOM_SPLIT: "custom instructions",
}

NO_VALUE = "—"  # printed for cells with no data; never a number we did not measure
NOT_RUN = "not run"  # a configuration the paper reports that no run here has evaluated yet
PRIVILEGED_MARK = "†"

InstructionCounts = Union[Mapping[str, Mapping[str, int]], Callable[[], Mapping[str, Mapping[str, int]]]]


@dataclass
class Run:
    """One loaded run folder and the short id (R1, R2, ...) the tables use for it."""

    run_id: str
    path: Path
    summary: dict
    label: str = ""

    @property
    def policy(self) -> str:
        return self.summary["policy"]

    @property
    def demos(self) -> int | None:
        return self.summary["demos"]

    def row(self, family: str, split: str) -> dict | None:
        for row in self.summary["rows"]:
            if row["family"] == family and row["split"] == split:
                return row
        return None


def _pct(fraction: float) -> str:
    return f"{100.0 * fraction:.1f}"


def demos_text(demos: int | None) -> str:
    return NO_VALUE if demos is None else str(demos)


def resolve_instruction_counts(
    instruction_counts: InstructionCounts | None,
) -> tuple[dict[str, dict[str, int]] | None, str]:
    """Our instruction counts and a sentence on where they came from (None when unavailable)."""
    if instruction_counts is not None:
        counts = instruction_counts() if callable(instruction_counts) else instruction_counts
        source = "the instruction counts passed to build_reports"
    else:
        from tasks.instructions import instruction_set   # imported here: it builds the phrasings on first use

        counts = {family: {split: len(instruction_set(family, split)) for split in SPLITS} for family in FAMILY_IDS}
        source = "`len(tasks.instructions.instruction_set(family, split))`"
    for family, by_split in counts.items():
        for split, n in by_split.items():
            if not is_int(n) or n < 0:
                raise ValueError(f"instruction count for {family}/{split} must be an integer >= 0, got {n!r}")
    return {family: dict(by_split) for family, by_split in counts.items()}, source


def table_one(counts: dict[str, dict[str, int]] | None, source: str) -> Table:
    header = ["Family"] + [SPLIT_TITLES[s] for s in SPLITS] + [f"paper: {SPLIT_TITLES[s]}" for s in SPLITS]
    rows = []
    totals: dict[str, int | None] = dict.fromkeys(SPLITS, 0)
    for family in FAMILY_IDS:
        ours = []
        for split in SPLITS:
            value = (counts or {}).get(family, {}).get(split)
            ours.append(NO_VALUE if value is None else str(value))
            totals[split] = None if value is None or totals[split] is None else totals[split] + value
        paper = [str(PAPER_TABLE_I[family][split]) for split in SPLITS]
        rows.append([FAMILY_TITLES[family]] + ours + paper)
    our_totals = [NO_VALUE if totals[s] is None else str(totals[s]) for s in SPLITS]
    paper_totals = [str(sum(PAPER_TABLE_I[f][s] for f in FAMILY_IDS)) for s in SPLITS]
    rows.append(["Total"] + our_totals + paper_totals)
    return Table(
        title="Table I: number of instructions per family and split",
        header=header,
        rows=rows,
        notes=[f"Our counts: {source}.", "Columns marked \"paper\" quote the paper's Table I."],
        rule_before={len(FAMILY_IDS)},
    )


def _runs_in_split(runs: list[Run], split: str) -> list[Run]:
    return [run for run in runs if any(run.row(family, split) for family in FAMILY_IDS)]


def _policy_text(run: Run) -> str:
    """The policy's name, its options, and a dagger when it read the true simulator state."""
    options = "".join(f" {k}={v}" for k, v in run.summary.get("policy_options", {}).items())
    return f"{run.policy}{options}{PRIVILEGED_MARK if run.summary.get('privileged') else ''}"


def rule_notes(runs: list[Run], key: str) -> list[str]:
    """The text of rule `key` ("success", "paper", "iou") as the summaries record it, one line per variant."""
    texts: dict[str, list[str]] = {}
    for run in runs:
        rule = run.summary["rules"][key]
        texts.setdefault(f"`{rule['name']}`: {rule['text']}", []).append(run.run_id)
    if len(texts) == 1:
        return [next(iter(texts))]
    return [f"{text} ({', '.join(ids)})" for text, ids in texts.items()]


def rule_threshold(runs: list[Run], key: str, field: str) -> float | None:
    """A threshold of rule `key` as the summaries record it, when every run used the same value."""
    values = {run.summary["rules"][key].get(field) for run in runs}
    return values.pop() if len(values) == 1 else None


def _method_cells(run: Run) -> list[str]:
    return [f"{_policy_text(run)} [{run.run_id}]", demos_text(run.demos), run.summary["mode"]]


def _episode_counts(runs: list[Run], split: str) -> tuple[str, dict[str, int]]:
    """Where a block prints n: "head" (one n everywhere: in the column heads), "row" (one n per run: a
    column of its own) or "cell"; and the n of each family column when it is "head"."""
    per_run = [{row["episodes"] for f in FAMILY_IDS if (row := run.row(f, split)) is not None} for run in runs]
    every = set().union(*per_run) if per_run else set()
    if len(every) == 1:
        n = every.pop()
        return "head", {f: n for f in FAMILY_IDS}
    return ("row" if all(len(ns) == 1 for ns in per_run) else "cell"), {}


def _split_table(runs: list[Run], split: str, title: str, successes: str, rate: str, ci: str,
                 with_paper: bool) -> Table:
    """One split as the paper prints it: a row per run (policy, demos, mode), a column per family, success
    in percent; the interval of each cell rides along as its hover text (HTML) and in Table II-i; with
    `with_paper`, the paper's row for the same method and demos follows ours (once) where it has one."""
    split_runs = _runs_in_split(runs, split)
    where, head_n = _episode_counts(split_runs, split)
    header = ["Method", "Demos", "Mode"] + (["n"] if where == "row" else [])
    header += [f"{FAMILY_TITLES[f]} (n={head_n[f]})" if where == "head" else FAMILY_TITLES[f] for f in FAMILY_IDS]
    rows, hover, quoted = [], [], set()
    for run in split_runs:
        cells = _method_cells(run)
        if where == "row":
            cells.append(str(next(r["episodes"] for f in FAMILY_IDS if (r := run.row(f, split)) is not None)))
        tips = [""] * len(cells)
        for family in FAMILY_IDS:
            row = run.row(family, split)
            if row is None:
                cells.append(NO_VALUE)
                tips.append("")
                continue
            n = f" (n={row['episodes']})" if where == "cell" else ""
            cells.append(f"{_pct(row[rate])}{n}")
            tips.append(f"{row[successes]}/{row['episodes']}, Wilson 95% CI {_pct(row[ci][0])}–{_pct(row[ci][1])}")
        rows.append(cells)
        hover.append(tips)
        paper = _paper_row(run.policy, run.demos, split, where == "row")
        if with_paper and paper is not None and (run.policy, run.demos) not in quoted:
            quoted.add((run.policy, run.demos))
            rows.append(paper)
            hover.append([""] * len(rows[-1]))
    if with_paper:
        for cells in _not_run_rows(split_runs, split, where == "row"):
            rows.append(cells)
            hover.append([""] * len(cells))
    return Table(f"{title} ({SPLIT_TITLES[split]}), %", header, rows, hover=hover)


def _not_run_rows(split_runs: list[Run], split: str, n_column: bool) -> list[list[str]]:
    """For each evaluated policy that the paper also trained with a demonstration count no run here used
    (its 1,000-demonstration column, so far), a row saying so, then the paper's row: the gap is shown,
    never filled."""
    rows = []
    for policy in dict.fromkeys(run.policy for run in split_runs if run.policy in POLICY_TO_PAPER_METHOD):
        for demos in PAPER_DEMOS:
            paper = _paper_row(policy, demos, split, n_column)
            if paper is None or any(r.policy == policy and r.demos == demos for r in split_runs):
                continue
            rows.append([policy, demos_text(demos), NO_VALUE] + ([NO_VALUE] if n_column else [])
                        + [NOT_RUN] * len(FAMILY_IDS))
            rows.append(paper)
    return rows


def _paper_row(policy: str, demos: int | None, split: str, n_column: bool) -> list[str] | None:
    """The paper's Table II row for the method `policy` maps to, trained on `demos`; None if it has none."""
    paper = [paper_success(policy, demos, split, f) for f in FAMILY_IDS]
    if all(p is None for p in paper):
        return None
    return ([f"paper: {POLICY_TO_PAPER_METHOD[policy]}", demos_text(demos), "SoftGym"] + ([NO_VALUE] if n_column else [])
            + [NO_VALUE if p is None else f"{p:.1f}" for p in paper])


def _cells_by_split(runs: list[Run], cell) -> tuple[list[list[str]], set[int]]:
    """Rows (split, method, one cell per family from `cell(row)`) for every run of every split, and the
    row indices that start a new split."""
    rows, breaks = [], set()
    for split in EPISODE_SPLITS:
        split_runs = _runs_in_split(runs, split)
        if split_runs and rows:
            breaks.add(len(rows))
        for run in split_runs:
            rows.append([SPLIT_TITLES[split]] + _method_cells(run)[:1] +
                        [NO_VALUE if (row := run.row(f, split)) is None else cell(row) for f in FAMILY_IDS])
    return rows, breaks


def _interval_table(runs: list[Run]) -> Table:
    rows, breaks = _cells_by_split(
        runs, lambda row: f"{row['successes']}/{row['episodes']}: {_pct(row['ci95'][0])}–{_pct(row['ci95'][1])}")
    return Table("Table II-i: successes / episodes and Wilson 95% intervals (%) of Table II",
                 ["Split", "Method"] + [FAMILY_TITLES[f] for f in FAMILY_IDS], rows,
                 ["Headline rule, as Table II."], breaks)


def table_two(runs: list[Run]) -> list[Table]:
    """Table II as the paper prints it (one block per split, success in percent, the paper's row beside
    ours), its intervals, and the same layout under the paper's rule and the IoU rule; errors and failures."""
    main_notes = [
        *(f"Success (headline rule) {text}." for text in rule_notes(runs, "success")),
        "Episodes count when their plan gives the policy at least one move; failed episodes are non-successes. "
        "n: episodes per cell (in the column head when every row has the same n). Intervals: Table II-i, "
        "or hover over a cell in index.html.",
        "\"paper:\" rows quote the paper's Table II for the mapped method (ours → Ours (full method), "
        "ours-nograph → Ours (w/o graph), cliport → CLIPort, foldsformer → Foldsformer) trained with the same "
        "number of demonstrations, in SoftGym/FleX under the paper's final-state rule: context, not a "
        "like-for-like comparison (see Table II-b and \"Differences from the paper\").",
        f"{PRIVILEGED_MARK} the policy read the true simulator state (the oracle, the probe policies): "
        "a check of the benchmark, not a method.",
    ]
    if any(run.policy in POLICY_TO_PAPER_METHOD for run in runs):
        main_notes.append(f"\"{NOT_RUN}\": the paper trained that method with that many demonstrations per family "
                          "and no run given to this report did (the paper's row follows it).")
    if _runs_in_split(runs, CUSTOM_SPLIT):
        main_notes.append("Custom instructions: the phrasings of an instruction file given to "
                          "`bench run --instructions FILE`; the paper has no such split.")
    splits = [split for split in EPISODE_SPLITS if _runs_in_split(runs, split)]
    main = [_split_table(runs, split, "Table II: success rate", "successes", "success_rate", "ci95", True)
            for split in splits]
    if main:
        main[-1].notes = main_notes
    paper_rule = [_split_table(runs, split, "Table II-b: success under the paper's rule", "paper_successes",
                               "paper_success_rate", "paper_ci95", False) for split in splits]
    if paper_rule:
        paper_rule[-1].notes = [*(f"The paper's rule {text}." for text in rule_notes(runs, "paper")),
                                "`bench validate` (reports/validity.md) shows why it is not the headline rule: it "
                                "rejects the oracle with millimetres of noise and passes policies that fold nothing "
                                "or the wrong corner."]
    iou_threshold = rule_threshold(runs, "iou", "iou")
    iou_title = "mask IoU" + ("" if iou_threshold is None else f" > {iou_threshold:g}")
    iou = [_split_table(runs, split, f"Table II-c: {iou_title} against the oracle rollout", "iou_successes",
                        "iou_success_rate", "iou_ci95", False) for split in splits]
    if iou:
        iou[-1].notes = [*(f"IoU rule {text}." for text in rule_notes(runs, "iou")),
                         "The paper uses this metric only on the real robot."]
    return [*main, _interval_table(runs), *paper_rule, *iou, _error_table(runs), *_template_table(runs)]


TEMPLATE_SPLITS = ("seen", "unseen-instructions")


def _template_table(runs: list[Run]) -> list[Table]:
    """Moves passing the headline rule per sentence structure of the instruction, for the runs whose
    summary counts them: where a policy has learned the words and where only the seen templates."""
    from tasks.instructions import templates

    counted = [run for run in runs if run.summary.get("templates")]
    if not counted:
        return []
    by_run = {run.run_id: {(r["family"], r["split"], r["template"]): r for r in run.summary["templates"]}
              for run in counted}
    rows, hover, breaks = [], [], set()
    for split in TEMPLATE_SPLITS:
        if rows:
            breaks.add(len(rows))
        for family in FAMILY_IDS:
            for template in templates(family, split):
                found = [by_run[run.run_id].get((family, split, template)) for run in counted]
                if all(r is None for r in found):
                    continue
                rows.append([SPLIT_TITLES[split], FAMILY_TITLES[family], template] +
                            [NO_VALUE if r is None else f"{_pct(r['pass_rate'])} ({r['passed']}/{r['moves']})"
                             for r in found])
                hover.append(["", "", ""] + ["" if r is None else
                                             f"Wilson 95% CI {_pct(r['ci95'][0])}–{_pct(r['ci95'][1])}" for r in found])
    notes = [
        "Policy moves that pass the headline rule, in percent (passed / moves), grouped by the sentence "
        "structure of the instruction the move was given (`tasks.instructions`, slots unfilled). Each move "
        "is judged from the state the policy acted on, so a move counts here whatever the episode's other "
        "moves did; a triangle instruction names two moves. Wilson intervals: hover in index.html, or "
        "`templates` in each run's summary.json.",
        "The unseen-instructions structures appear nowhere in training; a structure far below its family's "
        "others shows the policy reading word positions, not words. Unseen tasks reuse the seen structures "
        "(their counts are in summary.json).",
    ]
    header = ["Split", "Family", "Sentence structure"] + [f"{_policy_text(run)} [{run.run_id}]" for run in counted]
    return [Table("Table II-t: policy moves passing the headline rule, by sentence structure", header, rows,
                  notes, breaks, wide=True, hover=hover)]


def _error_table(runs: list[Run]) -> Table:
    def cell(row: dict) -> str:
        error = NO_VALUE if row["mean_error_m"] is None else f"{1000.0 * row['mean_error_m']:.1f} mm"
        return f"{error}; {row['failed_episodes']} failed"

    rows, breaks = _cells_by_split(runs, cell)
    return Table("Table II-d: mean final particle error and failed episodes",
                 ["Split", "Method"] + [FAMILY_TITLES[f] for f in FAMILY_IDS], rows,
                 ["Mean over episodes that reported an error (final state vs the oracle's full rollout); failed "
                  "episodes (e.g. unstable simulation) count as non-successes in Table II."], breaks)


def _scaled(value: float, scale: float) -> str:
    """Fixed-point text for value/scale, with enough digits that tiny test models do not print 0.00."""
    scaled = value / scale
    if scaled == 0 or abs(scaled) >= 0.01:
        return f"{scaled:.2f}"
    return f"{scaled:.2g}"


def _ms(value: float) -> str:
    return f"{value:.1f}" if value >= 10 else f"{value:.2f}"


def table_three(runs: list[Run]) -> list[Table]:
    header = [
        "Run", "Policy", "Demos", "Params (M)", "Trainable / frozen (M)", "MACs (G)", "FLOPs (G)",
        "Latency median / p95 (ms)", "Threads", "Device", "Compiled",
        "paper: Params (M)", "paper: FLOPS(G) as printed", "paper: Inference time (ms)",
    ]
    rows = []
    notes = []
    for run in runs:
        capacity = run.summary["capacity"]
        if capacity is None:
            continue
        paper = PAPER_TABLE_III.get(POLICY_TO_PAPER_METHOD.get(run.policy, ""))
        rows.append(
            [
                run.run_id,
                run.policy,
                demos_text(run.demos),
                _scaled(capacity["params_total"], 1e6),
                f"{_scaled(capacity['params_trainable'], 1e6)} / {_scaled(capacity['params_frozen'], 1e6)}",
                _scaled(capacity["macs"], 1e9),
                _scaled(capacity["flops"], 1e9),
                f"{_ms(capacity['latency_ms_median'])} / {_ms(capacity['latency_ms_p95'])}",
                str(capacity["threads"]),
                capacity["device"],
                "yes" if capacity["compiled"] else "no",
                NO_VALUE if paper is None else f"{paper['params_m']:.2f}",
                NO_VALUE if paper is None else f"{paper['flops_g_as_printed']:.2f}",
                NO_VALUE if paper is None else f"{paper['latency_ms']:.0f}",
            ]
        )
        by_op = capacity["flops_by_op"]
        if capacity["flops"] > 0 and by_op:
            top = sorted(by_op.items(), key=lambda kv: -kv[1])[:3]
            shares = ", ".join(f"`{op}` {100.0 * n / capacity['flops']:.1f}%" for op, n in top)
            notes.append(f"{run.run_id} FLOPs by op (top 3): {shares}.")
    if not rows:
        notes.append("No run in this report measured capacity (all summaries have `capacity: null`).")
    notes = [
        "Per action: one forward pass on one observation. FLOPs from `torch.utils.flop_counter.FlopCounterMode` "
        "(2 FLOPs per multiply-accumulate); MACs = FLOPs / 2. Scatter / index_add and elementwise ops are not "
        "counted, so graph message passing is under-counted.",
        "The paper's FLOPS(G) column mixes conventions: its CLIPort figure is close to a MAC count (thop), its "
        "Foldsformer figure is 2 x MACs. Compare our MACs and FLOPs columns with that in mind.",
        "Latency: `torch.inference_mode()`, fixed thread count, warm-up, `time.perf_counter`. These machines are "
        "shared and noisy: compare latencies as ratios within one run, never across machines. The paper does not "
        "state the hardware of its timings (its Foldsformer time is from a GPU).",
    ] + notes
    paper_rows = [
        [method, f"{v['params_m']:.2f}", f"{v['flops_g_as_printed']:.2f}", f"{v['latency_ms']:.0f}"]
        for method, v in PAPER_TABLE_III.items()
    ]
    return [
        Table("Table III: model capacity per action", header, rows, notes, wide=True),
        Table(
            "Table III (paper): the paper's Table III, quoted",
            ["paper: Method", "paper: Params (M)", "paper: FLOPS(G) as printed", "paper: Inference time (ms)"],
            paper_rows,
        ),
    ]



def _fraction_with_interval(fraction: float, n: int) -> str:
    low, high = wilson_interval(round(fraction * n), n)
    return f"{_pct(fraction)} [{_pct(low)}, {_pct(high)}]"


def table_components(runs: list[Run]) -> list[Table]:
    """The learned parts of each learned run's checkpoint: its success classifier's accuracy and its frozen
    edge GNN's edge precision and recall, as measured on held-out demonstrations when it was trained."""
    header = ["Run", "Policy", "Success classifier accuracy % [95% CI]", "Held-out states",
              "Edge GNN precision %", "Edge GNN recall %", "Held-out graphs / edges"]
    rows = []
    for run in runs:
        classifier, gnn = run.summary.get("success_classifier"), run.summary.get("edge_gnn")
        if classifier is None and gnn is None:
            continue
        rows.append([
            run.run_id, run.policy,
            NO_VALUE if classifier is None else _fraction_with_interval(classifier["accuracy"], classifier["examples"]),
            NO_VALUE if classifier is None else str(classifier["examples"]),
            NO_VALUE if gnn is None else _pct(gnn["precision"]),
            NO_VALUE if gnn is None else _pct(gnn["recall"]),
            NO_VALUE if gnn is None else f"{gnn['graphs']} / {gnn['edges']}"])
    notes = [
        "Measured by `bench train` when the checkpoint was written, on the demonstrations it held out (every "
        "10th instance of each family), and carried into the run's summary by the policy; the checkpoint's "
        "record beside it (`<checkpoint>.json`) names the training command.",
        "Success classifier: does the instruction's fold succeed after this step, from the language, depth and "
        "(ours) graph head tokens, trained after the rest with it frozen; accuracy over the held-out states "
        "before and after each demonstrated step.",
        "Edge GNN: an edge is positive when its two nodes lie within the edge radius on the flat cloth "
        "(training.edge_gnn); precision and recall at probability 0.5 over every candidate edge of the "
        "held-out visible graphs. `ours-nograph` has no graph, hence no GNN.",
    ]
    if not rows:
        notes.append("No run in this report is of a learned policy whose checkpoint records these.")
    return [Table("Learned components: success classifier and edge GNN", header, rows, notes, wide=True)]
