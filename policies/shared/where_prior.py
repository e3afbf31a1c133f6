"""Where the words put each hand's pick and place: a prior from the instruction alone.

The Transformer of `ours` reads the words and the cloth together, and where a state was only ever followed
by one sub-task in the demonstrations it does that sub-task whatever the words say (docs/learned_policies.md,
"Why the unseen tasks score zero"). This prior reads the words only. Every output coordinate has its own
attention over the instruction's tokens, so the horizontal coordinate can be read from "left"/"right" and
the vertical one from "top"/"bottom" or "sleeve", wherever in the sentence they stand; a position never
demonstrated as a whole ("the bottom-right corner" of the corner fold, "the left sleeve") can then be put
together from words that were.

Positions are in the cloth's image frame: pixels relative to the cloth mask's centroid, divided by the
mask's RMS radius, so one prior serves every cloth size and image size. Each output is a Gaussian (a mean
and a log standard deviation per coordinate) for each step slot of a sub-task (its first and second
step; a one-step sub-task trains both), hand and kind (pick, place). The policy adds the log density,
a mixture over the slots, to its candidates' logits (`log_density`).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

SLOTS, HANDS, KINDS = 2, 2, 2          # step slots of a sub-task; hands; pick and place
PICK, PLACE = 0, 1
MIN_LOG_SIGMA = math.log(0.05)         # a floor, in RMS radii: no prior is sharper than 5 % of the cloth


def cloth_frame(mask: np.ndarray) -> tuple[np.ndarray, float]:
    """(centroid (u, v) in pixels, RMS radius in pixels) of a cloth mask (H, W)."""
    v, u = np.nonzero(mask)
    if u.size == 0:
        raise ValueError("the cloth mask is empty: no cloth in view to place a prior on")
    centroid = np.array([u.mean(), v.mean()])
    radius = float(np.sqrt(((u - centroid[0]) ** 2 + (v - centroid[1]) ** 2).mean()))
    return centroid, max(radius, 1.0)


class WherePrior(nn.Module):
    """Instruction tokens (B, L, width) and mask (B, L) -> Gaussian means and log standard deviations,
    each (B, SLOTS, HANDS, KINDS, 2), in the cloth frame (`cloth_frame`)."""

    def __init__(self, text_width: int):
        super().__init__()
        self.outputs = SLOTS * HANDS * KINDS * 2
        self.attention = nn.Linear(text_width, self.outputs)
        self.mean = nn.Parameter(torch.zeros(self.outputs, text_width))
        self.mean_bias = nn.Parameter(torch.zeros(self.outputs))
        self.log_sigma = nn.Parameter(torch.zeros(self.outputs, text_width))
        self.log_sigma_bias = nn.Parameter(torch.zeros(self.outputs))

    def forward(self, text: torch.Tensor, text_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        scores = self.attention(text).masked_fill(~text_mask[..., None], float("-inf"))   # (B, L, outputs)
        pooled = torch.einsum("blo,bld->bod", scores.softmax(dim=1), text)                # (B, outputs, width)
        shape = (text.shape[0], SLOTS, HANDS, KINDS, 2)
        mean = ((pooled * self.mean).sum(-1) + self.mean_bias).reshape(shape)
        log_sigma = ((pooled * self.log_sigma).sum(-1) + self.log_sigma_bias).clamp(min=MIN_LOG_SIGMA).reshape(shape)
        return mean, log_sigma


def gaussian_log_density(points: torch.Tensor, mean: torch.Tensor, log_sigma: torch.Tensor) -> torch.Tensor:
    """log N(points; mean, diag(sigma^2)) summed over the last (coordinate) axis; broadcasting."""
    z = (points - mean) / log_sigma.exp()
    return (-0.5 * z.square() - log_sigma - 0.5 * math.log(2 * math.pi)).sum(-1)


def log_density(mean: torch.Tensor, log_sigma: torch.Tensor, kind: int, points: torch.Tensor,
                slot_weights: torch.Tensor | None = None) -> torch.Tensor:
    """The prior's log density of every candidate point for each hand: `points` (B, N, 2) in the cloth
    frame, `mean`/`log_sigma` from `WherePrior`; a mixture over the slots, equally weighted or by
    `slot_weights` (B, SLOTS, HANDS), e.g. how well each slot explains the chosen picks. -> (B, HANDS, N)."""
    per_slot = gaussian_log_density(points[:, None, None], mean[:, :, :, kind, None], log_sigma[:, :, :, kind, None])
    weights = (torch.full(mean.shape[:3], 1.0 / SLOTS, dtype=mean.dtype, device=mean.device)
               if slot_weights is None else slot_weights)
    return torch.logsumexp(per_slot + weights.clamp_min(1e-12).log()[..., None], dim=1)


def slot_posterior(mean: torch.Tensor, log_sigma: torch.Tensor, picks: torch.Tensor) -> torch.Tensor:
    """Which step slot the chosen picks (B, HANDS, 2; cloth frame) belong to, from hand 0's pick: (B, SLOTS,
    HANDS), the same weights for both hands, so that a pick of the second step is placed as the second step."""
    per_slot = gaussian_log_density(picks[:, None, :1], mean[:, :, :1, PICK], log_sigma[:, :, :1, PICK])  # (B, S, 1)
    return per_slot.softmax(dim=1).expand(-1, -1, HANDS)
