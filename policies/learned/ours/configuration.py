"""The paper's policy (`ours`) and its ablation without graph tokens (`ours-nograph`): their configuration
and the Policy classes the registry names. Light: torch is imported by `from_checkpoint`, not here.

The network (modeling.py) reads three token sets: the instruction's per-token embeddings from a frozen
text encoder, 16 px patches of the top-down height map, and (for `ours`) the nodes of the visible graph
with features from the frozen edge GNN. A Transformer encoder mixes them; the pick is chosen over graph
nodes (`ours`) or image patches (`ours-nograph`), the place over image patches.

Where this differs from the paper, and why: the paper picks the argmax graph node and places at the
argmax of a 224 px heatmap. A perfect node classifier at K = 200 still fails 4 of 12 T-shirt episodes
here (the nearest node lies 1-2 cm from a sleeve tip and the gripper takes another vertex), so each
candidate also regresses its offset to the point (`PointHead`), and the chosen point is the candidate's
pixel plus its offset. `pick_offset=false` restores the paper's node-argmax pick at inference. Both
hands are predicted from one observation; `two_handed` (a logit over the head tokens) says whether the
second hand acts.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from policies.base import Policy, PolicyInfo, PolicyLoadError, PolicyOutput

CHECKPOINT_FORMAT = "langfold-ours-1"
#: The checkpoints that ship with the package (trained by `bench train`; docs/learned_policies.md).
PACKAGED = Path(__file__).resolve().parent / "checkpoints"


@dataclass(frozen=True)
class OursConfig:
    use_graph: bool = True
    image_size: int = 224         # the height map's size; patches of `patch` pixels
    patch: int = 16
    dim: int = 256
    depth: int = 4
    heads: int = 8
    mlp_ratio: float = 4.0
    nodes: int = 100              # K graph nodes
    text_encoder: str = "minilm"
    text_width: int = 384
    text_tokens: int = 32
    gnn_width: int = 128
    pick_sigma_px: float = 6.0    # the soft target's width over candidates
    place_sigma_px: float = 8.0
    # The place head sees each candidate's displacement from its hand's pick (blocks.RelativePointHead;
    # `bench train --place-given-pick`). On in the shipped checkpoints (fine-tuned so: a corner never
    # folded to the centre in its family was put down 14 mm past its place without it); off in the
    # presets, since trained from nothing it has not paid (docs/learned_policies.md). A checkpoint without
    # the key reads as off.
    place_given_pick: bool = False
    # The pick candidates (graph nodes, or patches without the graph) read the instruction's encoded tokens
    # through one cross-attention before they are scored (blocks.TextReader; `bench train
    # --pick-reads-text`): the words can then choose a candidate directly. A checkpoint without the key
    # reads as off.
    pick_reads_text: bool = False
    # The same for the place: every image patch reads the text tokens before the place head scores it
    # (`bench train --place-reads-text`; a reader of its own). Off in a checkpoint without the key.
    place_reads_text: bool = False
    # `ours` only: every graph node, before it is scored as a pick, also takes the encoder's image patch
    # token under its pixel (bilinear over the patch grid, through a linear map; `bench train
    # --pick-sees-patches`). Tried because `ours-nograph`, picking patches, takes the corner fold's unseen
    # corner where the node pick takes its neighbour; measured worse on the unseen splits, so off in the
    # shipped checkpoints (docs/learned_policies.md, "Patches under the nodes"). Off in a checkpoint
    # without the key.
    pick_sees_patches: bool = False
    # The text readers weigh each word by whether it describes the move to make now (blocks.ActiveWords,
    # trained on clause labels; `bench train --active-words`): a triangle instruction names two folds, and
    # after the first the second clause's corner is the one to pick. Needs a reader. Off in a checkpoint
    # without the key.
    active_words: bool = False
    # The text readers are told how many moves the policy has already made under this instruction (0, 1,
    # 2 or more; `bench train --move-index`): a learned embedding added to their queries, so which words
    # they read can depend on it. A triangle instruction names two folds, and its second step otherwise has
    # to tell from the cloth alone which clause is due. At run time the policy counts its own moves since
    # the instruction last changed. Needs a reader. Off in a checkpoint without the key.
    move_index: bool = False
    # The place is a move toward a target: place = pick + gamma * (target - pick), the oracle's own rule
    # (tasks.families.Move), with the target chosen over patches knowing which candidate was picked but
    # not where, and gamma a number per hand read from the head tokens (blocks.TowardTargetHead; `bench train
    # --place-toward-target`). A place scored by its displacement from the pick (place_given_pick) learns
    # where each seen pick went: the corner fold's unseen corner, taken at its own vertex, was put down
    # 0.96 of the way to the centre where the oracle's move goes 0.9. A target that does not depend on the
    # pick (the centre) and a gamma that does not depend on it (0.9 for every corner) carry to a corner
    # never folded: measured, that task 58 %, but the places elsewhere less precise and the triangle's
    # second diagonal lost, so off in the shipped checkpoints (docs/learned_policies.md, "A place toward a
    # target"). Exclusive with place_given_pick. Off in a checkpoint without the key.
    place_toward_target: bool = False

    def __post_init__(self) -> None:
        if self.place_toward_target and self.place_given_pick:
            raise ValueError("place_toward_target (bench train --place-toward-target) and place_given_pick "
                             "(--place-given-pick) are two kinds of place head: choose one")
        if self.pick_sees_patches and not self.use_graph:
            raise ValueError("pick_sees_patches (bench train --pick-sees-patches) gives graph nodes their patch: "
                             "it is for ours; ours-nograph's pick candidates are the patches already")
        if self.active_words and not (self.pick_reads_text or self.place_reads_text):
            raise ValueError("active_words (bench train --active-words) weighs the words a text reader reads: "
                             "give --pick-reads-text or --place-reads-text too")
        if self.move_index and not (self.pick_reads_text or self.place_reads_text):
            raise ValueError("move_index (bench train --move-index) tells the text readers which move is due: "
                             "give --pick-reads-text or --place-reads-text too")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "OursConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown configuration keys {unknown}; accepted: {sorted(known)}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


#: `cpu`: trains here (2 cores) in about an hour on 100 demonstrations per family; `paper`: the paper's
#: sizes (dim 512, depth 8, 16 heads, K = 200), for Table III and a workstation with a GPU.
PRESETS: dict[str, OursConfig] = {
    "cpu": OursConfig(),
    "paper": OursConfig(dim=512, depth=8, heads=16, nodes=200),
}


def preset(name: str, use_graph: bool = True) -> OursConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown configuration {name!r}; accepted: {', '.join(PRESETS)}")
    values = PRESETS[name].to_dict()
    values["use_graph"] = use_graph
    return OursConfig(**values)


class OursPolicy(Policy):
    """The paper's Transformer over language, depth-patch and visible-graph tokens."""
    name = "ours"
    needs_checkpoint = True
    use_graph = True
    shared_modules = ("policies.shared.graph", "policies.shared.observation", "policies.shared.text",
                      "policies.shared.blocks", "policies.shared.edge_gnn")

    def __init__(self, pick_offset: bool = True, threads: int = 1, clip_weights: str = "",
                 vertex_height: bool = False):
        """`pick_offset`: add each candidate's regressed offset (False: the paper's argmax node or patch);
        `threads`: torch threads per process; `clip_weights`: a local CLIP RN50 file for a `clip` checkpoint;
        `vertex_height`: act one collision radius below the seen cloth surface, at the height of the
        vertices where the oracle acts (default: on the seen surface; docs/learned_policies.md, "At the
        vertices' height")."""
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.pick_offset, self.threads, self.clip_weights = pick_offset, threads, clip_weights
        self.vertex_height = vertex_height
        self._runtime = None
        self._instruction: str | None = None
        self._moves_made = 0

    @classmethod
    def default_checkpoint(cls) -> Path:
        return PACKAGED / f"{cls.name}.pt"

    @classmethod
    def from_checkpoint(cls, path: str, **options: Any) -> "OursPolicy":
        from policies.learned.ours.modeling import load_runtime

        policy = cls(**options)
        policy._runtime = load_runtime(path, expect_graph=cls.use_graph, threads=policy.threads,
                                       clip_weights=policy.clip_weights or None)
        return policy

    @classmethod
    def untrained(cls, config_name: str, **options: Any) -> "OursPolicy":
        """A freshly initialised network of a preset (`cpu`, `paper`): for measuring its size, FLOPs and
        latency (Table III) without training it; its actions mean nothing."""
        from policies.learned.ours.modeling import untrained_runtime

        policy = cls(**options)
        policy._runtime = untrained_runtime(preset(config_name, cls.use_graph), policy.threads)
        return policy

    def reset(self, seed: int) -> None:
        self._instruction, self._moves_made = None, 0

    def act(self, observation, env=None) -> PolicyOutput:
        if self._runtime is None:
            raise PolicyLoadError(f"policy {self.name!r} has no network: build it with from_checkpoint(path)")
        # The moves made under the instruction in force (a checkpoint with `move_index` reads the count).
        if observation.instruction != self._instruction:
            self._instruction, self._moves_made = observation.instruction, 0
        output = self._runtime.act(observation, pick_offset=self.pick_offset, vertex_height=self.vertex_height,
                                   moves_made=self._moves_made)
        self._moves_made += 1
        return output

    def info(self) -> PolicyInfo:
        if self._runtime is None:
            return PolicyInfo()
        meta = self._runtime.metadata
        validation = meta.get("validation") or {}
        classifier = None
        # An accuracy without its count of examples has no interval, so the report leaves it out.
        if validation.get("success_accuracy") is not None and validation.get("success_examples"):
            classifier = {"accuracy": float(validation["success_accuracy"]),
                          "examples": int(validation["success_examples"])}
        gnn = meta.get("gnn_validation")
        edge_gnn = None if not gnn else {k: gnn[k] for k in ("precision", "recall", "graphs", "edges")}
        return PolicyInfo(demos=meta.get("demos_per_family"), text_encoder=meta.get("text_encoder_name"),
                          image_size=self._runtime.config.image_size, success_classifier=classifier,
                          edge_gnn=edge_gnn)

    def torch_module(self):
        return None if self._runtime is None else self._runtime.model


class OursNoGraphPolicy(OursPolicy):
    """`ours` without graph tokens: the pick is chosen over image patches."""
    name = "ours-nograph"
    use_graph = False
