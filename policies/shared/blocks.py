"""Small torch building blocks the learned policies share (imported only by their modeling modules).

- :class:`Encoder`: a pre-LN Transformer encoder (ViT style: qkv without bias, GELU MLP), whose
  attention goes through ``scaled_dot_product_attention`` so FLOP counting can force the math kernel;
- :class:`PointHead`: where to act, over a set of candidate tokens that each stand at a known pixel
  (graph nodes, image patches): one logit per candidate and hand, plus a sub-candidate offset in pixels,
  so that the chosen point is as precise as the regression, not as coarse as the candidates;
- :class:`TextReader`: candidate tokens reading the instruction's tokens (cross-attention) before a
  head scores them, so a word can choose a candidate directly rather than only through the encoder;
- :class:`ActiveWords`: which of the instruction's tokens describe the move to make now (a triangle
  instruction names two folds), so that the readers can weigh those words over the rest;
- :class:`RelativePointHead`: a PointHead whose candidates are also told where they lie relative to a
  given point of their hand (the place relative to its pick, as Transporter networks and CLIPort
  condition the place on the pick);
- :class:`TowardTargetHead`: the place as the oracle's move, a fraction gamma of the way from the pick to a
  target point chosen knowing what was picked but not where;
- :func:`fourier_features`: continuous pixel positions as features (for tokens that are not on a grid);
- :func:`point_loss` and :func:`landmark_offset_loss`: what the heads learn from.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        batch, tokens, dim = x.shape
        q, k, v = self.qkv(x).view(batch, tokens, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        mask = None if key_padding is None else ~key_padding[:, None, None, :]   # True: attend
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(batch, tokens, dim))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attention = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))

    def forward(self, x: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attention(self.norm1(x), key_padding)
        return x + self.mlp(self.norm2(x))


class TextReader(nn.Module):
    """Pre-LN cross-attention from candidate tokens (B, C, D) into text tokens (B, T, D), added to the
    candidates. Its output projection starts at zero, so a reader added to a trained network leaves that
    network's outputs as they were until it is trained."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm_query, self.norm_text = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.query = nn.Linear(dim, dim, bias=False)
        self.key_value = nn.Linear(dim, 2 * dim, bias=False)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, candidates: torch.Tensor, text: torch.Tensor, text_padding: torch.Tensor,
                text_logits: torch.Tensor | None = None) -> torch.Tensor:
        """`text_padding` (B, T) is True on text tokens to ignore (at least one must be kept per row).
        `text_logits` (B, T): each token is weighed by its sigmoid (ActiveWords), i.e. log-sigmoid is
        added to its attention scores; a token at -20 is all but left out, equal logits change nothing."""
        batch, count, dim = candidates.shape
        per_head = dim // self.heads
        q = self.query(self.norm_query(candidates)).view(batch, count, self.heads, per_head).transpose(1, 2)
        k, v = self.key_value(self.norm_text(text)).view(batch, -1, 2, self.heads, per_head).permute(2, 0, 3, 1, 4)
        if text_logits is None:
            mask = ~text_padding[:, None, None, :]
        else:
            bias = F.logsigmoid(text_logits.float()).masked_fill(text_padding, float("-inf"))
            mask = bias[:, None, None, :].to(q.dtype)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return candidates + self.out(y.transpose(1, 2).reshape(batch, count, dim))


class ActiveWords(nn.Module):
    """A logit per instruction token: does this token describe the move to make now? The text tokens
    first read the observation's tokens (a TextReader with the roles turned round: text queries, scene
    keys), since which clause is due shows in the cloth: before a triangle's first diagonal its first
    clause, after it the second. Trained on clause labels (training.ours.clause_labels); its logits
    start equal (bias 4, zero weights), so a reader weighing words by them starts as it was. Its own
    reader's projection does not start at zero: with both at zero neither would get a gradient from the
    scene at first, and a first training left the clause after a first diagonal undecided."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.reader = TextReader(dim, heads)
        self.reader.out.reset_parameters()
        self.norm = nn.LayerNorm(dim)
        self.logit = nn.Linear(dim, 1)
        nn.init.zeros_(self.logit.weight)
        nn.init.constant_(self.logit.bias, 4.0)

    def forward(self, text: torch.Tensor, scene: torch.Tensor, scene_padding: torch.Tensor) -> torch.Tensor:
        """text (B, T, D), scene (B, S, D) with `scene_padding` (B, S) True on tokens to ignore -> (B, T)."""
        return self.logit(self.norm(self.reader(text, scene, scene_padding))).squeeze(-1)


class Encoder(nn.Module):
    """`depth` pre-LN blocks and a final LayerNorm; `key_padding` (B, T) is True on tokens to ignore."""

    def __init__(self, dim: int, depth: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, key_padding)
        return self.norm(x)


def fourier_features(uv: torch.Tensor, size: int, bands: int = 8) -> torch.Tensor:
    """(..., 2) pixel positions in an image of `size` pixels as (..., 4 * bands) sines and cosines,
    from a wavelength of twice the image down to 2**(1 - bands) of it."""
    scaled = uv / size * math.pi
    frequencies = 2.0 ** torch.arange(bands, dtype=uv.dtype, device=uv.device)
    angles = scaled[..., None] * frequencies                      # (..., 2, bands)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


class PointHead(nn.Module):
    """Per candidate token and hand: a logit (which candidate) and an offset from the candidate's pixel to
    the point, in units of `offset_scale_px` pixels."""

    def __init__(self, dim: int, hands: int = 2, offset_scale_px: float = 16.0):
        super().__init__()
        self.hands, self.offset_scale_px = hands, offset_scale_px
        self.norm = nn.LayerNorm(dim)
        self.logits = nn.Linear(dim, hands)
        self.offsets = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2 * hands))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, C, D) -> logits (B, hands, C), offsets (B, hands, C, 2) in pixels."""
        x = self.norm(tokens)
        batch, candidates, _ = x.shape
        offsets = self.offsets(x).view(batch, candidates, self.hands, 2).permute(0, 2, 1, 3)
        return self.logits(x).transpose(1, 2), offsets * self.offset_scale_px


class RelativePointHead(nn.Module):
    """A :class:`PointHead` whose hand h scores every candidate knowing the candidate's displacement from
    the point `given_px[:, h]` (Fourier features, finest period an eighth of the image): a fold's place is a
    relation to its pick (the opposite corner, the body beside the sleeve), which independent heads can
    only reach through the words. Same outputs as PointHead."""

    def __init__(self, dim: int, image_size: int, hands: int = 2, offset_scale_px: float = 16.0,
                 bands: int = 5):
        super().__init__()
        self.hands, self.image_size, self.offset_scale_px, self.bands = hands, image_size, offset_scale_px, bands
        self.norm = nn.LayerNorm(dim)
        self.token = nn.Linear(dim, dim)
        self.relative = nn.Linear(4 * bands, dim)
        self.hand = nn.Parameter(torch.randn(hands, dim) * 0.02)
        self.out = nn.Sequential(nn.GELU(), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 3))

    def forward(self, tokens: torch.Tensor, anchors_px: torch.Tensor,
                given_px: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, C, D), anchors_px (B, C, 2), given_px (B, hands, 2) -> logits (B, hands, C),
        offsets (B, hands, C, 2) in pixels."""
        displacement = anchors_px[:, None, :, :] - given_px[:, :, None, :]             # (B, hands, C, 2)
        x = (self.token(self.norm(tokens))[:, None]
             + self.relative(fourier_features(displacement, self.image_size, self.bands).to(tokens.dtype))
             + self.hand[None, :, None, :])
        y = self.out(x)
        return y[..., 0], y[..., 1:] * self.offset_scale_px


class TowardTargetHead(nn.Module):
    """The place of hand h as a move toward a target: place = pick + gamma_h * (target_h - pick), the
    oracle's own rule (tasks.families.Move). Each candidate is scored as hand h's target knowing the token
    of the candidate hand h picked (what was picked, not where: "the far corner of the corner picked" is
    then one step), never the pick's position, and a linear map of the pooled head tokens gives each
    hand's gamma (starting at 1). So a fold learned for some picks carries to another pick with the same
    target and fraction: the corner fold's unseen corner goes 0.9 of the way to the centre as the three
    seen ones do, where a place scored by its displacement from the pick (RelativePointHead) had only
    seen that corner go to the far corner."""

    def __init__(self, dim: int, pooled_dim: int, hands: int = 2, offset_scale_px: float = 16.0):
        super().__init__()
        self.hands, self.offset_scale_px = hands, offset_scale_px
        self.norm, self.picked_norm = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.token, self.picked = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.out = nn.Sequential(nn.GELU(), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 3))
        self.gamma = nn.Sequential(nn.LayerNorm(pooled_dim), nn.Linear(pooled_dim, hands))
        nn.init.zeros_(self.gamma[1].weight)
        nn.init.ones_(self.gamma[1].bias)

    def forward(self, tokens: torch.Tensor, pooled: torch.Tensor,
                picked: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tokens (B, C, D), pooled (B, P), picked (B, hands, D) the token of each hand's picked candidate ->
        the targets' logits (B, hands, C) and offsets (B, hands, C, 2) in pixels, and gamma (B, hands)."""
        x = self.token(self.norm(tokens))[:, None] + self.picked(self.picked_norm(picked))[:, :, None]
        y = self.out(x)
        return y[..., 0], y[..., 1:] * self.offset_scale_px, self.gamma(pooled)


def toward(picks_px: torch.Tensor, targets_px: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """(B, hands, 2): each hand's place, `gamma` (B, hands) of the way from its pick to its target."""
    return picks_px + gamma[..., None].to(targets_px.dtype) * (targets_px - picks_px)


def gamma_loss(gamma: torch.Tensor, gamma_target: torch.Tensor, picks_px: torch.Tensor, targets_px: torch.Tensor,
               offset_scale_px: float) -> torch.Tensor:
    """(B, hands): gamma's error as the place error it makes on the way from the pick to the target, in units
    of `offset_scale_px` and weighted as point_loss weighs an offset's error (a 1 % error over 100 px costs
    as a 1 px offset error)."""
    distance = (targets_px - picks_px).norm(dim=-1) / offset_scale_px
    error = (gamma - gamma_target) * distance
    return 10.0 * F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none", beta=0.05)


def choose_points(logits: torch.Tensor, offsets: torch.Tensor, anchors_px: torch.Tensor,
                  valid: torch.Tensor) -> torch.Tensor:
    """The point of each hand: its best valid candidate's pixel plus that candidate's offset, (B, hands, 2)."""
    logits = logits.masked_fill(~valid[:, None, :], float("-inf"))
    best = logits.argmax(dim=-1)                                              # (B, hands)
    anchor = torch.gather(anchors_px, 1, best[..., None].expand(-1, -1, 2))   # (B, hands, 2)
    offset = torch.gather(offsets, 2, best[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    return anchor + offset


def point_loss(logits: torch.Tensor, offsets: torch.Tensor, anchors_px: torch.Tensor, valid: torch.Tensor,
               targets_px: torch.Tensor, sigma_px: float, offset_scale_px: float) -> torch.Tensor:
    """Per sample and hand (B, hands): cross-entropy against a Gaussian over candidates around the target
    (sigma_px), plus the offsets' smooth L1 error weighted by that Gaussian, so the candidates the head is
    likely to choose learn to reach the exact point."""
    distance2 = ((anchors_px[:, None, :, :] - targets_px[:, :, None, :]) ** 2).sum(-1)   # (B, hands, C)
    weights = torch.where(valid[:, None, :], -distance2 / (2 * sigma_px ** 2), torch.full_like(distance2, -1e9))
    soft_target = weights.softmax(dim=-1)
    log_p = logits.masked_fill(~valid[:, None, :], -1e9).log_softmax(dim=-1)
    cross_entropy = -(soft_target * log_p).sum(-1)
    wanted = (targets_px[:, :, None, :] - anchors_px[:, None, :, :]) / offset_scale_px
    error = F.smooth_l1_loss(offsets / offset_scale_px, wanted, reduction="none", beta=0.05).sum(-1)
    return cross_entropy + 10.0 * (soft_target * error).sum(-1)


def landmark_offset_loss(offsets: torch.Tensor, anchors_px: torch.Tensor, valid: torch.Tensor,
                         landmarks_px: torch.Tensor, landmark_valid: torch.Tensor, sigma_px: float,
                         offset_scale_px: float) -> torch.Tensor:
    """Per sample (B,): every candidate's offsets, in every hand, against the way to its nearest landmark
    (landmarks_px (B, M, 2), landmark_valid (B, M)), weighted by a Gaussian of that distance (sigma_px) and
    averaged over the weights. `point_loss` teaches offsets only around the demonstrated targets, so a
    candidate the words choose for a part never picked in its context (the corner fold's bottom-right
    corner) had an untrained offset and took a neighbouring vertex; this teaches every candidate near any
    graspable landmark to reach it exactly, whatever the instruction."""
    distance2 = ((anchors_px[:, :, None, :] - landmarks_px[:, None, :, :]) ** 2).sum(-1)        # (B, C, M)
    distance2 = distance2.masked_fill(~landmark_valid[:, None, :], float("inf"))
    nearest2, index = distance2.min(dim=-1)                                                     # (B, C)
    target = torch.gather(landmarks_px, 1, index[..., None].expand(-1, -1, 2))                  # (B, C, 2)
    weight = torch.where(valid & torch.isfinite(nearest2), torch.exp(-nearest2.clamp_max(1e6) / (2 * sigma_px ** 2)),
                         torch.zeros_like(nearest2))
    wanted = ((target - anchors_px) / offset_scale_px)[:, None]                                 # (B, 1, C, 2)
    error = F.smooth_l1_loss(offsets / offset_scale_px, wanted.expand_as(offsets), reduction="none", beta=0.05).sum(-1)
    hands = offsets.shape[1]
    return (weight[:, None] * error).sum((1, 2)) / (hands * weight.sum(-1)).clamp_min(1e-6)
