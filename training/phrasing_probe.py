"""How a trained `ours` / `ours-nograph` checkpoint's picks depend on the phrasing, without a simulator.

    python -m training.phrasing_probe CHECKPOINT [--data data/demos]

Every held-out demonstrated state (the instances `bench train` validates on) is read with up to 12
phrasings of its sub-task from the seen and from the unseen-instructions split (evenly spaced in each
list); for each split the table gives the share of hands whose pick takes the oracle's vertex
(training.ours.evaluate_actions), per family. A gap between
the two columns is the network losing the sub-task under an unfamiliar sentence, measured in a minute
rather than in a 20-minute `bench run`. It reads the evaluation split's sentences, so it is a diagnosis,
never a training signal.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from tasks.instructions import instructions_for
from training.demos import dataset_files, read_demonstrations
from training.samples import Sample, split_samples

SPLITS = ("seen", "unseen-instructions")
PHRASINGS_PER_SUBTASK = 12   # at most, per split: a sub-task has 8-16 unseen-instruction phrasings, 24-64 seen


def _rephrased(samples: list[Sample], split: str) -> list[Sample]:
    out = []
    for sample in samples:
        phrasings = instructions_for(sample.family, sample.subtask, split)
        chosen = np.linspace(0, len(phrasings) - 1, min(len(phrasings), PHRASINGS_PER_SUBTASK)).round().astype(int)
        out += [replace(sample, instruction=phrasings[i].text) for i in chosen]
    return out


def probe(checkpoint: str, data: str, threads: int = 2, holdout_every: int = 10) -> dict[str, dict[str, float]]:
    """{split: {family: share of hands taking the oracle's vertex}} over the held-out states (every
    `holdout_every`-th instance, as `bench train --holdout-every` held them out)."""
    from policies.learned.ours.modeling import build_model, read_checkpoint
    from policies.shared.text import load_text_encoder
    from training.ours import build_tensors, evaluate_actions

    torch.set_num_threads(threads)
    model = build_model(read_checkpoint(checkpoint), checkpoint).eval()
    encoder = load_text_encoder(model.config.text_encoder)
    demonstrations = [d for path in dataset_files(data) for d in read_demonstrations(path)]
    _, held_out = split_samples(demonstrations, holdout_every)
    out: dict[str, dict[str, float]] = {}
    for split in SPLITS:
        samples = _rephrased(held_out, split)
        metrics = evaluate_actions(model, build_tensors(samples, model.config, 1, 0, encoder, model.gnn), samples, 1)
        out[split] = {family: m["pick_takes_oracle_vertex"] for family, m in metrics["per_family"].items()}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", default="data/demos")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--holdout-every", type=int, default=10, help="as the checkpoint's training held out")
    args = parser.parse_args(argv)
    result = probe(args.checkpoint, args.data, args.threads, args.holdout_every)
    families = list(result[SPLITS[0]])
    print("| phrasings | " + " | ".join(families) + " |")
    print("|---|" + "---|" * len(families))
    for split, rates in result.items():
        print(f"| {split} | " + " | ".join(f"{100 * rates[f]:.1f}" for f in families) + " |")


if __name__ == "__main__":
    main()
