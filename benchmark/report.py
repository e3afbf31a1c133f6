"""Paper-style tables and figures from benchmark run summaries.

Every evaluation run writes one ``summary.json`` into its run folder (via :func:`write_summary`);
``bench report RUN_DIR... --out reports/`` reads them back (via :func:`load_summary`) and calls
:func:`build_reports`. Numbers in the generated tables come only from those summaries, or from
the ``PAPER_*`` constants below, which quote the paper and are always labelled "paper".

summary.json schema (version 1) — this docstring is the authoritative definition
--------------------------------------------------------------------------------

Top level (all keys required unless marked optional; extra keys are allowed and ignored)::

    schema        int        1
    policy        str        "oracle", "random", "ours", "ours-nograph", "cliport", "foldsformer", ...
    checkpoint    str|null   checkpoint file the policy was loaded from (null for oracle/random)
    demos         int|null   demonstrations per family the checkpoint was trained on
    mode          str        action mode of the harness, e.g. "picker"
    config_hash   str        hash of the full evaluation configuration
    versions      {str: str} package versions, e.g. {"langfold": "0.1.0", "mujoco": "4.0.1", "python": ...}
    command       str        the command line that produced the run
    rows          [row]      one per evaluated (family, split); see below; built by summary_rows()
    capacity      obj|null   benchmark.capacity.Capacity.to_dict(), or null when not measured
    throughput    obj        {"episodes_per_min": float, "actions_per_min": float, "wall_s": float}
    text_encoder  str|null   (optional) name of the language encoder the policy used
    image_size    int|[int, int]|null  (optional) observation image size in pixels (H, W)

Row::

    family            str    one of FAMILIES: corner, triangle, half, tshirt, trousers
    split             str    one of SPLITS: seen, unseen-instructions, unseen-tasks
    episodes          int    >= 1, episodes counted in this cell (only those where the policy acted)
    successes         int    episodes whose final mean particle error < 0.0125 m vs the oracle rollout
    success_rate      float  successes / episodes
    ci95              [lo, hi]  Wilson 95% interval of success_rate (fractions)
    iou_successes     int    episodes whose final cloth-mask IoU vs the oracle rollout > 0.9
    iou_success_rate  float  iou_successes / episodes
    iou_ci95          [lo, hi]  Wilson 95% interval of iou_success_rate
    mean_error_m      float|null  mean final particle error over episodes that reported one
    failed_episodes   int    episodes that ended with a failure reason (counted as non-successes)
    failure_reasons   {str: int}  number of episodes per failure reason

Rates are fractions in [0, 1]; tables print them as percentages.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

from benchmark.capacity import Capacity
from benchmark.stats import wilson_interval

SCHEMA_VERSION = 1
SUMMARY_FILENAME = "summary.json"

FAMILIES: tuple[str, ...] = ("corner", "triangle", "half", "tshirt", "trousers")
SPLITS: tuple[str, ...] = ("seen", "unseen-instructions", "unseen-tasks")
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
}

# --------------------------------------------------------------------------------------------
# Quotations of the paper (Deng et al.). These are the paper's numbers, not our results.
# --------------------------------------------------------------------------------------------

#: Paper Table I: number of instructions per family and split.
PAPER_TABLE_I: dict[str, dict[str, int]] = {
    "corner": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "triangle": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "half": {"seen": 192, "unseen-instructions": 48, "unseen-tasks": 64},
    "tshirt": {"seen": 96, "unseen-instructions": 24, "unseen-tasks": 48},
    "trousers": {"seen": 96, "unseen-instructions": 24, "unseen-tasks": 48},
}

#: Demonstration counts the paper trained with; paper Table II has one column for each.
PAPER_DEMOS: tuple[int, ...] = (100, 1000)


def _paper_rows(**by_family: tuple[float, float]) -> dict[str, dict[int, float]]:
    """``family=(rate with 100 demos, rate with 1000 demos)`` -> {family: {demos: rate %}}."""
    return {family: dict(zip(PAPER_DEMOS, rates)) for family, rates in by_family.items()}


#: Paper Table II: success rate in percent, [method][split][family][demos].
#: Foldsformer is conditioned on goal images, so the paper only reports its seen row.
#: The paper prints "100,0" for ours (w/o graph), corner, seen, 100 demos; read as 100.0.
PAPER_TABLE_II: dict[str, dict[str, dict[str, dict[int, float]]]] = {
    "Ours (full method)": {
        "seen": _paper_rows(corner=(100.0, 100.0), triangle=(72.0, 92.0), half=(52.0, 74.0),
                            tshirt=(86.0, 84.0), trousers=(74.0, 86.0)),
        "unseen-instructions": _paper_rows(corner=(96.0, 100.0), triangle=(80.0, 92.0), half=(40.0, 68.0),
                                           tshirt=(80.0, 80.0), trousers=(74.0, 92.0)),
        "unseen-tasks": _paper_rows(corner=(36.0, 78.0), triangle=(76.0, 88.0), half=(0.0, 0.0),
                                    tshirt=(42.0, 80.0), trousers=(0.0, 32.0)),
    },
    "Ours (w/o graph)": {
        "seen": _paper_rows(corner=(100.0, 100.0), triangle=(66.0, 84.0), half=(44.0, 56.0),
                            tshirt=(78.0, 78.0), trousers=(64.0, 88.0)),
        "unseen-instructions": _paper_rows(corner=(100.0, 100.0), triangle=(72.0, 78.0), half=(36.0, 60.0),
                                           tshirt=(86.0, 80.0), trousers=(54.0, 84.0)),
        "unseen-tasks": _paper_rows(corner=(74.0, 80.0), triangle=(50.0, 80.0), half=(0.0, 2.0),
                                    tshirt=(28.0, 76.0), trousers=(10.0, 14.0)),
    },
    "CLIPort": {
        "seen": _paper_rows(corner=(78.0, 86.0), triangle=(76.0, 78.0), half=(50.0, 56.0),
                            tshirt=(54.0, 74.0), trousers=(38.0, 46.0)),
        "unseen-instructions": _paper_rows(corner=(80.0, 90.0), triangle=(76.0, 74.0), half=(38.0, 50.0),
                                           tshirt=(56.0, 70.0), trousers=(32.0, 38.0)),
        "unseen-tasks": _paper_rows(corner=(70.0, 76.0), triangle=(70.0, 74.0), half=(0.0, 0.0),
                                    tshirt=(22.0, 46.0), trousers=(0.0, 8.0)),
    },
    "Foldsformer": {
        "seen": _paper_rows(corner=(80.0, 90.0), triangle=(52.0, 68.0), half=(16.0, 26.0),
                            tshirt=(18.0, 24.0), trousers=(8.0, 20.0)),
    },
}

#: Paper Table III as printed. Its "FLOPS(G)" column mixes conventions (REFERENCE section 5):
#: the CLIPort figure is close to a MAC count (thop), the Foldsformer figure is 2 x MACs.
#: The paper does not state the hardware of its timings (the Foldsformer time is from a GPU).
PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "Foldsformer": {"params_m": 11.6, "flops_g_as_printed": 24.58, "latency_ms": 19.0},
    "CLIPort": {"params_m": 423.19, "flops_g_as_printed": 384.37, "latency_ms": 131.0},
    "Ours (w/o graph)": {"params_m": 51.03, "flops_g_as_printed": 19.81, "latency_ms": 15.0},
    "Ours (full method)": {"params_m": 53.55, "flops_g_as_printed": 34.38, "latency_ms": 32.0},
}

#: Our policy names -> the paper's method rows. oracle and random have no paper row.
POLICY_TO_PAPER_METHOD: dict[str, str] = {
    "ours": "Ours (full method)",
    "ours-nograph": "Ours (w/o graph)",
    "cliport": "CLIPort",
    "foldsformer": "Foldsformer",
}

NO_VALUE = "—"  # printed for cells with no data; never a number we did not measure

InstructionCounts = Union[Mapping[str, Mapping[str, int]], Callable[[], Mapping[str, Mapping[str, int]]]]


class SummaryError(ValueError):
    """A summary.json (or a summary dict) does not follow the schema; the message names file and key."""


# --------------------------------------------------------------------------------------------
# Building, validating, writing and loading summaries
# --------------------------------------------------------------------------------------------

_EPISODE_KEYS = ("family", "split", "success", "iou_success", "final_error_m", "failure_reason")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_bool(value: object) -> bool:
    # numpy booleans are not ``bool`` subclasses; accept them by type name to avoid a numpy import.
    return isinstance(value, bool) or type(value).__name__ == "bool_"


def summary_rows(episodes: Iterable[Mapping[str, Any]], known_failure_reasons: Iterable[str] = ()) -> list[dict]:
    """Aggregate per-episode records into summary ``rows`` (see the schema above).

    Each record needs ``family``, ``split``, ``success`` (bool), ``iou_success`` (bool),
    ``final_error_m`` (float or None) and ``failure_reason`` (str or None). An episode with a
    failure reason stays in the denominator as a non-success. ``known_failure_reasons`` are
    listed with a zero count when they did not occur, so that rows share the same keys.

    Rows are ordered by :data:`FAMILIES`, then :data:`SPLITS`.
    """
    known = list(known_failure_reasons)
    cells: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for index, record in enumerate(episodes):
        for key in _EPISODE_KEYS:
            if key not in record:
                raise ValueError(f"episode record {index}: missing key '{key}'")
        family, split = record["family"], record["split"]
        if family not in FAMILIES:
            raise ValueError(f"episode record {index}: unknown family {family!r}; expected one of {FAMILIES}")
        if split not in SPLITS:
            raise ValueError(f"episode record {index}: unknown split {split!r}; expected one of {SPLITS}")
        for key in ("success", "iou_success"):
            if not _is_bool(record[key]):
                raise ValueError(f"episode record {index}: '{key}' must be a bool, got {record[key]!r}")
        error = record["final_error_m"]
        if error is not None and not _is_number(error):
            raise ValueError(f"episode record {index}: 'final_error_m' must be a finite number or None, got {error!r}")
        reason = record["failure_reason"]
        if reason is not None and not isinstance(reason, str):
            raise ValueError(f"episode record {index}: 'failure_reason' must be a str or None, got {reason!r}")
        cells.setdefault((family, split), []).append(record)

    rows = []
    for family in FAMILIES:
        for split in SPLITS:
            records = cells.get((family, split))
            if not records:
                continue
            n = len(records)
            successes = sum(bool(r["success"]) for r in records)
            iou_successes = sum(bool(r["iou_success"]) for r in records)
            errors = [float(r["final_error_m"]) for r in records if r["final_error_m"] is not None]
            reasons = dict.fromkeys(known, 0)
            for r in records:
                if r["failure_reason"] is not None:
                    reasons[r["failure_reason"]] = reasons.get(r["failure_reason"], 0) + 1
            rows.append(
                {
                    "family": family,
                    "split": split,
                    "episodes": n,
                    "successes": successes,
                    "success_rate": successes / n,
                    "ci95": list(wilson_interval(successes, n)),
                    "iou_successes": iou_successes,
                    "iou_success_rate": iou_successes / n,
                    "iou_ci95": list(wilson_interval(iou_successes, n)),
                    "mean_error_m": sum(errors) / len(errors) if errors else None,
                    "failed_episodes": sum(r["failure_reason"] is not None for r in records),
                    "failure_reasons": reasons,
                }
            )
    return rows


def make_summary(
    *,
    policy: str,
    mode: str,
    config_hash: str,
    versions: Mapping[str, str],
    command: str,
    episodes: Iterable[Mapping[str, Any]],
    throughput: Mapping[str, float],
    checkpoint: str | None = None,
    demos: int | None = None,
    capacity: Capacity | Mapping[str, Any] | None = None,
    text_encoder: str | None = None,
    image_size: int | tuple[int, int] | None = None,
    known_failure_reasons: Iterable[str] = (),
) -> dict:
    """Assemble a schema-1 summary dict from per-episode records (rows via :func:`summary_rows`)."""
    summary: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "policy": policy,
        "checkpoint": checkpoint,
        "demos": demos,
        "mode": mode,
        "config_hash": config_hash,
        "versions": dict(versions),
        "command": command,
        "rows": summary_rows(episodes, known_failure_reasons),
        "capacity": capacity.to_dict() if isinstance(capacity, Capacity) else (None if capacity is None else dict(capacity)),
        "throughput": dict(throughput),
    }
    if text_encoder is not None:
        summary["text_encoder"] = text_encoder
    if image_size is not None:
        summary["image_size"] = list(image_size) if isinstance(image_size, tuple) else image_size
    validate_summary(summary, "<make_summary>")
    return summary


class _Checker:
    """Key/type checks that report ``<source>: <what> at '<dotted key>'``."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> None:
        raise SummaryError(f"{self.source}: {problem} at key '{key}'")

    def get(self, mapping: Mapping[str, Any], key: str, prefix: str = "") -> Any:
        if key not in mapping:
            raise SummaryError(f"{self.source}: missing key '{prefix}{key}'")
        return mapping[key]

    def check(self, ok: bool, key: str, expected: str, value: Any) -> None:
        if not ok:
            self.fail(key, f"expected {expected}, got {value!r}")


def _check_interval(c: _Checker, value: Any, rate: float, key: str) -> None:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(_is_number(v) for v in value)
        and 0.0 <= value[0] <= value[1] <= 1.0
    )
    c.check(ok, key, "[lo, hi] with 0 <= lo <= hi <= 1", value)
    # A Wilson interval always contains the point estimate; anything else is a corrupted file.
    c.check(value[0] - 1e-9 <= rate <= value[1] + 1e-9, key, f"an interval containing the rate {rate}", value)


def _check_row(c: _Checker, row: Any, prefix: str) -> tuple[str, str]:
    c.check(isinstance(row, Mapping), prefix.rstrip("."), "an object", row)
    family = c.get(row, "family", prefix)
    c.check(family in FAMILIES, prefix + "family", f"one of {FAMILIES}", family)
    split = c.get(row, "split", prefix)
    c.check(split in SPLITS, prefix + "split", f"one of {SPLITS}", split)
    episodes = c.get(row, "episodes", prefix)
    c.check(_is_int(episodes) and episodes >= 1, prefix + "episodes", "an integer >= 1", episodes)
    for count_key, rate_key, ci_key in (
        ("successes", "success_rate", "ci95"),
        ("iou_successes", "iou_success_rate", "iou_ci95"),
    ):
        count = c.get(row, count_key, prefix)
        c.check(_is_int(count) and 0 <= count <= episodes, prefix + count_key, f"an integer in [0, {episodes}]", count)
        rate = c.get(row, rate_key, prefix)
        c.check(
            _is_number(rate) and abs(rate - count / episodes) < 1e-6,
            prefix + rate_key,
            f"{count}/{episodes} = {count / episodes}",
            rate,
        )
        _check_interval(c, c.get(row, ci_key, prefix), rate, prefix + ci_key)
    error = c.get(row, "mean_error_m", prefix)
    c.check(error is None or (_is_number(error) and error >= 0), prefix + "mean_error_m", "a number >= 0 or null", error)
    failed = c.get(row, "failed_episodes", prefix)
    c.check(_is_int(failed) and 0 <= failed <= episodes, prefix + "failed_episodes", f"an integer in [0, {episodes}]", failed)
    reasons = c.get(row, "failure_reasons", prefix)
    c.check(
        isinstance(reasons, Mapping) and all(isinstance(k, str) and _is_int(v) and v >= 0 for k, v in reasons.items()),
        prefix + "failure_reasons",
        "an object of non-negative integer counts",
        reasons,
    )
    return family, split


_CAPACITY_TYPES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "params_total": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "params_trainable": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "params_frozen": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "macs": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "flops": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "flops_by_op": (lambda v: isinstance(v, Mapping) and all(_is_int(n) for n in v.values()), "an object of integers"),
    "latency_ms_median": (lambda v: _is_number(v) and v >= 0, "a number >= 0"),
    "latency_ms_p95": (lambda v: _is_number(v) and v >= 0, "a number >= 0"),
    "latency_calls": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "warmup_calls": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "threads": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "compiled": (lambda v: isinstance(v, bool), "a bool"),
    "device": (lambda v: isinstance(v, str), "a string"),
}
# Must list exactly the fields of benchmark.capacity.Capacity (tests/test_report.py checks this).


def validate_summary(summary: Any, source: str | Path) -> None:
    """Raise :class:`SummaryError` naming ``source`` and the key when ``summary`` breaks the schema."""
    c = _Checker(str(source))
    if not isinstance(summary, Mapping):
        raise SummaryError(f"{source}: expected a JSON object at top level, got {type(summary).__name__}")
    schema = c.get(summary, "schema")
    c.check(schema == SCHEMA_VERSION and _is_int(schema), "schema", f"schema version {SCHEMA_VERSION}", schema)
    policy = c.get(summary, "policy")
    c.check(isinstance(policy, str) and bool(policy), "policy", "a non-empty string", policy)
    checkpoint = c.get(summary, "checkpoint")
    c.check(checkpoint is None or isinstance(checkpoint, str), "checkpoint", "a string or null", checkpoint)
    demos = c.get(summary, "demos")
    c.check(demos is None or (_is_int(demos) and demos >= 0), "demos", "an integer >= 0 or null", demos)
    for key in ("mode", "config_hash", "command"):
        value = c.get(summary, key)
        c.check(isinstance(value, str), key, "a string", value)
    versions = c.get(summary, "versions")
    c.check(
        isinstance(versions, Mapping) and all(isinstance(v, str) for v in versions.values()),
        "versions",
        "an object of version strings",
        versions,
    )

    rows = c.get(summary, "rows")
    c.check(isinstance(rows, list), "rows", "a list", rows)
    seen_cells: set[tuple[str, str]] = set()
    for index, row in enumerate(rows):
        cell = _check_row(c, row, f"rows[{index}].")
        c.check(cell not in seen_cells, f"rows[{index}]", "each (family, split) at most once", cell)
        seen_cells.add(cell)

    capacity = c.get(summary, "capacity")
    if capacity is not None:
        c.check(isinstance(capacity, Mapping), "capacity", "an object or null", capacity)
        for key, (ok, expected) in _CAPACITY_TYPES.items():
            value = c.get(capacity, key, "capacity.")
            c.check(ok(value), f"capacity.{key}", expected, value)

    throughput = c.get(summary, "throughput")
    c.check(isinstance(throughput, Mapping), "throughput", "an object", throughput)
    for key in ("episodes_per_min", "actions_per_min", "wall_s"):
        value = c.get(throughput, key, "throughput.")
        c.check(_is_number(value) and value >= 0, f"throughput.{key}", "a number >= 0", value)

    if summary.get("text_encoder") is not None:
        c.check(isinstance(summary["text_encoder"], str), "text_encoder", "a string or null", summary["text_encoder"])
    image_size = summary.get("image_size")
    if image_size is not None:
        ok = (_is_int(image_size) and image_size > 0) or (
            isinstance(image_size, (list, tuple)) and len(image_size) == 2 and all(_is_int(v) and v > 0 for v in image_size)
        )
        c.check(ok, "image_size", "a positive integer or [height, width]", image_size)


def _summary_path(run_dir: str | Path) -> Path:
    path = Path(run_dir)
    return path if path.suffix == ".json" else path / SUMMARY_FILENAME


def write_summary(run_dir: str | Path, summary: Mapping[str, Any]) -> Path:
    """Validate ``summary`` and write it as ``run_dir/summary.json``; returns the file path."""
    path = _summary_path(run_dir)
    validate_summary(summary, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # allow_nan=False: NaN/Infinity are not JSON and would break other readers.
    path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


def load_summary(run_dir: str | Path) -> dict:
    """Read and validate ``run_dir/summary.json`` (or a path to the JSON file itself)."""
    path = _summary_path(run_dir)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {SUMMARY_FILENAME} here (is this a run folder?)")
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise SummaryError(f"{path}: not valid JSON ({error})") from None
    validate_summary(summary, path)
    return summary


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


@dataclass
class _Run:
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


@dataclass
class _Table:
    """A rendered-agnostic table: plain cells, notes, and rule positions for LaTeX."""

    title: str
    header: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)
    rule_before: set[int] = field(default_factory=set)  # row indices preceded by \midrule
    wide: bool = False


def _markdown_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _render_markdown(tables: list[_Table]) -> str:
    parts = []
    for table in tables:
        lines = [f"**{table.title}**", ""]
        lines.append("| " + " | ".join(_markdown_cell(h) for h in table.header) + " |")
        lines.append("|" + "|".join("---" for _ in table.header) + "|")
        for row in table.rows:
            lines.append("| " + " | ".join(_markdown_cell(cell) for cell in row) + " |")
        if table.notes:
            lines.append("")
            lines.extend(f"- {note}" for note in table.notes)
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "–": "--",
    "—": "---",
    "×": r"$\times$",
    "→": r"$\rightarrow$",
    # In LaTeX's default text encoding "<" and ">" print as inverted punctuation.
    "<": r"$<$",
    ">": r"$>$",
}


def _latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex_text(text: str) -> str:
    """Escape prose, turning Markdown `code` spans into \\texttt{}."""
    pieces = text.split("`")
    return "".join(
        rf"\texttt{{{_latex_escape(piece)}}}" if index % 2 else _latex_escape(piece) for index, piece in enumerate(pieces)
    )


def _strip_table_number(title: str) -> str:
    if title.startswith("Table ") and ": " in title:
        return title.split(": ", 1)[1]
    return title


def _render_latex(tables: list[_Table]) -> str:
    parts = ["% Generated by benchmark.report; needs \\usepackage{booktabs} and \\usepackage{graphicx}."]
    for table in tables:
        env = "table*" if table.wide else "table"
        lines = [
            rf"\begin{{{env}}}[t]",
            r"\centering",
            r"\scriptsize" if table.wide else r"\small",
            # LaTeX numbers captions itself, so drop our "Table II: " prefix there.
            rf"\caption{{{_latex_text(_strip_table_number(table.title))}}}",
            # Wide tables (15 columns) are scaled to the text width instead of overflowing it.
            r"\resizebox{\textwidth}{!}{%" if table.wide else "%",
            r"\begin{tabular}{@{}l" + "c" * (len(table.header) - 1) + "@{}}",
            r"\toprule",
            " & ".join(_latex_escape(h) for h in table.header) + r" \\",
            r"\midrule",
        ]
        for index, row in enumerate(table.rows):
            if index in table.rule_before:
                lines.append(r"\midrule")
            lines.append(" & ".join(_latex_escape(cell) for cell in row) + r" \\")
        lines.append(r"\bottomrule")
        lines.append(r"\end{tabular}" + ("}" if table.wide else ""))
        if table.notes:
            lines.append(r"\par\smallskip")
            lines.append(r"{\footnotesize " + r" \\ ".join(_latex_text(note) for note in table.notes) + "}")
        lines.append(rf"\end{{{env}}}")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _pct(fraction: float) -> str:
    return f"{100.0 * fraction:.1f}"


def _rate_cell(successes: int, episodes: int, rate: float, ci: list[float]) -> str:
    return f"{_pct(rate)}% ({successes}/{episodes}, CI {_pct(ci[0])}–{_pct(ci[1])})"


def _paper_success(policy: str, demos: int | None, split: str, family: str) -> float | None:
    method = POLICY_TO_PAPER_METHOD.get(policy)
    if method is None or demos is None:
        return None
    return PAPER_TABLE_II.get(method, {}).get(split, {}).get(family, {}).get(demos)


def _demos_text(demos: int | None) -> str:
    return NO_VALUE if demos is None else str(demos)


def _resolve_instruction_counts(
    instruction_counts: InstructionCounts | None,
) -> tuple[dict[str, dict[str, int]] | None, str]:
    """Our instruction counts and a sentence on where they came from (None when unavailable)."""
    if instruction_counts is not None:
        counts = instruction_counts() if callable(instruction_counts) else instruction_counts
        source = "the instruction counts passed to build_reports"
    else:
        try:
            # Imported here: the instruction module is optional for reporting and written separately.
            from tasks.instructions import instruction_set
        except ImportError as error:
            return None, (
                f"not available, `tasks.instructions.instruction_set` could not be imported ({error}); "
                "only the paper's counts are shown"
            )
        counts = {family: {split: len(instruction_set(family, split)) for split in SPLITS} for family in FAMILIES}
        source = "`len(tasks.instructions.instruction_set(family, split))`"
    for family, by_split in counts.items():
        for split, n in by_split.items():
            if not _is_int(n) or n < 0:
                raise ValueError(f"instruction count for {family}/{split} must be an integer >= 0, got {n!r}")
    return {family: dict(by_split) for family, by_split in counts.items()}, source


def _table_one(counts: dict[str, dict[str, int]] | None, source: str) -> _Table:
    header = ["Family"] + [SPLIT_TITLES[s] for s in SPLITS] + [f"paper: {SPLIT_TITLES[s]}" for s in SPLITS]
    rows = []
    totals: dict[str, int | None] = dict.fromkeys(SPLITS, 0)
    for family in FAMILIES:
        ours = []
        for split in SPLITS:
            value = (counts or {}).get(family, {}).get(split)
            ours.append(NO_VALUE if value is None else str(value))
            totals[split] = None if value is None or totals[split] is None else totals[split] + value
        paper = [str(PAPER_TABLE_I[family][split]) for split in SPLITS]
        rows.append([FAMILY_TITLES[family]] + ours + paper)
    our_totals = [NO_VALUE if totals[s] is None else str(totals[s]) for s in SPLITS]
    paper_totals = [str(sum(PAPER_TABLE_I[f][s] for f in FAMILIES)) for s in SPLITS]
    rows.append(["Total"] + our_totals + paper_totals)
    return _Table(
        title="Table I: number of instructions per family and split",
        header=header,
        rows=rows,
        notes=[f"Our counts: {source}.", "Columns marked \"paper\" quote the paper's Table I."],
        rule_before={len(FAMILIES)},
    )


def _runs_in_split(runs: list[_Run], split: str) -> list[_Run]:
    return [run for run in runs if any(run.row(family, split) for family in FAMILIES)]


def _table_two(runs: list[_Run]) -> list[_Table]:
    """Success (main), IoU success, and error/failure tables, grouped by split like the paper."""
    ident = ["Split", "Run", "Policy", "Demos", "Mode"]
    header_main = list(ident)
    for family in FAMILIES:
        header_main += [FAMILY_TITLES[family], f"{FAMILY_TITLES[family]}, paper %"]
    header_plain = ident + [FAMILY_TITLES[f] for f in FAMILIES]

    main_rows: list[list[str]] = []
    iou_rows: list[list[str]] = []
    error_rows: list[list[str]] = []
    breaks: set[int] = set()
    for split in SPLITS:
        split_runs = _runs_in_split(runs, split)
        if split_runs and main_rows:
            breaks.add(len(main_rows))
        for run in split_runs:
            lead = [SPLIT_TITLES[split], run.run_id, run.policy, _demos_text(run.demos), run.summary["mode"]]
            main, iou, error = list(lead), list(lead), list(lead)
            for family in FAMILIES:
                row = run.row(family, split)
                paper = _paper_success(run.policy, run.demos, split, family)
                if row is None:
                    main.append(NO_VALUE)
                    iou.append(NO_VALUE)
                    error.append(NO_VALUE)
                else:
                    main.append(_rate_cell(row["successes"], row["episodes"], row["success_rate"], row["ci95"]))
                    iou.append(_rate_cell(row["iou_successes"], row["episodes"], row["iou_success_rate"], row["iou_ci95"]))
                    mean_error = row["mean_error_m"]
                    error_text = NO_VALUE if mean_error is None else f"{1000.0 * mean_error:.1f} mm"
                    error.append(f"{error_text}; {row['failed_episodes']} failed")
                main.append(NO_VALUE if paper is None else f"{paper:.1f}")
            main_rows.append(main)
            iou_rows.append(iou)
            error_rows.append(error)

    success_rule = (
        "Success: final state only, counting only episodes in which the policy acted; "
        "mean particle position error against the oracle's own rollout from the same initial state < 0.0125 m."
    )
    main_notes = [
        success_rule,
        "Cells: success rate (successes/episodes, Wilson 95% CI in %).",
        "Columns marked \"paper %\" quote the paper's Table II for the mapped method "
        "(ours → Ours (full method), ours-nograph → Ours (w/o graph), cliport → CLIPort, "
        "foldsformer → Foldsformer) trained with the same number of demonstrations (100 or 1000); "
        f"{NO_VALUE} where the paper has no such number (oracle and random have no paper row; "
        "the paper reports Foldsformer on seen instructions only).",
        "The paper's success rule differs (see \"Differences from the paper\"), so the paper columns are context, "
        "not a like-for-like comparison.",
    ]
    return [
        _Table("Table II: success rate per family and split", header_main, main_rows, main_notes, breaks, wide=True),
        _Table(
            "Table II-b: mask IoU > 0.9 against the oracle rollout (reported alongside)",
            header_plain,
            iou_rows,
            ["Cells: IoU success rate (successes/episodes, Wilson 95% CI in %). The paper uses this metric "
             "only on the real robot."],
            breaks,
            wide=True,
        ),
        _Table(
            "Table II-c: mean final particle error and failed episodes",
            header_plain,
            error_rows,
            ["Mean over episodes that reported an error; failed episodes (e.g. unstable simulation) count as "
             "non-successes in Table II."],
            breaks,
            wide=True,
        ),
    ]


def _scaled(value: float, scale: float) -> str:
    """Fixed-point text for value/scale, with enough digits that tiny test models do not print 0.00."""
    scaled = value / scale
    if scaled == 0 or abs(scaled) >= 0.01:
        return f"{scaled:.2f}"
    return f"{scaled:.2g}"


def _ms(value: float) -> str:
    return f"{value:.1f}" if value >= 10 else f"{value:.2f}"


def _table_three(runs: list[_Run]) -> list[_Table]:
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
                _demos_text(run.demos),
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
        _Table("Table III: model capacity per action", header, rows, notes, wide=True),
        _Table(
            "Table III (paper): the paper's Table III, quoted",
            ["paper: Method", "paper: Params (M)", "paper: FLOPS(G) as printed", "paper: Inference time (ms)"],
            paper_rows,
        ),
    ]


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _new_figure(width: float, height: float) -> Any:
    """A figure bound to the Agg canvas, without touching pyplot's global backend state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(figure)
    return figure


def _plot_success_by_family(runs: list[_Run], path: Path) -> None:
    figure = _new_figure(11.0, 9.0)
    axes = figure.subplots(len(SPLITS), 1, sharex=True)
    width = 0.8 / max(len(runs), 1)
    positions = list(range(len(FAMILIES)))
    legend: dict[str, Any] = {}  # label -> first bar container; a run may be absent from some panels
    for axis, split in zip(axes, SPLITS):
        for index, run in enumerate(runs):
            heights, lower, upper, xs = [], [], [], []
            for position, family in zip(positions, FAMILIES):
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
    axes[-1].set_xticks(positions, [FAMILY_TITLES[f] for f in FAMILIES])
    # One legend below the panels, so it never hides a 100% bar.
    figure.legend(list(legend.values()), list(legend), loc="lower center", ncol=min(len(runs), 4), fontsize="small")
    figure.suptitle("Success rate by family and split (error bars: Wilson 95% CI)")
    legend_rows = math.ceil(len(runs) / 4)
    figure.tight_layout(rect=(0.0, 0.03 * legend_rows + 0.01, 1.0, 1.0))
    figure.savefig(path)


def _plot_latency_vs_flops(runs: list[_Run], path: Path) -> None:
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


# --------------------------------------------------------------------------------------------
# README and the entry point
# --------------------------------------------------------------------------------------------


def _sources_text(runs: list[_Run]) -> str:
    if not runs:
        return "Source run folders: none."
    listed = "; ".join(f"{run.run_id} `{run.path}` (config hash `{run.summary['config_hash']}`)" for run in runs)
    return f"Source run folders: {listed}."


def _runs_section(runs: list[_Run]) -> list[str]:
    lines = [
        "## Runs",
        "",
        "| Run | Folder | Policy | Demos | Mode | Checkpoint | Config hash | Episodes/min | Actions/min | Wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        s, t = run.summary, run.summary["throughput"]
        lines.append(
            f"| {run.run_id} | `{run.path}` | {s['policy']} | {_demos_text(s['demos'])} | {s['mode']} | "
            f"{NO_VALUE if s['checkpoint'] is None else '`' + s['checkpoint'] + '`'} | `{s['config_hash']}` | "
            f"{t['episodes_per_min']:.2f} | {t['actions_per_min']:.2f} | {t['wall_s']:.1f} |"
        )
    lines.append("")
    for run in runs:
        versions = ", ".join(f"{name} {version}" for name, version in run.summary["versions"].items())
        lines.append(f"- {run.run_id} command: `{run.summary['command']}`; versions: {versions or NO_VALUE}")
    return lines


def _per_run_values(runs: list[_Run], key: str) -> list[tuple[_Run, Any]]:
    return [(run, run.summary[key]) for run in runs if run.summary.get(key) is not None]


def _image_size_text(value: Any) -> str:
    return f"{value}x{value}" if isinstance(value, int) else f"{value[0]}x{value[1]}"


def _differences_section(runs: list[_Run]) -> list[str]:
    mujoco_versions = sorted({run.summary["versions"]["mujoco"] for run in runs if "mujoco" in run.summary["versions"]})
    mujoco_text = f" (MuJoCo {', '.join(mujoco_versions)} as recorded in the summaries)" if mujoco_versions else ""
    lines = [
        "## Differences from the paper",
        "",
        f"- Simulator: MuJoCo flex cloth{mujoco_text} instead of SoftGym on NVIDIA FleX.",
        "- Garments: procedurally generated T-shirt and trousers meshes with randomised proportions instead of "
        "CLOTH3D garments.",
        "- Success rule: judged on the final state only, counting only episodes in which the policy acted; an "
        "episode succeeds when the mean particle position error against the oracle's own rollout from the same "
        "initial state is below 0.0125 m. The paper's public code compares after every step and also credits "
        "steps executed by the oracle, which inflates scores. Mask IoU > 0.9 against the oracle rollout (the "
        "paper's real-robot metric) is reported alongside in Table II-b.",
    ]
    encoders = _per_run_values(runs, "text_encoder")
    if encoders:
        listed = "; ".join(f"{run.run_id} {value}" for run, value in encoders)
        lines.append(f"- Text encoder: {listed} (the paper uses a frozen CLIP text encoder; its public code uses RN50).")
    else:
        lines.append("- Text encoder: no summary reports one (`text_encoder`); the paper uses a frozen CLIP text encoder.")
    sizes = _per_run_values(runs, "image_size")
    if sizes:
        listed = "; ".join(f"{run.run_id} {_image_size_text(value)}" for run, value in sizes)
        lines.append(f"- Image size: {listed} (the paper uses 224x224 top-down depth).")
    else:
        lines.append("- Image size: no summary reports one (`image_size`); the paper uses 224x224 top-down depth.")
    modes = "; ".join(f"{run.run_id} {run.summary['mode']}" for run in runs)
    lines.append(f"- Action mode as recorded by the harness: {modes}.")
    lines.append(
        "- Model capacity: FLOPs counted with FlopCounterMode (2 FLOPs per MAC) and shown beside MACs, while the "
        "paper's Table III mixes MAC and FLOP conventions; latencies come from this machine, not the paper's."
    )
    return lines


def _label_runs(runs: list[_Run]) -> None:
    """Legend labels 'policy (N demos)'; add the folder name where two runs would look the same."""
    for run in runs:
        run.label = run.policy if run.demos is None else f"{run.policy} ({run.demos} demos)"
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
) -> list[Path]:
    """Write Tables I-III (Markdown + LaTeX), figures and README.md into ``out_dir``.

    ``run_dirs`` are run folders holding ``summary.json`` (loaded and validated; a broken file
    raises :class:`SummaryError` naming the file and key). ``command`` is the command line that
    invoked the report; it is printed under each table. ``instruction_counts`` (a mapping
    ``family -> split -> int`` or a callable returning one) supplies Table I; by default the
    counts come from ``tasks.instructions.instruction_set``, and when that cannot be imported
    only the paper's counts are shown, with a note.

    Returns the written paths (tables, figures, then README.md).
    """
    if not run_dirs:
        raise ValueError("build_reports needs at least one run folder")
    runs = [_Run(f"R{index}", Path(path), load_summary(path)) for index, path in enumerate(run_dirs, start=1)]
    _label_runs(runs)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def write(name: str, text: str) -> Path:
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
        return path

    counts, counts_source = _resolve_instruction_counts(instruction_counts)
    table_sets = {
        "table1": [_table_one(counts, counts_source)],
        "table2": _table_two(runs),
        "table3": _table_three(runs),
    }
    markdown: dict[str, str] = {}
    for name, tables in table_sets.items():
        markdown[name] = _render_markdown(tables)
        write(f"{name}.md", markdown[name])
        write(f"{name}.tex", _render_latex(tables))

    capacity_runs = [run for run in runs if run.summary["capacity"] is not None]
    figure_lines: list[str] = ["## Figures", ""]
    try:
        import matplotlib  # noqa: F401  (optional dependency: the "report" extra)
    except ImportError:
        figure_lines.append("Figures skipped: matplotlib is not installed (`pip install matplotlib`).")
    else:
        success_path = out_dir / "success_by_family.png"
        _plot_success_by_family(runs, success_path)
        written.append(success_path)
        figure_lines += [
            "![Success rate by family and split](success_by_family.png)",
            "",
            f"`success_by_family.png`: {_sources_text(runs)}",
            "",
        ]
        if capacity_runs:
            latency_path = out_dir / "latency_vs_flops.png"
            _plot_latency_vs_flops(capacity_runs, latency_path)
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
        *figure_lines,
        "",
        *_differences_section(runs),
        "",
    ]
    write("README.md", "\n".join(readme))
    return written
