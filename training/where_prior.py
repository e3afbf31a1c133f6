"""Fitting the instruction-only prior of policies/shared/where_prior.py on demonstrations.

Every policy step of a demonstration gives, per augmented view (the same pose-range turns and seen
paraphrases as `ours` trains on), each hand's pick and place in the cloth frame, for its step slot within
its sub-task. The prior depends on the words only, so it is evaluated once per distinct instruction and
fitted full-batch by Gaussian negative log-likelihood: a few seconds on a CPU.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from policies.shared.where_prior import HANDS, PICK, PLACE, SLOTS, WherePrior, cloth_frame, gaussian_log_density
from training.samples import Sample, augmentations


@dataclass
class PriorTargets:
    """Rows of (instruction index, cloth-frame targets (HANDS, KINDS, 2), which slots and hands they teach)."""
    texts: list[str]
    text_index: torch.Tensor     # (R,)
    targets: torch.Tensor        # (R, HANDS, KINDS, 2)
    slots: torch.Tensor          # (R, SLOTS) bool
    hands: torch.Tensor          # (R, HANDS) bool


def step_slots(samples: list[Sample]) -> list[int]:
    """Each sample's step index within its sub-task (0 for the first step of a sub-task, 1 for the next)."""
    counts: Counter = Counter()
    out = []
    for sample in samples:
        key = (sample.family, sample.instance, sample.subtask)
        out.append(counts[key])
        counts[key] += 1
    return out


def prior_targets(samples: list[Sample], instructions: list[list[str]], variants: int, seed: int,
                  rotation: str = "pose-range") -> PriorTargets:
    """Targets of every (sample, view); `instructions`: each sample's instruction per view (training.ours.paraphrases)."""
    from tasks.families import get_family

    slots = step_slots(samples)
    views = augmentations(samples, variants, seed, rotation)
    texts = sorted({t for row in instructions for t in row})
    index = {t: i for i, t in enumerate(texts)}
    rows: dict[str, list] = {"text_index": [], "targets": [], "slots": [], "hands": []}
    for sample, slot, transforms, phrasings in zip(samples, slots, views, instructions):
        steps = len(get_family(sample.family).subtasks[sample.subtask].steps)
        centroid, radius = cloth_frame(sample.mask)
        for transform, text in zip(transforms, phrasings):
            centre = transform.apply(centroid)
            points = np.stack([transform.apply(sample.pick_px), transform.apply(sample.place_px)], axis=1)
            rows["text_index"].append(index[text])
            rows["targets"].append(np.nan_to_num((points - centre) / radius))
            rows["slots"].append([True] * SLOTS if steps == 1 else [s == slot for s in range(SLOTS)])
            rows["hands"].append([True, sample.two_handed])
    return PriorTargets(texts, torch.tensor(rows["text_index"]), torch.tensor(np.asarray(rows["targets"]), dtype=torch.float32),
                        torch.tensor(rows["slots"]), torch.tensor(rows["hands"]))


def prior_loss(prior: WherePrior, text: torch.Tensor, text_mask: torch.Tensor, rows: PriorTargets) -> torch.Tensor:
    """Mean negative log-likelihood of the taught (slot, hand, kind) targets."""
    mean, log_sigma = prior(text, text_mask)
    mean, log_sigma = mean[rows.text_index], log_sigma[rows.text_index]          # (R, S, H, K, 2)
    nll = -gaussian_log_density(rows.targets[:, None], mean, log_sigma)         # (R, S, H, K)
    taught = (rows.slots[:, :, None] & rows.hands[:, None, :]).float()[..., None].expand_as(nll)
    return (nll * taught).sum() / taught.sum()


def fit_prior(text: torch.Tensor, text_mask: torch.Tensor, rows: PriorTargets, validation: tuple | None = None,
              steps: int = 1500, lr: float = 1e-2, weight_decay: float = 1e-3, seed: int = 0) -> tuple[WherePrior, list[dict[str, Any]]]:
    """Full-batch AdamW on the rows; `validation`: (text, text_mask, rows) scored every 100 steps."""
    torch.manual_seed(seed)
    prior = WherePrior(text.shape[-1])
    optimiser = torch.optim.AdamW(prior.parameters(), lr=lr, weight_decay=weight_decay)
    log = []
    for step in range(steps):
        loss = prior_loss(prior, text, text_mask, rows)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if (step + 1) % 100 == 0 or step + 1 == steps:
            entry = {"step": step + 1, "loss": float(loss)}
            if validation is not None:
                with torch.no_grad():
                    entry["validation_loss"] = float(prior_loss(prior, *validation))
            log.append(entry)
    return prior.eval(), log

