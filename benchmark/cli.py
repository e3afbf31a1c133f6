"""The `bench` command: list, show, run, validate, capacity, report, speed.

Importing this module imports nothing heavy (no torch, no MuJoCo rendering, no ray): every sub-command
imports what it needs when it runs, so `bench list` and `bench --help` stay fast.

Exit codes: 0 success, 1 the run stopped early (--max-failures) or another runtime failure,
2 bad input (message on stderr naming what was wrong and what is accepted; never a traceback).
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence

# tasks.names imports nothing, so --help stays fast (tests/test_harness.py checks that no simulator loads).
from tasks.names import FAMILY_IDS, MODES, SPLITS


class UsageError(ValueError):
    """Bad command-line input: printed as `bench: error: ...`, exit code 2."""


class Unavailable(RuntimeError):
    """The sub-command's implementation is missing from this installation: exit code 1."""


def _csv(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return value


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), value.strip()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bench", description="langfold: language-conditioned cloth folding benchmark")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    listing = commands.add_parser("list", help="families, sub-tasks, splits (instruction counts), modes")
    listing.add_argument("--json", action="store_true", help="machine-readable output")

    show = commands.add_parser("show", help="render the oracle folding one instance into a GIF "
                                            "(--finals: every family's final fold in one PNG)")
    show.add_argument("--family", help=f"one of {', '.join(FAMILY_IDS)} (required unless --finals)")
    show.add_argument("--instance", type=int, default=0)
    show.add_argument("--finals", action="store_true", help="one picture of every family's final fold")
    show.add_argument("--split", default="seen", help=f"one of {', '.join(SPLITS)} (default seen)")
    show.add_argument("--mode", default="arm", help=f"one of {', '.join(MODES)} (default arm)")
    show.add_argument("--out", required=True, help="GIF path, e.g. fold.gif (a PNG with --finals)")

    run = commands.add_parser("run", help="evaluate a policy (resumable; results in runs/<policy>-<mode>-<hash8>)")
    run.add_argument("--policy", required=True, help="oracle, random, an entry point, or package.module:Class")
    run.add_argument("--checkpoint", help="checkpoint file of a learned policy")
    run.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE", type=_key_value,
                     help="an option of the policy's constructor, e.g. sigma_mm=3 (repeatable)")
    run.add_argument("--families", type=_csv, default=None, help="comma-separated (default: all five)")
    run.add_argument("--splits", type=_csv, default=None, help=f"comma-separated (default: {','.join(SPLITS)})")
    run.add_argument("--instances", type=int, default=50, help="instances per family and split (default 50)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--mode", default="arm", help=f"one of {', '.join(MODES)} (default arm)")
    run.add_argument("--instructions", help="custom instruction file (JSON Lines); evaluated as the split 'custom'")
    run.add_argument("--workers", type=int, default=None,
                     help="worker processes (default: CPU count); 1 runs in this process, without crash isolation")
    run.add_argument("--executor", default="local", help="local (default) or ray")
    run.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local one)")
    run.add_argument("--out", default=None, help="run folder (default runs/<policy>-<mode>-<hash8>)")
    run.add_argument("--record", type=int, default=0, metavar="K", help="GIFs of the first K episodes in <run>/videos")
    run.add_argument("--reference-cache", default="",
                     help="SQLite file of oracle rollouts shared between runs (default: references.sqlite beside "
                          "the run folder; 'none': computed per run)")
    run.add_argument("--max-failures", type=int, default=50, help="stop after this many policy failures (default 50)")
    verbosity = run.add_mutually_exclusive_group()
    verbosity.add_argument("--quiet", action="store_true", help="print only the final summary")
    verbosity.add_argument("--jsonl", action="store_true", help="one JSON line per finished episode on stdout")

    capacity = commands.add_parser("capacity", help="parameters, MACs/FLOPs and latency of a policy's network")
    capacity.add_argument("--policy", required=True)
    capacity.add_argument("--checkpoint")
    capacity.add_argument("--threads", type=int, default=None, help="torch threads for the latency (default: torch's)")
    capacity.add_argument("--config", default=None,
                          help="measure a freshly initialised network of this preset instead (ours: cpu, paper)")

    report = commands.add_parser("report", help="paper-style tables and figures from run folders")
    report.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    report.add_argument("--out", default="reports", help="output folder (default reports/)")
    report.add_argument("--images", default="all", choices=("all", "failed", "none"),
                        help="which episodes of index.html's browser get depth pictures, made by replaying "
                             "them once (default all; failed: only the policy's failures)")
    report.add_argument("--images-per-cell", type=_positive_int, default=None, metavar="N",
                        help="at most N pictured episodes per run, family and split, the first in run order "
                             "(default: no limit), for reports over many failing episodes")

    validate = commands.add_parser("validate", help="run the probe policies and write the success rule's validity "
                                                    "table (reports/validity.md, .tex)")
    validate.add_argument("--families", type=_csv, default=None, help="comma-separated (default: all five)")
    validate.add_argument("--splits", type=_csv, default=None, help=f"comma-separated (default: {','.join(SPLITS)})")
    validate.add_argument("--mode", default="arm", help=f"one of {', '.join(MODES)} (default arm)")
    validate.add_argument("--instances", type=int, default=None,
                          help="instances per cell for every probe (default: 50 for noisy-oracle at 3 mm, 20 others)")
    validate.add_argument("--workers", type=int, default=None, help="worker processes (default: CPU count)")
    validate.add_argument("--runs-root", default="runs", help="probe runs go to RUNS_ROOT/validate/ (default runs)")
    validate.add_argument("--out", default="reports", help="folder for validity.md and validity.tex (default reports/)")
    validate.add_argument("--tables-only", action="store_true",
                          help="rebuild the tables from the finished probe runs without simulating")

    regress = commands.add_parser("regress", help="CI's regression check: a fixed set of episodes for the oracle, "
                                                  "the probes and every shipped checkpoint, against reports/regression/")
    regress.add_argument("--policies", type=_csv, default=None,
                         help="comma-separated policy names or labels (default: the whole suite)")
    regress.add_argument("--update", action="store_true", help="write the baselines instead of comparing")
    regress.add_argument("--record", action="store_true", help="also write a GIF of every episode "
                                                               "(runs under RUNS_ROOT-record/)")
    regress.add_argument("--workers", type=int, default=None, help="worker processes (default: CPU count)")
    regress.add_argument("--runs-root", default="runs/regress", help="where the suite's runs go (default runs/regress)")

    collect = commands.add_parser("collect", help="oracle demonstrations on the train seed stream, one HDF5 file per "
                                                  "family (resumable; verified when written and when read)")
    collect.add_argument("--demos", type=int, default=100, help="demonstrations per family (default 100)")
    collect.add_argument("--families", type=_csv, default=FAMILY_IDS, help="comma-separated (default: all five)")
    collect.add_argument("--mode", default="arm", help=f"one of {', '.join(MODES)} (default arm)")
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument("--workers", type=int, default=None, help="worker processes (default: CPU count)")
    collect.add_argument("--out", default="data/demos", help="folder for <family>.hdf5 (default data/demos)")
    collect.add_argument("--verify", action="store_true", help="only read back and check what the folder holds")
    collect.add_argument("--quiet", action="store_true", help="no progress bar")

    trainer = commands.add_parser("train", help="train a learned policy on demonstrations (resumable; "
                                                "writes the checkpoint, its log and a plot)")
    trainer.add_argument("--policy", required=True, help="edge-gnn, ours or ours-nograph")
    trainer.add_argument("--data", default="data/demos", help="the folder `bench collect` wrote (default data/demos)")
    trainer.add_argument("--out", required=True, help="checkpoint file to write, e.g. data/checkpoints/ours.pt")
    trainer.add_argument("--config", default="cpu", help="network size: cpu (default) or paper")
    trainer.add_argument("--text-encoder", default="minilm", help="minilm (default, offline) or clip (needs --text-weights)")
    trainer.add_argument("--text-weights", default=None, help="a local CLIP RN50 weights file for --text-encoder clip")
    trainer.add_argument("--gnn", default=None, help="the edge GNN checkpoint `ours` uses (bench train --policy edge-gnn)")
    trainer.add_argument("--epochs", type=int, default=None, help="default: 60 for ours, 40 for edge-gnn")
    trainer.add_argument("--variants", type=int, default=8, help="augmented views per training sample (default 8)")
    trainer.add_argument("--batch-size", type=int, default=32)
    trainer.add_argument("--lr", type=float, default=3e-4)
    trainer.add_argument("--seed", type=int, default=0)
    trainer.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    trainer.add_argument("--demos", type=int, default=None, help="use only the first N demonstrations per family")
    trainer.add_argument("--holdout-every", type=int, default=10,
                         help="hold out every Nth instance of each family for validation (default 10)")
    trainer.add_argument("--no-paraphrase", dest="paraphrase", action="store_false",
                         help="train on each demonstration's own instruction only (default: augmented views also "
                              "read other seen phrasings of the same sub-task)")
    trainer.add_argument("--rotation", default="pose-range", choices=("pose-range", "small"),
                         help="rotation augmentation: pose-range (default: each view turns the cloth to another "
                              "pose of its family's range) or small (the same turns of up to 10 degrees for all)")
    trainer.add_argument("--hand-order", default="oracle", choices=("oracle", "either"),
                         help="two-handed steps: score the hands in the oracle's order (default) or under the "
                              "better of the two assignments (the earlier checkpoints')")
    trainer.add_argument("--place-given-pick", action="store_true",
                         help="the place head also sees every patch's displacement from its hand's pick "
                              "(on in the shipped checkpoints, fine-tuned with it; docs/learned_policies.md)")
    trainer.add_argument("--place-toward-target", action="store_true",
                         help="the place is the oracle's kind of move: a learned fraction (gamma) of the way from "
                              "the pick to a target chosen knowing which candidate was picked, not where (not with --place-given-pick)")
    trainer.add_argument("--pick-reads-text", action="store_true",
                         help="the pick candidates read the instruction's tokens (one cross-attention) before "
                              "they are scored (docs/learned_policies.md)")
    trainer.add_argument("--place-reads-text", action="store_true",
                         help="the image patches read the instruction's tokens (a cross-attention of their own) "
                              "before the place head scores them")
    trainer.add_argument("--pick-sees-patches", action="store_true",
                         help="ours: every graph node takes the image patch token under it before it is scored "
                              "as a pick (with --init: the pick's reader and head then start afresh)")
    trainer.add_argument("--active-words", action="store_true",
                         help="the text readers weigh each word by whether it describes the move due now (a head "
                              "learned from clause labels: a triangle's first clause, then its second)")
    trainer.add_argument("--move-index", action="store_true",
                         help="the text readers are told how many moves the policy has made under the instruction "
                              "(0, 1, 2 or more; counted by the policy as it acts): which clause of a two-fold "
                              "instruction is due need not be read from the cloth")
    trainer.add_argument("--precision", default="auto", choices=("auto", "bf16", "float32"),
                         help="auto (default): bf16 autocast where the CPU computes bf16 natively (AVX512-BF16, "
                              "AMX), float32 elsewhere, where emulated bf16 is about 10x slower")
    trainer.add_argument("--init", default=None, metavar="CHECKPOINT",
                         help="fine-tune: start from this checkpoint's network (same configuration but for the "
                              "kind of place head, the text readers, --pick-sees-patches, --active-words and "
                              "--move-index, which then start afresh; its edge GNN)")
    trainer.add_argument("--train-blocks", type=int, default=None, metavar="N",
                         help="with --init: train only the last N encoder blocks (0: none) and the heads (the frozen "
                              "blocks' output is computed once, so an epoch costs the trained part only)")
    trainer.add_argument("--relabel", action="store_true",
                         help="also train on each demonstrated state labelled with the other seen sub-tasks it admits "
                              "(the oracle's action for them, from the recorded particles; training.samples)")
    trainer.add_argument("--cross-family", action="store_true",
                         help="also label each state with the first folds of the other families folding the same "
                              "cloth, where their corners have not moved (a corner-fold state with a seen "
                              "triangle's first fold; training.samples.cross_family_samples)")
    trainer.add_argument("--clauses", action="store_true",
                         help="also label every step of a two-step sub-task (the triangle's diagonals) with that move "
                              "named alone: the first clause of a seen phrasing of a sub-task beginning with it "
                              "(training.samples.clause_samples)")
    trainer.add_argument("--midway", action="store_true",
                         help="also label each state midway through a sub-task with the family's other seen first "
                              "folds whose corners have not moved (after the triangle's first diagonal, the "
                              "other free corners' diagonals; training.samples.midway_samples)")
    trainer.add_argument("--oracle-states", action="store_true",
                         help="with --relabel, --cross-family or --midway: label the states before the oracle's unseen "
                              "sub-tasks too (the flat T-shirt, before the oracle folds its left sleeve, with the "
                              "right sleeve; training.samples.relabelled_states)")
    trainer.add_argument("--reworded", type=float, default=0.0, metavar="FRACTION",
                         help="reword this fraction of the paraphrased views' instructions (an opening, a closing, "
                              "dropped articles, another joiner; training.rewording; default 0)")
    trainer.add_argument("--particles", action="store_true",
                         help="with --reworded: also phrasal verbs (\"fold up the corner\", \"... and press it "
                              "down\"), so that up and down are not only directions")
    trainer.add_argument("--landmark-offsets", type=float, default=0.0, metavar="WEIGHT",
                         help="also teach every pick candidate near a graspable landmark (a keypoint some seen "
                              "sub-task picks) the offset that reaches it exactly, whatever the words (default 0: off)")
    trainer.add_argument("--quiet", action="store_true", help="no progress bar")

    predict = commands.add_parser("predict", help="one action of a policy for a depth image from a top-down camera, "
                                                  "printed and drawn")
    predict.add_argument("--policy", required=True, help="a policy that acts on images, e.g. ours")
    predict.add_argument("--checkpoint", default=None, help="default: the checkpoint the policy ships with")
    predict.add_argument("--depth", required=True, help="depth image: .npy (metres) or 16-bit .png (millimetres)")
    predict.add_argument("--instruction", required=True, help='e.g. "fold the top left corner to the centre"')
    predict.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY",
                         help="the camera's pinhole intrinsics in pixels (default: the benchmark camera's, 48 deg)")
    predict.add_argument("--table-depth", type=float, default=None,
                         help="metres from the camera to the table (default: the depth most of the image shows)")
    predict.add_argument("--out", default="prediction.png", help="picture of the action (default prediction.png)")
    predict.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE", type=_key_value)

    speed = commands.add_parser("speed", help="simulator speed per family and mode")
    speed.add_argument("--families", type=_csv, default=FAMILY_IDS, help="comma-separated (default: all five)")
    speed.add_argument("--modes", type=_csv, default=MODES, help="comma-separated (default: arm,picker)")
    speed.add_argument("--instances", type=int, default=2)
    speed.add_argument("--repeats", type=int, default=1)
    speed.add_argument("--workers", type=_csv, default=None,
                       help="instead: oracle episodes per minute with each of these worker counts, e.g. 1,2 "
                            "(every family x --instances, first mode of --modes)")
    speed.add_argument("--compare", nargs=2, metavar=("BASELINE", "NEW"), default=None,
                       help="instead: compare two pytest-benchmark results (files, or a storage folder's newest) "
                            "as ratios to the reference workload of each run (tox -e speed)")
    return parser


def _check(values: Sequence[str], accepted: Sequence[str], what: str) -> None:
    unknown = [v for v in values if v not in accepted]
    if unknown or not values:
        raise UsageError(f"unknown {what} {', '.join(map(repr, unknown)) or '(none given)'}; "
                         f"accepted: {', '.join(accepted)}")


def _lead_module(module: str, attribute: str):
    """A sub-command's implementation, with a clear message if this checkout does not have it yet."""
    import importlib

    try:
        return getattr(importlib.import_module(module), attribute)
    except ModuleNotFoundError as error:
        if error.name != module:
            raise
        raise Unavailable(f"{module} is not part of this installation: the sub-command is not available") from None


def _list(args: argparse.Namespace) -> int:
    from benchmark.listing import describe, format_listing

    listing = describe()
    print(json.dumps(listing, indent=2) if args.json else format_listing(listing))
    return 0


def _show(args: argparse.Namespace) -> int:
    _check([args.mode], MODES, "mode")
    if args.finals:
        if args.instance < 0:
            raise UsageError(f"--instance must be >= 0, got {args.instance}")
        print(_lead_module("benchmark.show", "final_folds")(args.out, args.instance, args.mode))
        return 0
    if args.family is None:
        raise UsageError("--family is required (or --finals)")
    _check([args.family], FAMILY_IDS, "family")
    _check([args.split], SPLITS, "split")
    _check([args.mode], MODES, "mode")
    if args.instance < 0:
        raise UsageError(f"--instance must be >= 0, got {args.instance}")
    show = _lead_module("benchmark.show", "show")
    for path in show(args.family, args.instance, args.split, args.mode, args.out):
        print(path)
    return 0


def _run(args: argparse.Namespace, command: str) -> int:
    from benchmark.run.options import RunError, RunOptions, RunStopped
    from benchmark.run.runner import run

    options = RunOptions(
        policy=args.policy, checkpoint=args.checkpoint, policy_options=tuple(args.policy_arg),
        families=args.families, splits=args.splits,
        instances=args.instances, seed=args.seed, mode=args.mode, instructions=args.instructions,
        workers=args.workers, executor=args.executor, ray_address=args.ray_address, out=args.out,
        record=args.record, max_failures=args.max_failures,
        reference_cache=None if args.reference_cache.lower() == "none" else args.reference_cache,
        output="quiet" if args.quiet else "jsonl" if args.jsonl else "bar", command=command)
    try:
        run(options)
    except RunError as error:
        raise UsageError(str(error)) from None
    except RunStopped as error:
        print(f"bench: {error}", file=sys.stderr)
        return 1
    return 0


def _capacity(args: argparse.Namespace) -> int:
    from benchmark.run.capacity import measure_policy_capacity
    from benchmark.run.options import checked_checkpoint, load_checked_policy

    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    try:
        if args.config is not None:
            from policies.registry import resolve

            cls = resolve(args.policy)
            if not hasattr(cls, "untrained"):
                raise UsageError(f"policy {args.policy!r} has no network presets: --config is not accepted")
            policy = cls.untrained(args.config)
        else:
            policy = load_checked_policy(args.policy, checked_checkpoint(args.policy, args.checkpoint))
    except ValueError as error:   # RunError, PolicyLoadError, an unknown preset
        raise UsageError(str(error)) from None
    if policy.torch_module() is None:
        print(f"policy {args.policy!r} has no learned parameters (no torch module): nothing to measure")
        return 0
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UsageError("capacity needs torch: pip install 'langfold[torch]'") from None
    from tasks.env import TaskSpec

    # The probe observation: corner instance 0, seen split, picker mode (the robot is hidden from
    # observations, so the mode does not change what the network sees).
    capacity = measure_policy_capacity(policy, TaskSpec("corner", 0, "seen", "picker"), threads=args.threads)
    print(json.dumps(capacity.to_dict(), indent=2))
    return 0


def _report(args: argparse.Namespace, command: str) -> int:
    from pathlib import Path

    from benchmark.episodes import browser_episodes
    from benchmark.report.build import build_reports
    from benchmark.report.summary import SummaryError

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty() or done == total:
            end = "\n" if done == total else ""
            print(f"\rbench report: episodes for index.html {done}/{total}", end=end, file=sys.stderr, flush=True)

    try:
        written = build_reports([Path(d) for d in args.run_dirs], out, command,
                                episodes=lambda runs, folder: browser_episodes(runs, folder, args.images, progress,
                                                                               args.images_per_cell))
    except (SummaryError, FileNotFoundError) as error:
        raise UsageError(str(error)) from None
    except OSError as error:   # e.g. an output file that cannot be written
        raise UsageError(f"{error.filename}: {error.strerror}") from None
    for path in written:
        print(path)
    print(f"report: open {out / 'index.html'} in a browser (tables, figures, every episode); "
          f"Markdown and LaTeX tables beside it")
    return 0


def _validate(args: argparse.Namespace, command: str) -> int:
    from benchmark.run.options import RunError, RunStopped
    from benchmark.validate import ValidateOptions, validate

    if args.families is not None:
        _check(args.families, FAMILY_IDS, "family")
    if args.splits is not None:
        _check(args.splits, SPLITS, "split")
    _check([args.mode], MODES, "mode")
    if args.instances is not None and args.instances < 1:
        raise UsageError(f"--instances must be >= 1, got {args.instances}")
    options = ValidateOptions(families=args.families, splits=args.splits, mode=args.mode, instances=args.instances,
                              workers=args.workers, runs_root=args.runs_root, out=args.out, command=command,
                              tables_only=args.tables_only)
    try:
        met, _ = validate(options, sys.stdout)
    except RunError as error:
        raise UsageError(str(error)) from None
    except RunStopped as error:
        print(f"bench: {error}", file=sys.stderr)
        return 1
    return 0 if met else 1


def _collect(args: argparse.Namespace) -> int:
    # The one place the harness's CLI reaches into training/: inside the command, never at import.
    from training.demos import DemoFileError, collect, verify

    _check(args.families, FAMILY_IDS, "family")
    _check([args.mode], MODES, "mode")
    if args.demos < 1:
        raise UsageError(f"--demos must be >= 1, got {args.demos}")
    try:
        if not args.verify:
            collect(args.out, args.demos, args.families, args.mode, args.seed, args.workers, args.quiet)
        counts = verify(args.out, args.families)
    except DemoFileError as error:
        raise UsageError(str(error)) from None
    print(f"demonstrations: {args.out} (" + ", ".join(f"{family} {count}" for family, count in counts.items())
          + ", all verified; one HDF5 file per family); train on them: bench train --policy ours --data "
          f"{args.out} --out CHECKPOINT")
    return 0


def _predict(args: argparse.Namespace) -> int:
    from benchmark.predict import Intrinsics, PredictError, draw, predict, read_depth
    from benchmark.run.options import RunError, checked_checkpoint, load_checked_policy

    try:
        intrinsics = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
        depth = read_depth(args.depth)
        policy = load_checked_policy(args.policy, checked_checkpoint(args.policy, args.checkpoint),
                                     tuple(args.policy_arg))
        result = predict(policy, depth, args.instruction, intrinsics, args.table_depth)
    except (PredictError, RunError) as error:
        raise UsageError(str(error)) from None
    draw(depth, result, args.out)
    print(json.dumps(result, indent=2))
    print(f"picture: {args.out}")
    return 0


def _regress(args: argparse.Namespace, command: str) -> int:
    from benchmark.regress import regress
    from benchmark.run.options import RunError

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    try:
        return regress(args.policies, update=args.update, workers=args.workers, runs_root=args.runs_root,
                       record=args.record, command=command)
    except RunError as error:
        raise UsageError(str(error)) from None


TRAINABLE = ("edge-gnn", "ours", "ours-nograph")


def _train(args: argparse.Namespace, command: str) -> int:
    _check([args.policy], TRAINABLE, "trainable policy")
    for name in ("epochs", "variants", "batch_size", "threads", "demos", "holdout_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    from training.demos import DemoFileError
    from training.loop import TrainingInterrupted

    try:
        if args.policy == "edge-gnn":
            from training.edge_gnn import train_edge_gnn

            result = train_edge_gnn(args.data, args.out, epochs=args.epochs or 40, threads=args.threads,
                                    seed=args.seed, quiet=args.quiet)
        else:
            from training.ours import train_ours

            result = train_ours(args.data, args.out, use_graph=args.policy == "ours", config_name=args.config,
                                gnn_path=args.gnn, epochs=args.epochs or 60, variants=args.variants,
                                text_encoder=args.text_encoder, text_weights=args.text_weights,
                                batch_size=args.batch_size, lr=args.lr, seed=args.seed, threads=args.threads,
                                demos=args.demos, holdout_every=args.holdout_every, paraphrase=args.paraphrase,
                                rotation=args.rotation, hand_order=args.hand_order,
                                place_given_pick=args.place_given_pick, pick_reads_text=args.pick_reads_text,
                                place_reads_text=args.place_reads_text, pick_sees_patches=args.pick_sees_patches,
                                active_words=args.active_words, move_index=args.move_index,
                                place_toward_target=args.place_toward_target, precision=args.precision,
                                init=args.init, train_blocks=args.train_blocks, relabel=args.relabel,
                                cross_family=args.cross_family, oracle_states=args.oracle_states,
                                midway=args.midway, clauses=args.clauses,
                                reworded=args.reworded, particles=args.particles,
                                landmark_offsets=args.landmark_offsets, quiet=args.quiet,
                                command=command)
    except (DemoFileError, FileNotFoundError, ValueError) as error:
        raise UsageError(str(error)) from None
    except TrainingInterrupted as error:
        print(f"bench train: {error}", file=sys.stderr)
        return 130
    print(json.dumps(result, indent=2, default=str))
    stem = str(args.out).rsplit(".", 1)[0]
    if args.policy == "edge-gnn":
        print(f"checkpoint: {args.out} (log {stem}.log.jsonl); use it: bench train --policy ours --gnn {args.out} "
              "--out CHECKPOINT")
    else:
        print(f"checkpoint: {args.out} (training curve {stem}.png, log {stem}.log.jsonl); evaluate it: "
              f"bench run --policy {args.policy} --checkpoint {args.out}")
    return 0


def _speed(args: argparse.Namespace) -> int:
    if args.compare is not None:
        compare = _lead_module("benchmark.speed", "format_benchmark_comparison")
        try:
            print(compare(*args.compare))
        except (FileNotFoundError, ValueError, KeyError) as error:
            raise UsageError(f"--compare: {error}") from None
        return 0
    _check(args.families, FAMILY_IDS, "family")
    _check(args.modes, MODES, "mode")
    for name in ("instances", "repeats"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.workers is not None:
        if not all(w.isdigit() and int(w) >= 1 for w in args.workers):
            raise UsageError(f"--workers takes worker counts >= 1, comma-separated, got {','.join(args.workers)}")
        run_throughput = _lead_module("benchmark.speed", "run_throughput")
        format_throughput = _lead_module("benchmark.speed", "format_throughput")
        rows = run_throughput([int(w) for w in args.workers], list(args.families), args.modes[0], args.instances)
        print(format_throughput(rows))
        return 0
    run_speed = _lead_module("benchmark.speed", "run_speed")
    format_speed = _lead_module("benchmark.speed", "format_speed")
    print(format_speed(run_speed(list(args.families), list(args.modes), args.instances, args.repeats)))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = shlex.join(["bench", *argv])
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:   # argparse has printed its message (exit 2) or the help (exit 0)
        return int(exit_.code or 0)
    try:
        if args.command == "list":
            return _list(args)
        if args.command == "show":
            return _show(args)
        if args.command == "run":
            return _run(args, command)
        if args.command == "capacity":
            return _capacity(args)
        if args.command == "report":
            return _report(args, command)
        if args.command == "validate":
            return _validate(args, command)
        if args.command == "regress":
            return _regress(args, command)
        if args.command == "collect":
            return _collect(args)
        if args.command == "train":
            return _train(args, command)
        if args.command == "predict":
            return _predict(args)
        return _speed(args)
    except UsageError as error:
        print(f"bench {args.command}: error: {error}", file=sys.stderr)
        return 2
    except Unavailable as error:
        print(f"bench {args.command}: {error}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `bench list | head`: the reader left. Point stdout at devnull so the flush at exit is silent.
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("bench: interrupted (finished episodes are kept in the run's store)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
