"""Training `ours` and `ours-nograph` by behaviour cloning on oracle demonstrations.

    bench train --policy ours --data data/demos --gnn data/checkpoints/edge_gnn.pt --out data/checkpoints/ours.pt

1. Samples (training.samples) are split by instance into training and validation.
2. Every training sample is seen under `variants` fixed augmentations (the first the identity), drawn
   once from the seed: the images, targets and (for `ours`) the graphs and the frozen GNN's node features
   are computed once, so an epoch costs only the Transformer.
3. The loop (training.loop) minimises the pick and place losses (policies.shared.blocks.point_loss; a
   two-handed step's hands in the oracle's order, see action_loss) and the two-handed BCE. A place
   conditioned on its pick (`place_given_pick`) is taught from the oracle's pick, jittered by PICK_JITTER_PX.
4. The classifiers (`success`, the paper's, and `completes`) are then trained on the frozen network's head
   tokens: before a sub-task's step the instruction is not done, after its last step it is.
5. The checkpoint carries the configuration, the dataset hash, the simulator, the text encoder, the
   validation metrics and the training's own record.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from policies.learned.ours.configuration import OursConfig, preset
from policies.learned.ours.modeling import (OursModel, file_sha256, graph_arrays, image_channels, round_to_half,
                                            save_checkpoint)
from policies.shared.blocks import gamma_loss, landmark_offset_loss, point_loss
from policies.shared.hardware import cpu_kind
from policies.shared.observation import image_input, lift_pixel
from training.demos import dataset_files, dataset_hash, read_demonstrations
from training.loop import LoopConfig, plot_log, train, uses_bf16
from training.samples import Sample, augmentations, first_clause, split_samples, step_gammas, view

GRASP_THRESHOLD_M = 0.02    # tasks.primitive.PrimitiveConfig: the gripper takes the nearest vertex within this
# A place conditioned on its pick learns from the oracle's pick, moved by this much (network pixels, per
# row and hand, fixed for the run): a policy's own picks are ~1 px off (validation's median ~2.5 mm).
PICK_JITTER_PX = 1.0
MAX_LANDMARKS = 8          # graspable landmarks per view (training.samples.graspable_landmarks: at most 6 now)


class Tensors:
    """A set of network inputs and targets, one row per (sample, variant)."""

    def __init__(self, rows: dict[str, torch.Tensor], text: torch.Tensor, text_mask: torch.Tensor):
        self.rows, self.text, self.text_mask = rows, text, text_mask

    def __len__(self) -> int:
        return len(self.rows["text_index"])

    def cache_prefix(self, model: OursModel, blocks: int, chunk: int = 64) -> None:
        """Every row's tokens after the network's first `blocks` (frozen) encoder blocks, kept in float32 so
        that training on them is training on the full network's own activations. They replace the inputs
        they were computed from (`inputs` no longer serves these rows): the cached tokens are most of a
        fine-tuning's memory, so they are written in place, never held twice."""
        prefix = padding = None
        with torch.no_grad():
            for index in torch.arange(len(self)).split(chunk):
                inputs = self.inputs(index)
                inputs.pop("moves_made")    # read after the encoder (OursModel.decode)
                t, p = model.embed(**inputs, blocks=blocks)
                if prefix is None:
                    prefix = torch.empty((len(self), *t.shape[1:]), dtype=torch.float32)
                    padding = torch.empty((len(self), *p.shape[1:]), dtype=torch.bool)
                prefix[index], padding[index] = t.float(), p
        for name in ("image", "node_features"):
            self.rows.pop(name, None)
        self.rows["prefix"], self.rows["padding"] = prefix, padding

    def inputs(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        rows = self.rows
        words = rows["text_index"][index]
        batch = {"image": rows["image"][index].float(), "text": self.text[words], "text_mask": self.text_mask[words],
                 "moves_made": rows["moves_made"][index]}
        if "node_features" in rows:
            batch.update(node_features=rows["node_features"][index].float(), node_uv=rows["node_uv"][index],
                         node_valid=rows["node_valid"][index])
        return batch


_THEN = re.compile(r"\bthen\b", flags=re.IGNORECASE)


def clause_labels(text: str, step: int, steps: int, encoder) -> np.ndarray:
    """(T,) per token of `text` as `encoder` reads it (its max_tokens positions): 1 where the token belongs
    to the clause of step `step` of a sub-task of `steps` steps, 0 where to another clause, -1 where unknown
    or padding (left out of the loss). One step: every token is the move's. Two steps (the triangle's two
    diagonals): the clauses before and after the first "then"; every seen phrasing of a two-step sub-task and
    every rewording of one (training.rewording.JOINERS) joins them so, and a sentence without it is unknown.
    The encoder's first and last tokens (MiniLM's [CLS] and [SEP], CLIP's start and end) count as the
    move's: always weighed in."""
    mask = encoder.encode(text).mask
    labels = np.where(mask, 1.0, -1.0).astype(np.float32)
    if steps == 1:
        return labels
    joiner = _THEN.search(text)
    if steps != 2 or joiner is None:
        return np.full_like(labels, -1.0)
    length = int(mask.sum())
    # The words before "then" tokenise alike alone and in the sentence (both split at the space before it).
    first_clause = int(encoder.encode(text[:joiner.start()].rstrip()).mask.sum()) - 2
    position = np.arange(len(mask))
    labels[(position >= 1) & (position <= first_clause)] = float(step == 0)
    labels[(position > first_clause) & (position < length - 1)] = float(step == 1)
    return labels


def _text_table(texts: list[str], encoder) -> tuple[dict[str, int], torch.Tensor, torch.Tensor]:
    texts = sorted(set(texts))
    tokens, mask = encoder.encode_batch(texts)
    return {t: i for i, t in enumerate(texts)}, torch.from_numpy(tokens), torch.from_numpy(mask)


def paraphrases(samples: list[Sample], variants: int, seed: int, reworded: float = 0.0,
                particles: bool = False) -> list[list[str]]:
    """The instruction of every (sample, variant): the demonstration's own for the first variant, for the
    others a seen phrasing of the same sub-task drawn from a seeded generator. Each demonstrated step
    thus teaches several ways of saying it, all from the seen split's templates (the unseen-instruction
    split's templates are never drawn). A fraction `reworded` of those other variants is then passed
    through training.rewording.reword (its own generator, so the phrasings drawn do not change), with
    its phrasal verbs when `particles`."""
    from tasks.instructions import instructions_for
    from training.rewording import reword

    rng = np.random.Generator(np.random.PCG64([seed, 7]))
    noise = np.random.Generator(np.random.PCG64([seed, 11]))
    out = []
    for sample in samples:
        pool = [i.text for i in instructions_for(sample.instruction_family, sample.subtask, "seen")] or [sample.instruction]
        if sample.single_move:   # a move named alone is paraphrased by the other phrasings' first clauses
            pool = [first_clause(t) for t in pool]
        texts = [sample.instruction] + [pool[int(rng.integers(len(pool)))] for _ in range(variants - 1)]
        if reworded > 0:
            texts = texts[:1] + [reword(t, noise, particles) if noise.random() < reworded else t for t in texts[1:]]
        out.append(texts)
    return out


def build_tensors(samples: list[Sample], config: OursConfig, variants: int, seed: int, encoder, gnn,
                  after: bool = False, paraphrase: bool = False, rotation: str = "pose-range",
                  reworded: float = 0.0, particles: bool = False) -> Tensors:
    """Inputs and targets of every sample under `variants` augmentations (the first: none; `rotation`:
    training.samples.ROTATIONS); with `paraphrase`, each augmented variant also reads another seen phrasing
    of its sub-task (a fraction `reworded` of them reworded); with `after`, the observations after each step
    instead (for the success classifier, one variant)."""
    from policies.shared.edge_gnn import graph_batch
    from tasks.families import get_family

    instructions = (paraphrases(samples, variants, seed, reworded, particles) if paraphrase
                    else [[s.instruction] * variants for s in samples])
    index, text, text_mask = _text_table([t for texts in instructions for t in texts], encoder)
    views = augmentations(samples, variants, seed, rotation)
    rows: dict[str, list] = {k: [] for k in ("image", "text_index", "pick_px", "place_px", "hands", "completes",
                                             "success", "node_uv", "node_valid", "graphs", "landmark_px",
                                             "active_words", "moves_made", "place_gamma")}
    scale = config.image_size / samples[0].camera.width
    for sample, texts, transforms in zip(samples, instructions, views):
        for transform, instruction in zip(transforms, texts):
            seen = view(sample, transform, after=after)
            image = image_input(seen, config.image_size)
            rows["image"].append(torch.from_numpy(image_channels(image.heights, image.mask)).half())
            rows["text_index"].append(index[instruction])
            rows["pick_px"].append(np.nan_to_num(seen.pick_px * scale, nan=0.0))
            rows["place_px"].append(np.nan_to_num(seen.place_px * scale, nan=0.0))
            landmarks = np.full((MAX_LANDMARKS, 2), np.nan)
            if seen.landmark_px is not None:
                landmarks[:len(seen.landmark_px)] = seen.landmark_px[:MAX_LANDMARKS] * scale
            rows["landmark_px"].append(landmarks)
            rows["hands"].append(2 if sample.two_handed else 1)
            rows["moves_made"].append(sample.subtask_step)
            rows["place_gamma"].append(step_gammas(sample))
            rows["completes"].append(sample.completes and not after)
            rows["success"].append(after and sample.completes)
            if config.active_words:
                steps = 1 if sample.single_move else len(get_family(sample.instruction_family).subtasks[sample.subtask].steps)
                rows["active_words"].append(clause_labels(instruction, sample.subtask_step, steps, encoder))
            if config.use_graph:
                graph, node_uv = graph_arrays(seen.points, seen.camera, config.nodes, config.image_size)
                rows["graphs"].append(graph)
                rows["node_uv"].append(node_uv)
                rows["node_valid"].append(graph.valid)
    out = {"image": torch.stack(rows["image"]), "text_index": torch.tensor(rows["text_index"]),
           "pick_px": torch.tensor(np.asarray(rows["pick_px"]), dtype=torch.float32),
           "place_px": torch.tensor(np.asarray(rows["place_px"]), dtype=torch.float32),
           "hands": torch.tensor(rows["hands"]), "moves_made": torch.tensor(rows["moves_made"], dtype=torch.long),
           "place_gamma": torch.tensor(np.asarray(rows["place_gamma"]), dtype=torch.float32),
           "completes": torch.tensor(rows["completes"], dtype=torch.float32),
           "success": torch.tensor(rows["success"], dtype=torch.float32)}
    landmarks = torch.tensor(np.asarray(rows["landmark_px"]), dtype=torch.float32)
    out.update(landmark_px=torch.nan_to_num(landmarks, nan=0.0), landmark_valid=~torch.isnan(landmarks[..., 0]))
    if config.active_words:
        out["active_words"] = torch.tensor(np.asarray(rows["active_words"]), dtype=torch.float32)
    if config.use_graph:
        features = []
        with torch.inference_mode():
            for first in range(0, len(rows["graphs"]), 64):
                features.append(gnn.node_features(graph_batch(rows["graphs"][first:first + 64])).half())
        out.update(node_features=torch.cat(features), node_uv=torch.tensor(np.asarray(rows["node_uv"])),
                   node_valid=torch.tensor(np.asarray(rows["node_valid"])))
    return Tensors(out, text, text_mask)


HAND_ORDERS = ("oracle", "either")


def action_loss(out: dict[str, torch.Tensor], pick_px: torch.Tensor, place_px: torch.Tensor, hands: torch.Tensor,
                config: OursConfig, hand_order: str = "oracle", landmarks: tuple[torch.Tensor, torch.Tensor] | None = None,
                landmark_weight: float = 0.0, active_words: torch.Tensor | None = None,
                place_gamma: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Pick and place losses plus the two-handed BCE; batch means. A two-handed step's hands are scored
    in the oracle's order (`hand_order="oracle"`: its sub-task's moves, named in the cloth's own frame,
    so the order turns with the cloth) or under the better of the two assignments ("either", the earlier
    checkpoints'). "either" lets each view settle on its own assignment: once views turn the cloth by up
    to 160 degrees, the two heads learned a mixture and picked one corner of each edge. With
    `landmark_weight`, the pick offsets also learn to reach the nearest of `landmarks` (pixels, valid)
    from every candidate near one (policies.shared.blocks.landmark_offset_loss). `active_words` (B, T): the
    clause labels (clause_labels) that ActiveWords' logits learn, by BCE over the known tokens. A place
    toward a target (`place_toward_target`) learns the target the oracle's move aimed at, recovered from its
    pick, place and `place_gamma` (B, 2; training.samples.step_gammas), and the gamma."""
    def per_hand(pick: torch.Tensor, place: torch.Tensor, gamma: torch.Tensor | None) -> torch.Tensor:
        loss = point_loss(out["pick_logits"].float(), out["pick_offsets"].float(), out["pick_anchors"],
                          out["pick_valid"], pick, config.pick_sigma_px, 16.0)
        # A place toward a target scores the target its move aimed at, and learns the gamma beside it.
        aim = pick + (place - pick) / gamma[..., None] if config.place_toward_target else place
        loss = loss + point_loss(out["place_logits"].float(), out["place_offsets"].float(), out["place_anchors"],
                                 out["place_valid"], aim, config.place_sigma_px, 16.0)
        if config.place_toward_target:
            loss = loss + gamma_loss(out["place_gamma"].float(), gamma, pick, aim, 16.0)
        return loss

    if config.place_toward_target and place_gamma is None:
        raise ValueError("a place toward a target learns from the oracle's gamma: pass place_gamma")
    straight = per_hand(pick_px, place_px, place_gamma)           # (B, 2)
    two = hands == 2
    if hand_order == "either":
        swapped = per_hand(pick_px.flip(1), place_px.flip(1), None if place_gamma is None else place_gamma.flip(1))
        action = torch.where(two, torch.minimum(straight.sum(1), swapped.sum(1)), straight[:, 0])
    else:
        action = torch.where(two, straight.sum(1), straight[:, 0])
    two_handed = F.binary_cross_entropy_with_logits(out["two_handed"].float(), two.float())
    loss = action.mean() + two_handed
    parts = {"action": action.mean().item(), "two_handed": two_handed.item()}
    if landmark_weight:
        snap = landmark_offset_loss(out["pick_offsets"].float(), out["pick_anchors"], out["pick_valid"], *landmarks,
                                    config.pick_sigma_px, 16.0).mean()
        loss = loss + landmark_weight * 10.0 * snap
        parts["landmarks"] = snap.item()
    if active_words is not None and (active_words >= 0).any():
        known = active_words >= 0
        words = F.binary_cross_entropy_with_logits(out["active_words"].float()[known], active_words[known])
        loss = loss + words
        parts["active_words"] = words.item()
    return loss, parts


def _metres_per_pixel(sample: Sample, image_size: int) -> float:
    camera = sample.camera
    return float(camera.position[2] / camera.focal_px) * camera.width / image_size


def evaluate_actions(model: OursModel, tensors: Tensors, samples: list[Sample], variants: int,
                     pick_offset: bool = True) -> dict[str, float]:
    """Validation metrics on the un-augmented variant of every sample: pick within 1 cm, picks that take
    the oracle's vertex, place error (mm), two-handed accuracy; with `active_words`, the share of the known
    words (clause_labels) whose logit says due or not as their label does."""
    config = model.config
    rows = torch.arange(len(samples)) * variants
    predictions, words_right, words_known = [], 0, 0
    with torch.inference_mode():
        for first in range(0, len(rows), 64):
            index = rows[first:first + 64]
            out = model(**tensors.inputs(index))
            predictions.append((*model.choose(out, pick_offset), out["two_handed"] > 0))
            if "active_words" in out:
                labels = tensors.rows["active_words"][index]
                known = labels >= 0
                words_right += int(((out["active_words"] > 0).float() == labels)[known].sum())
                words_known += int(known.sum())
    picks = torch.cat([p[0] for p in predictions]).double().numpy()
    places = torch.cat([p[1] for p in predictions]).double().numpy()
    two_handed = torch.cat([p[2] for p in predictions]).numpy()
    pick_mm, place_mm, vertex_hits, families = [], [], [], []
    for k, sample in enumerate(samples):
        scale = sample.camera.width / config.image_size
        mpp = _metres_per_pixel(sample, config.image_size) * 1000.0
        used = 2 if sample.two_handed else 1
        target_pick, target_place = sample.pick_px[:used], sample.place_px[:used]
        orders = [(0, 1), (1, 0)] if used == 2 else [(0,)]
        best = min(orders, key=lambda o: np.linalg.norm(picks[k][list(o)] * scale - target_pick, axis=1).sum()
                   + np.linalg.norm(places[k][list(o)] * scale - target_place, axis=1).sum())
        for hand, slot in enumerate(best):
            pick_mm.append(np.linalg.norm(picks[k][slot] * scale - target_pick[hand]) * mpp / scale)
            place_mm.append(np.linalg.norm(places[k][slot] * scale - target_place[hand]) * mpp / scale)
            world = lift_pixel(picks[k][slot] * scale, sample.depth, sample.mask, sample.camera)
            distance = np.linalg.norm(sample.particles - world, axis=1)
            taken = int(np.argmin(distance)) if distance.min() <= GRASP_THRESHOLD_M else -1
            vertex_hits.append(taken == int(sample.grasped_vertex[hand]))
            families.append(sample.family)
    pick_mm, place_mm, vertex_hits, families = map(np.asarray, (pick_mm, place_mm, vertex_hits, families))
    # Per family too: one family's failure (say, the half fold's side) hides in a pooled rate.
    per_family = {family: {"pick_takes_oracle_vertex": float(np.mean(vertex_hits[families == family])),
                           "pick_error_mm_median": float(np.median(pick_mm[families == family])),
                           "place_error_mm_median": float(np.median(place_mm[families == family])),
                           "hands": int(np.sum(families == family))}
                  for family in dict.fromkeys(families.tolist())}
    return {"pick_within_1cm": float(np.mean(pick_mm <= 10.0)), "pick_takes_oracle_vertex": float(np.mean(vertex_hits)),
            "pick_error_mm_median": float(np.median(pick_mm)), "place_error_mm_median": float(np.median(place_mm)),
            "place_within_5mm": float(np.mean(place_mm <= 5.0)),
            "two_handed_accuracy": float(np.mean(two_handed == np.array([s.two_handed for s in samples]))),
            "hands": len(vertex_hits), "per_family": per_family,
            **({"active_words_accuracy": words_right / words_known} if words_known else {})}


def train_classifiers(model: OursModel, before: Tensors, after: Tensors, train_count: int, epochs: int = 200,
                      seed: int = 0) -> dict[str, float]:
    """The success and completes classifiers on the frozen network's head tokens (the first `train_count`
    rows of each set are training rows, the rest validation); returns their validation accuracies."""
    with torch.inference_mode():
        pooled = {name: torch.cat([model(**tensors.inputs(torch.arange(i, min(i + 64, len(tensors)))))["pooled"]
                                   for i in range(0, len(tensors), 64)]) for name, tensors in
                  (("before", before), ("after", after))}
    features = torch.cat([pooled["before"], pooled["after"]]).clone()
    success = torch.cat([before.rows["success"], after.rows["success"]])
    completes = torch.cat([before.rows["completes"], after.rows["completes"]])
    has_completes = torch.cat([torch.ones(len(before)), torch.zeros(len(after))]).bool()
    is_train = torch.cat([torch.arange(len(before)) < train_count, torch.arange(len(after)) < train_count])
    heads = [model.success, model.completes]
    for head in heads:
        head.requires_grad_(True)
    optimiser = torch.optim.Adam([p for h in heads for p in h.parameters()], lr=1e-3)
    generator = torch.Generator().manual_seed(seed)
    train_rows = torch.nonzero(is_train).squeeze(1)
    for _ in range(epochs):
        for rows in train_rows[torch.randperm(len(train_rows), generator=generator)].split(64):
            logits = model.classifiers(features[rows])
            loss = F.binary_cross_entropy_with_logits(logits["success"], success[rows])
            keep = has_completes[rows]
            if keep.any():
                loss = loss + F.binary_cross_entropy_with_logits(logits["completes"][keep], completes[rows][keep])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        logits = model.classifiers(features[~is_train])
        held = ~is_train
        success_accuracy = ((logits["success"] > 0).float() == success[held]).float().mean()
        keep = has_completes[held]
        completes_accuracy = ((logits["completes"][keep] > 0).float() == completes[held][keep]).float().mean()
    return {"success_accuracy": float(success_accuracy), "completes_accuracy": float(completes_accuracy),
            "success_examples": int(held.sum())}


def train_ours(data: str, out: str, use_graph: bool = True, config_name: str = "cpu", gnn_path: str | None = None,
               epochs: int = 60, variants: int = 8, text_encoder: str = "minilm", text_weights: str | None = None,
               batch_size: int = 32, lr: float = 3e-4, seed: int = 0,
               threads: int = 2, demos: int | None = None, holdout_every: int = 10, paraphrase: bool = True,
               rotation: str = "pose-range", hand_order: str = "oracle", place_given_pick: bool = False,
               pick_reads_text: bool = False, place_reads_text: bool = False, pick_sees_patches: bool = False,
               active_words: bool = False, move_index: bool = False, place_toward_target: bool = False,
               precision: str = "auto", init: str | None = None, train_blocks: int | None = None,
               relabel: bool = False, cross_family: bool = False, oracle_states: bool = False, midway: bool = False,
               clauses: bool = False,
               reworded: float = 0.0, particles: bool = False, landmark_offsets: float = 0.0, quiet: bool = False,
               command: str = "") -> dict[str, Any]:
    """Trains one policy and writes its checkpoint to `out` (plus `out`.state, .log.jsonl, .png).

    `init`: start from this checkpoint's weights (the same configuration, but for the kind of place head,
    the text readers, `pick_reads_text` and `place_reads_text`, `pick_sees_patches`, `active_words`,
    `move_index` and `place_toward_target`: SWITCHABLE_HEADS,
    whose modules then start afresh; its frozen edge GNN too) instead of a fresh network. `train_blocks`
    (with `init`): train only the last N encoder blocks (0: none) and the heads; the frozen part's output is
    computed once per training row, so an epoch costs the trained part only. `relabel`: train on
    training.samples.relabelled_samples too (other seen sub-tasks' oracle actions from the same states);
    `cross_family`: training.samples.cross_family_samples too (the other towel family's first folds).
    `midway`: training.samples.midway_samples too (the family's other first folds midway through a sub-task).
    `clauses`: training.samples.clause_samples of all those (each step of a two-step sub-task named alone).
    `oracle_states`: all also label the states before the oracle's unseen sub-tasks (relabelled_states).
    `reworded`: the fraction of paraphrased views whose instruction is reworded (training.rewording);
    `particles`: that rewording also gives verbs particles ("fold up") and ends on "and press it down".
    `landmark_offsets`: the weight of the pick offsets' landmark loss (0: off; see action_loss)."""
    from policies.shared.edge_gnn import load_edge_gnn
    from policies.shared.text import load_text_encoder

    if hand_order not in HAND_ORDERS:
        raise ValueError(f"unknown hand order {hand_order!r}; accepted: {', '.join(HAND_ORDERS)}")
    if place_given_pick and hand_order == "either":
        raise ValueError("--hand-order either swaps the hands after the place has been told its hand's pick; "
                         "use --hand-order oracle with --place-given-pick")
    if train_blocks is not None and init is None:
        raise ValueError("--train-blocks fine-tunes a trained network: give it one with --init CHECKPOINT")
    if init is not None and gnn_path is not None:
        raise ValueError("--init brings its checkpoint's edge GNN: leave out --gnn")
    if not 0.0 <= reworded <= 1.0:
        raise ValueError(f"--reworded is a fraction of the paraphrased views, between 0 and 1; got {reworded}")
    if reworded and not paraphrase:
        raise ValueError("--reworded rewords the paraphrased views: leave out --no-paraphrase")
    if landmark_offsets < 0:
        raise ValueError(f"--landmark-offsets is a loss weight, 0 or more; got {landmark_offsets}")
    if particles and not reworded:
        raise ValueError("--particles is a kind of rewording: give --reworded FRACTION too")
    torch.set_num_threads(threads)
    torch.manual_seed(seed)   # parameter initialisation; the loop seeds its own generators
    started = time.perf_counter()
    encoder = load_text_encoder(text_encoder, text_weights)
    config = replace(preset(config_name, use_graph), text_encoder=text_encoder, text_width=encoder.width,
                     text_tokens=encoder.max_tokens, place_given_pick=place_given_pick,
                     pick_reads_text=pick_reads_text, place_reads_text=place_reads_text,
                     pick_sees_patches=pick_sees_patches, active_words=active_words, move_index=move_index,
                     place_toward_target=place_toward_target)
    files = dataset_files(data)
    demonstrations = [d for path in files for d in read_demonstrations(path, demos)]
    per_family = {f: sum(d.family == f for d in demonstrations) for f in dict.fromkeys(d.family for d in demonstrations)}
    train_samples, validation_samples = split_samples(demonstrations, holdout_every, relabel, cross_family,
                                                        oracle_states, midway, clauses)
    del demonstrations
    gnn = start = None
    if init is not None:
        start = _initial_model(init, config, train_blocks)
        gnn = start.gnn
    elif use_graph:
        if gnn_path is None:
            raise ValueError("`ours` needs the trained edge GNN: pass --gnn FILE (bench train --policy edge-gnn)")
        gnn = load_edge_gnn(gnn_path)
        if gnn.config["nodes"] != config.nodes:
            raise ValueError(f"the edge GNN {gnn_path} was trained for K = {gnn.config['nodes']} nodes, the {config_name} "
                             f"configuration has K = {config.nodes}")
    train_tensors = build_tensors(train_samples, config, variants, seed, encoder, gnn, paraphrase=paraphrase,
                                  rotation=rotation, reworded=reworded, particles=particles)
    validation_tensors = build_tensors(validation_samples, config, 1, seed, encoder, gnn)
    prepared_s = time.perf_counter() - started
    model = OursModel(config, gnn) if start is None else start
    for head in (model.success, model.completes):
        head.requires_grad_(False)
    frozen_blocks = 0 if train_blocks is None else config.depth - train_blocks
    if train_blocks is not None:
        for name, parameter in model.named_parameters():
            parameter.requires_grad_(_trained_in_fine_tuning(name, frozen_blocks))
    if frozen_blocks:
        train_tensors.cache_prefix(model, frozen_blocks)
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    identity = {"config": config.to_dict(), "dataset": dataset_hash(files), "variants": variants,
                "holdout_every": holdout_every, "paraphrase": paraphrase,
                **({} if rotation == "small" else {"rotation": rotation}),
                **({} if hand_order == "either" else {"hand_order": hand_order}),
                "demos_per_family": per_family, "gnn": None if gnn_path is None else Path(gnn_path).name,
                **({} if init is None else {"init": file_sha256(init), "train_blocks": train_blocks}),
                **({"relabel": True} if relabel else {}),
                **({"cross_family": True} if cross_family else {}), **({"reworded": reworded} if reworded else {}),
                **({"oracle_states": True} if oracle_states else {}), **({"midway": True} if midway else {}),
                **({"clauses": True} if clauses else {}), **({"particles": True} if particles else {}),
                **({"landmark_offsets": landmark_offsets} if landmark_offsets else {})}

    told_pick = config.place_given_pick or config.place_toward_target
    if told_pick:
        jitter = torch.randn(len(train_tensors), 2, 2, generator=torch.Generator().manual_seed(seed + 13)) * PICK_JITTER_PX

    def loss_fn(batch: torch.Tensor):
        rows = train_tensors.rows
        given = {"pick_px": rows["pick_px"][batch] + jitter[batch]} if told_pick else {}
        if frozen_blocks:
            graph = {"node_uv": rows["node_uv"][batch], "node_valid": rows["node_valid"][batch]} if config.use_graph else {}
            out = model.decode(rows["prefix"][batch], rows["padding"][batch], **graph, **given, first_block=frozen_blocks,
                               moves_made=rows["moves_made"][batch])
        else:
            out = model(**train_tensors.inputs(batch), **given)
        return action_loss(out, rows["pick_px"][batch], rows["place_px"][batch], rows["hands"][batch], config, hand_order,
                           (rows["landmark_px"][batch], rows["landmark_valid"][batch]), landmark_offsets,
                           rows["active_words"][batch] if config.active_words else None, rows["place_gamma"][batch])

    loop = LoopConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, bf16=uses_bf16(precision))
    log = train(model, len(train_tensors), loss_fn,
                lambda: evaluate_actions(model, validation_tensors, validation_samples, 1),
                loop, out_path.with_suffix(".state"), out_path.with_suffix(".log.jsonl"), identity, quiet)
    # The training rows (with a frozen prefix, every row's cached tokens: most of a fine-tuning's memory)
    # are not needed past here; freed before the classifiers' inputs are built beside them.
    del train_tensors
    model.eval()
    round_to_half(model)
    observed = [s for s in train_samples if not s.relabelled]   # a relabelled step has no observation after it
    all_samples = observed + validation_samples
    before = build_tensors(all_samples, config, 1, seed, encoder, gnn)
    after = build_tensors(all_samples, config, 1, seed, encoder, gnn, after=True)
    classifiers = train_classifiers(model, before, after, len(observed), seed=seed)
    metrics = {**evaluate_actions(model, validation_tensors, validation_samples, 1), **classifiers,
               "node_argmax": evaluate_actions(model, validation_tensors, validation_samples, 1, pick_offset=False)}
    if gnn is not None:   # the frozen GNN's own held-out precision and recall, for the report
        from training.edge_gnn import held_out_edge_metrics

        gnn_validation = held_out_edge_metrics(gnn, data, out_path.parent, f"{out_path.stem}.gnn", threads)
    training_s = time.perf_counter() - started
    metadata = {"policy": "ours" if use_graph else "ours-nograph", "config_name": config_name,
                "demos_per_family": min(per_family.values()), "demos": per_family, "dataset_hash": identity["dataset"],
                "simulator": _simulator_of(files[0]), "text_encoder": config.text_encoder,
                "text_encoder_name": encoder.name, "validation": metrics, "training_samples": len(train_samples),
                "relabelled_samples": len(train_samples) - len(observed),
                "validation_samples": len(validation_samples), "variants": variants, "paraphrase": paraphrase, "rotation": rotation,
                "hand_order": hand_order, **({"cross_family": True} if cross_family else {}),
                **({"oracle_states": True} if oracle_states else {}), **({"midway": True} if midway else {}),
                **({"clauses": True} if clauses else {}), **({"reworded": reworded} if reworded else {}),
                **({"particles": True} if particles else {}),
                **({"landmark_offsets": landmark_offsets} if landmark_offsets else {}), "loop": asdict(loop),
                "seconds": round(training_s, 1), "preparation_seconds": round(prepared_s, 1), "threads": threads,
                "cpu": cpu_kind(), "command": command,
                "gnn": identity["gnn"], **({} if gnn is None else {"gnn_validation": gnn_validation}),
                "torch": str(torch.__version__),
                **({} if init is None else {"init": _init_record(init), "train_blocks": train_blocks})}
    save_checkpoint(out_path, model, metadata, half=True)
    plot_log(log, out_path.with_suffix(".png"), f"{metadata['policy']} ({config_name})")
    out_path.with_suffix(".json").write_text(json.dumps(metadata, indent=2) + "\n")
    return metadata


#: Options of a head that a fine-tuning may switch, each with the modules that then start afresh. A pick
#: that sees patches is learned anew, reader and head too: kept, they would go on answering as they did
#: (the data that trained them fit them already) and the new input would add nothing.
SWITCHABLE_HEADS = {"place_given_pick": ("place_head",), "place_toward_target": ("place_head",), "pick_reads_text": ("pick_reader",),
                    "place_reads_text": ("place_reader",),
                    "pick_sees_patches": ("pick_patch", "pick_reader", "pick_head"), "active_words": ("active_words",),
                    "move_index": ("move_embed",)}


def _initial_model(path: str, config: OursConfig, train_blocks: int | None) -> OursModel:
    """The network of checkpoint `path` (to fine-tune), checked against the configuration asked for; the
    options of SWITCHABLE_HEADS may differ, and the modules of an option so switched start afresh."""
    from policies.learned.ours.modeling import build_model, read_checkpoint

    payload = read_checkpoint(path)
    theirs, ours = payload["config"], config.to_dict()
    differing = sorted(k for k in ours if k not in SWITCHABLE_HEADS and theirs.get(k) != ours[k])
    if differing:
        raise ValueError(f"--init {path} holds another network: {', '.join(f'{k} {theirs.get(k)!r} (asked {ours[k]!r})' for k in differing)}")
    if train_blocks is not None and not 0 <= train_blocks <= config.depth:
        raise ValueError(f"--train-blocks must be between 0 (the heads alone) and the encoder's depth {config.depth}, "
                         f"got {train_blocks}")
    fresh = tuple(dict.fromkeys(module for option, modules in SWITCHABLE_HEADS.items()
                                if bool(theirs.get(option)) != ours[option] for module in modules))
    return build_model(payload, path, config, fresh)


#: What a fine-tuning with frozen first blocks trains besides the last blocks: the final norm and the action heads.
FINE_TUNED_HEADS = ("encoder.norm.", "pick_patch.", "pick_reader.", "pick_head.", "place_reader.", "place_head.",
                    "two_handed.", "active_words.", "move_embed.")


def _trained_in_fine_tuning(name: str, frozen_blocks: int) -> bool:
    if name.startswith("encoder.blocks."):
        return int(name.split(".")[2]) >= frozen_blocks
    return name.startswith(FINE_TUNED_HEADS)


def _init_record(path: str) -> dict[str, Any]:
    from policies.learned.ours.modeling import read_checkpoint

    metadata = read_checkpoint(path)["metadata"]
    # A fine-tuning of a fine-tuning keeps the whole chain back to the training from nothing.
    return {"checkpoint": Path(path).name, "sha256": file_sha256(path), "dataset_hash": metadata.get("dataset_hash"),
            "cpu": metadata.get("cpu"), "command": metadata.get("command"),
            **({"init": metadata["init"]} if metadata.get("init") else {})}


def _simulator_of(path: Path) -> str:
    import h5py

    with h5py.File(path, "r") as handle:
        return str(handle.attrs["simulator"])
