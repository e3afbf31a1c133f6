"""The network of `ours` and `ours-nograph`, the arrays it takes, and the loaded policy (`Runtime`).

Tokens, in this order, each set led by a learned head token and tagged with its modality embedding:
  text   the frozen encoder's per-token embeddings, projected, with learned positions;
  image  16 px patches of the height map and the cloth mask, projected, with learned positions;
  graph  (`ours` only) the visible graph's nodes: the frozen edge GNN's node features, projected, plus
         Fourier features of the node's pixel, so graph and image tokens share one frame (the paper's
         graph tokens have no positions; ours need them to say where a node is to sub-node precision).
A pre-LN Transformer encoder mixes them. `PointHead`s choose the pick over graph nodes (or patches; with
`pick_sees_patches` each node first adds the patch token under it; with `pick_reads_text` the candidates
then read the text tokens, `TextReader`) and the place over patches
(with `place_reads_text`, read by a reader of their own; with `active_words` both readers weigh each word
by whether it describes the move due now, `ActiveWords`; with `move_index` both readers' queries add an
embedding of how many moves the instruction has had), each with a regressed offset (with
`place_given_pick`, the place sees every patch's displacement from its hand's pick: the pick the network
chose, or in training the oracle's; with `place_toward_target`, the patches choose a target instead and
the place is a learned fraction of the way from the pick to it, `TowardTargetHead`, told the
picked candidate's token);
small MLPs over the head tokens say whether both hands act (`two_handed`), whether this action
completes the instruction (`completes`) and, the paper's success classifier, whether the observed cloth
shows the instruction done (`success`).
"""
from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from policies.base import PolicyLoadError, PolicyOutput
from policies.learned.ours.configuration import CHECKPOINT_FORMAT, OursConfig
from policies.shared.blocks import (ActiveWords, Encoder, PointHead, RelativePointHead, TextReader, TowardTargetHead,
                                    choose_points, fourier_features, toward)
from policies.shared.graph import visible_graph
from policies.shared.observation import CLOTH_SURFACE_ABOVE_VERTEX_M, image_input, lift_pixel
from tasks.camera import CameraInfo
from tasks.primitive import PickPlace, TwoHanded
from tasks.scene import MAX_ACTION_HEIGHT_M, WORKSPACE_HALF_M

HEIGHT_SCALE = 10.0     # height map metres -> network units (a 5 cm stack reads 0.5)
FOURIER_BANDS = 8
MODALITIES = ("text", "image", "graph")
MOVES_TOLD = 3          # `move_index` tells 0, 1, or 2 and more moves made under the instruction


def image_channels(heights: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(2, S, S) float32: scaled heights above the table, cloth mask."""
    return np.stack([heights * HEIGHT_SCALE, mask]).astype(np.float32)


def graph_arrays(points: np.ndarray, camera: CameraInfo, nodes: int, image_size: int):
    """The visible graph of a point cloud and its nodes' pixels in the network's image (K, 2)."""
    graph = visible_graph(points, nodes)
    node_uv = camera.world_to_pixel(graph.positions) * (image_size / camera.width)
    node_uv[~graph.valid] = 0.0
    return graph, node_uv.astype(np.float32)


def patch_anchors(config: OursConfig) -> torch.Tensor:
    """(G*G, 2) the pixel (u, v) at the centre of each patch, row-major."""
    grid = config.image_size // config.patch
    centres = torch.arange(grid, dtype=torch.float32) * config.patch + (config.patch - 1) / 2
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


def patch_at(patch_tokens: torch.Tensor, uv: torch.Tensor, config: OursConfig) -> torch.Tensor:
    """(B, K, D) the patch tokens (B, G*G, D, row-major) interpolated bilinearly at pixels `uv` (B, K, 2):
    at a patch's centre pixel its own token, between centres a blend, beyond the outer centres the edge's."""
    batch, _, dim = patch_tokens.shape
    grid_size = config.image_size // config.patch
    grid = patch_tokens.float().transpose(1, 2).reshape(batch, dim, grid_size, grid_size)
    # grid_sample's [-1, 1] spans the image's outer edges (align_corners=False): pixel u's centre is u + 0.5.
    where = ((uv.float() + 0.5) / config.image_size * 2.0 - 1.0)[:, :, None, :]
    sampled = F.grid_sample(grid, where, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled[..., 0].transpose(1, 2).to(patch_tokens.dtype)


class OursModel(nn.Module):
    def __init__(self, config: OursConfig, gnn: nn.Module | None = None):
        super().__init__()
        self.config = config
        dim, patch = config.dim, config.patch
        grid = config.image_size // patch
        if config.image_size % patch:
            raise ValueError(f"image_size {config.image_size} is not a multiple of the patch size {patch}")
        self.patch_embed = nn.Linear(2 * patch * patch, dim)
        self.image_positions = nn.Parameter(torch.randn(1, grid * grid, dim) * 0.02)
        self.text_embed = nn.Linear(config.text_width, dim)
        self.text_positions = nn.Parameter(torch.randn(1, config.text_tokens, dim) * 0.02)
        self.head_tokens = nn.Parameter(torch.randn(1, 3, dim) * 0.02)
        self.modality = nn.Embedding(3, dim)
        if config.use_graph:
            self.node_embed = nn.Linear(config.gnn_width, dim)
            self.node_positions = nn.Linear(4 * FOURIER_BANDS, dim)
        self.encoder = Encoder(dim, config.depth, config.heads, config.mlp_ratio)
        self.pick_head = PointHead(dim)
        if config.pick_sees_patches:
            self.pick_patch = nn.Linear(dim, dim)
        if config.pick_reads_text:
            self.pick_reader = TextReader(dim, config.heads)
        if config.place_reads_text:
            self.place_reader = TextReader(dim, config.heads)
        if config.active_words:
            self.active_words = ActiveWords(dim, config.heads)
        if config.move_index:
            # At zero, a network fine-tuned with it starts as it was.
            self.move_embed = nn.Embedding(MOVES_TOLD, dim)
            nn.init.zeros_(self.move_embed.weight)
        heads = 3 if config.use_graph else 2
        if config.place_given_pick:
            self.place_head = RelativePointHead(dim, config.image_size)
        elif config.place_toward_target:
            self.place_head = TowardTargetHead(dim, heads * dim)
        else:
            self.place_head = PointHead(dim)
        self.two_handed = nn.Sequential(nn.LayerNorm(heads * dim), nn.Linear(heads * dim, 1))
        # The paper's success classifier (Linear, Tanh, Linear over the head tokens), and its twin for
        # "this action completes the instruction"; both trained after the rest, which is then frozen.
        self.success = nn.Sequential(nn.Linear(heads * dim, heads * dim), nn.Tanh(), nn.Linear(heads * dim, 1))
        self.completes = nn.Sequential(nn.Linear(heads * dim, heads * dim), nn.Tanh(), nn.Linear(heads * dim, 1))
        self.register_buffer("anchors", patch_anchors(config), persistent=False)
        self.gnn = gnn
        if gnn is not None:
            gnn.requires_grad_(False)

    def patches(self, image: torch.Tensor) -> torch.Tensor:
        batch, channels, size, _ = image.shape
        p = self.config.patch
        grid = size // p
        x = image.reshape(batch, channels, grid, p, grid, p).permute(0, 2, 4, 1, 3, 5)
        return x.reshape(batch, grid * grid, channels * p * p)

    def forward(self, image: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor,
                node_features: torch.Tensor | None = None, node_uv: torch.Tensor | None = None,
                node_valid: torch.Tensor | None = None, pick_px: torch.Tensor | None = None,
                moves_made: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """`pick_px` (B, hands, 2): the picks the place is conditioned on (training: the oracle's); by
        default the network's own choice. `moves_made` (B,): moves already made under the instruction
        (read with `move_index`; default none)."""
        tokens, padding = self.embed(image, text, text_mask, node_features, node_uv, node_valid)
        return self.decode(tokens, padding, node_uv, node_valid, pick_px, moves_made=moves_made)

    def embed(self, image: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor,
              node_features: torch.Tensor | None = None, node_uv: torch.Tensor | None = None,
              node_valid: torch.Tensor | None = None, blocks: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """The token sequence (B, T, D) and its key padding (B, T), after the first `blocks` encoder blocks."""
        batch = image.shape[0]
        heads = self.head_tokens.expand(batch, -1, -1) + self.modality.weight[None]
        parts = [heads[:, :1], self.text_embed(text) + self.text_positions + self.modality.weight[0],
                 heads[:, 1:2], self.patch_embed(self.patches(image)) + self.image_positions + self.modality.weight[1]]
        ones = torch.ones(batch, 1, dtype=torch.bool, device=image.device)
        keep = [ones, text_mask, ones, torch.ones(batch, self.anchors.shape[0], dtype=torch.bool, device=image.device)]
        if self.config.use_graph:
            nodes = (self.node_embed(node_features)
                     + self.node_positions(fourier_features(node_uv, self.config.image_size, FOURIER_BANDS))
                     + self.modality.weight[2])
            parts += [heads[:, 2:3], nodes]
            keep += [ones, node_valid]
        tokens, padding = torch.cat(parts, dim=1), ~torch.cat(keep, dim=1)
        for block in self.encoder.blocks[:blocks]:
            tokens = block(tokens, padding)
        return tokens, padding

    def decode(self, tokens: torch.Tensor, padding: torch.Tensor, node_uv: torch.Tensor | None = None,
               node_valid: torch.Tensor | None = None, pick_px: torch.Tensor | None = None,
               first_block: int = 0, moves_made: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The encoder's blocks from `first_block` on, then the heads (what `forward` returns). Splitting
        here lets a fine-tuning compute the frozen first blocks once (training.ours, `train_blocks`)."""
        for block in self.encoder.blocks[first_block:]:
            tokens = block(tokens, padding)
        tokens = self.encoder.norm(tokens)
        batch = tokens.shape[0]
        text_end = 1 + self.config.text_tokens
        image_end = text_end + 1 + self.anchors.shape[0]
        head_index = [0, text_end] + ([image_end] if self.config.use_graph else [])
        pooled = tokens[:, head_index].reshape(batch, -1)
        patch_tokens = tokens[:, text_end + 1:image_end]
        anchors = self.anchors.expand(batch, -1, -1)
        patch_valid = torch.ones(batch, anchors.shape[1], dtype=torch.bool, device=tokens.device)
        if self.config.use_graph:
            candidates, pick_anchors, pick_valid = tokens[:, image_end + 1:], node_uv, node_valid
        else:
            candidates, pick_anchors, pick_valid = patch_tokens, anchors, patch_valid
        text, text_padding = tokens[:, 1:text_end], padding[:, 1:text_end]
        # The scene the words are read against: the image's and the graph's tokens, head tokens included.
        active = (self.active_words(text, tokens[:, text_end:], padding[:, text_end:])
                  if self.config.active_words else None)
        extra = {} if active is None else {"active_words": active}
        if self.config.pick_sees_patches:
            candidates = candidates + self.pick_patch(patch_at(patch_tokens, node_uv, self.config))
        # Added to the readers' queries, the count shifts every query alike, and so which words score high.
        told = 0.0
        if self.config.move_index:
            if moves_made is None:
                moves_made = torch.zeros(batch, dtype=torch.long, device=tokens.device)
            told = self.move_embed(moves_made.long().clamp(0, MOVES_TOLD - 1))[:, None].to(tokens.dtype)
        if self.config.pick_reads_text:
            candidates = self.pick_reader(candidates + told, text, text_padding, active)
        if self.config.place_reads_text:
            patch_tokens = self.place_reader(patch_tokens + told, text, text_padding, active)
        pick_logits, pick_offsets = self.pick_head(candidates)
        if self.config.place_given_pick:
            if pick_px is None:
                pick_px = choose_points(pick_logits.float(), pick_offsets.float(), pick_anchors, pick_valid).detach()
            place_logits, place_offsets = self.place_head(patch_tokens, anchors, pick_px)
        elif self.config.place_toward_target:
            # Here the place scores choose the target; `choose` makes the place the move toward it. The
            # target is told the token of each hand's pick: the network's choice, in training the
            # candidate nearest the oracle's pick.
            if pick_px is None:
                picked = pick_logits.float().masked_fill(~pick_valid[:, None, :], float("-inf")).argmax(-1)
            else:
                distance = (pick_anchors[:, None].float() - pick_px[:, :, None].float()).norm(dim=-1)
                picked = distance.masked_fill(~pick_valid[:, None, :], float("inf")).argmin(-1)
            picked_tokens = torch.gather(candidates, 1, picked[..., None].expand(-1, -1, candidates.shape[-1]))
            place_logits, place_offsets, gamma = self.place_head(patch_tokens, pooled, picked_tokens)
            extra["place_gamma"] = gamma
        else:
            place_logits, place_offsets = self.place_head(patch_tokens)
        return {"pick_logits": pick_logits, "pick_offsets": pick_offsets, "pick_anchors": pick_anchors,
                "pick_valid": pick_valid, "place_logits": place_logits, "place_offsets": place_offsets,
                "place_anchors": anchors, "place_valid": patch_valid, "pooled": pooled, "patch_tokens": patch_tokens,
                "two_handed": self.two_handed(pooled).squeeze(-1),
                **extra}

    def choose(self, out: dict[str, torch.Tensor], pick_offset: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Each hand's pick and place pixels (B, hands, 2) from `forward`'s output; without `pick_offset` the
        pick is its candidate's own pixel (the paper's action space), and a place told its pick is scored
        again for that pick (the place head only, on the same tokens)."""
        offsets = out["pick_offsets"] if pick_offset else torch.zeros_like(out["pick_offsets"])
        picks = choose_points(out["pick_logits"], offsets, out["pick_anchors"], out["pick_valid"])
        place_logits, place_offsets = out["place_logits"], out["place_offsets"]
        if not pick_offset and self.config.place_given_pick:
            place_logits, place_offsets = self.place_head(out["patch_tokens"], out["place_anchors"], picks)
        places = choose_points(place_logits, place_offsets, out["place_anchors"], out["place_valid"])
        if self.config.place_toward_target:
            places = toward(picks, places, out["place_gamma"])
        return picks, places

    def classifiers(self, pooled: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"success": self.success(pooled).squeeze(-1), "completes": self.completes(pooled).squeeze(-1)}


def _in_workspace(point: np.ndarray) -> np.ndarray:
    point = point.copy()
    point[:2] = np.clip(point[:2], -WORKSPACE_HALF_M, WORKSPACE_HALF_M)
    point[2] = float(np.clip(point[2], 0.0, MAX_ACTION_HEIGHT_M))
    return point


@dataclass
class Prediction:
    """What the network says for one observation, in the camera's pixels and in world metres."""
    pick_px: np.ndarray       # (2, 2) per hand
    place_px: np.ndarray
    pick: np.ndarray          # (2, 3)
    place: np.ndarray
    two_handed: float         # probabilities
    completes: float
    success: float


class Runtime:
    """A loaded checkpoint: the network, its text encoder and frozen edge GNN, and how to act with them."""

    def __init__(self, model: OursModel, text_encoder, metadata: dict[str, Any], threads: int = 1):
        self.model, self.text_encoder, self.metadata = model.eval(), text_encoder, metadata
        self.config = model.config
        self.threads = threads

    def inputs(self, observation) -> dict[str, torch.Tensor]:
        config = self.config
        image = image_input(observation, config.image_size)
        text = self.text_encoder.encode(observation.instruction)
        batch = {"image": torch.from_numpy(image_channels(image.heights, image.mask))[None],
                 "text": torch.tensor(text.tokens)[None], "text_mask": torch.tensor(text.mask)[None]}
        if config.use_graph:
            from policies.shared.edge_gnn import graph_batch

            graph, node_uv = graph_arrays(observation.points, observation.camera, config.nodes, config.image_size)
            batch["node_features"] = self.model.gnn.node_features(graph_batch([graph]))
            batch["node_uv"] = torch.from_numpy(node_uv)[None]
            batch["node_valid"] = torch.from_numpy(graph.valid)[None]
        return batch

    def predict(self, observation, pick_offset: bool = True, vertex_height: bool = False,
                moves_made: int = 0) -> Prediction:
        """`moves_made`: the moves already made under this instruction (read by a `move_index` network)."""
        torch.set_num_threads(self.threads)
        with torch.inference_mode():
            batch = self.inputs(observation)
            out = self.model(**batch, moves_made=torch.tensor([moves_made]))
            picks, places = self.model.choose(out, pick_offset)
            pick_px, place_px = picks[0], places[0]
            classifiers = self.model.classifiers(out["pooled"])
        camera = observation.camera
        to_camera = camera.width / self.config.image_size
        pick_px, place_px = pick_px.double().numpy() * to_camera, place_px.double().numpy() * to_camera
        depth, mask = np.asarray(observation.depth), np.asarray(observation.mask, dtype=bool)
        below_surface_m = CLOTH_SURFACE_ABOVE_VERTEX_M if vertex_height else 0.0

        def lift(uv: np.ndarray) -> np.ndarray:
            return _in_workspace(lift_pixel(uv, depth, mask, camera, below_surface_m=below_surface_m))

        return Prediction(pick_px, place_px, np.stack([lift(uv) for uv in pick_px]),
                          np.stack([lift(uv) for uv in place_px]),
                          float(torch.sigmoid(out["two_handed"][0])), float(torch.sigmoid(classifiers["completes"][0])),
                          float(torch.sigmoid(classifiers["success"][0])))

    def act(self, observation, pick_offset: bool = True, vertex_height: bool = False,
            moves_made: int = 0) -> PolicyOutput:
        p = self.predict(observation, pick_offset, vertex_height, moves_made)
        hands = [PickPlace(p.pick[h], p.place[h]) for h in range(2)]
        action = TwoHanded(*hands) if p.two_handed > 0.5 else hands[0]
        return PolicyOutput(action, done=p.completes)


# -- checkpoints ------------------------------------------------------------------------------------------
def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def round_to_half(model: OursModel) -> None:
    """Rounds the weights (not the frozen GNN's, whose features were computed at full precision) to what a
    float16 checkpoint holds, so that metrics measured after this are the shipped model's."""
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if not name.startswith("gnn."):
                parameter.copy_(parameter.half().float())


def save_checkpoint(path: str | Path, model: OursModel, metadata: dict[str, Any], half: bool = False) -> None:
    """The model's weights (float16 with `half`, to keep a shipped file small; the frozen GNN stays float32),
    its configuration and the metadata (dataset hash, simulator, text encoder, metrics), written atomically."""
    state = {k: (v.half() if half and v.is_floating_point() and not k.startswith("gnn.") else v)
             for k, v in model.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(), "state_dict": state,
               "metadata": dict(metadata)}
    if model.gnn is not None:
        payload["gnn_config"] = dict(model.gnn.config)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, temporary)
    temporary.replace(path)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise PolicyLoadError(f"checkpoint {path} not found") from None
    except Exception as error:  # noqa: BLE001 - a truncated or foreign file raises anything from the unpickler
        raise PolicyLoadError(f"checkpoint {path} is not a readable torch checkpoint (truncated or corrupt?): "
                              f"{type(error).__name__}: {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise PolicyLoadError(f"checkpoint {path} has format {found!r}, expected {CHECKPOINT_FORMAT!r} "
                              "(written by `bench train --policy ours` or `ours-nograph`)")
    return payload


def build_model(payload: dict[str, Any], path: str | Path = "<memory>", config: OursConfig | None = None,
                fresh: tuple[str, ...] = ()) -> OursModel:
    """The network a checkpoint describes, with its weights; with `config` and `fresh` (module names such as
    "place_head"), a network of `config` that takes every weight but those modules', which start afresh
    (or are left out where `config` has no such module)."""
    try:
        config = config or OursConfig.from_dict(payload["config"])
        gnn = None
        if config.use_graph:
            from policies.shared.edge_gnn import EdgeGNN

            gnn = EdgeGNN(**payload["gnn_config"])
        model = OursModel(config, gnn)
        prefixes = tuple(f"{name}." for name in fresh)
        state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()
                 if not (prefixes and k.startswith(prefixes))}
        missing, unexpected = model.load_state_dict(state, strict=not fresh)
        if unexpected or any(not k.startswith(prefixes) for k in missing):
            raise RuntimeError(f"missing keys {missing}, unexpected keys {unexpected}")
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise PolicyLoadError(f"checkpoint {path} does not fit the network it describes: "
                              f"{type(error).__name__}: {error}") from None
    return model


def load_runtime(path: str | Path, expect_graph: bool, threads: int = 1, clip_weights: str | None = None) -> Runtime:
    """The policy's network from a checkpoint, checked: its kind (with or without graph), its simulator."""
    from policies.shared.text import load_text_encoder

    payload = read_checkpoint(path)
    model = build_model(payload, path)
    if model.config.use_graph != expect_graph:
        kind = "with" if model.config.use_graph else "without"
        raise PolicyLoadError(f"checkpoint {path} is a model {kind} graph tokens: load it as "
                              f"{'ours' if model.config.use_graph else 'ours-nograph'}")
    metadata = payload["metadata"]
    _warn_on_other_simulator(metadata.get("simulator"), path)
    text_encoder = load_text_encoder(model.config.text_encoder, clip_weights)
    return Runtime(model, text_encoder, metadata, threads)


def untrained_runtime(config: OursConfig, threads: int = 1, seed: int = 0) -> Runtime:
    """A runtime around a freshly initialised network (and edge GNN) of `config`, seeded."""
    from policies.shared.edge_gnn import EdgeGNN
    from policies.shared.text import load_text_encoder

    torch.manual_seed(seed)
    gnn = EdgeGNN(nodes=config.nodes) if config.use_graph else None
    return Runtime(OursModel(config, gnn), load_text_encoder(config.text_encoder),
                   {"demos_per_family": None, "text_encoder_name": None, "untrained": True}, threads)


def _warn_on_other_simulator(trained_on: str | None, path: str | Path) -> None:
    import mujoco

    if trained_on and not trained_on.endswith(f"mujoco.{mujoco.__version__}"):
        warnings.warn(f"checkpoint {path} was trained on demonstrations from {trained_on}; this is MuJoCo "
                      f"{mujoco.__version__}: its success rates may not carry over", stacklevel=3)
