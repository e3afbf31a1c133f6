"""The frozen text encoders (policies/shared/text.py).

MiniLM runs from its pip package, offline. CLIP's real weights and vocabulary are not in the repository, so
its tests write a small random checkpoint (width 128, 2 layers, 2 heads) with a synthetic BPE vocabulary in
the real file's format, and check the hand-written transformer against one built from torch's
nn.MultiheadAttention, which CLIP's residual blocks are made of.
"""
from __future__ import annotations

import gzip
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
# Imported, not importorskip'd: a skip at collection would pass unseen by conftest's check on skips.
import torch

from policies.shared.text import (CLIP_VOCAB_FILE, TEXT_ENCODERS, ClipTextEncoder, TextEncoderError,
                                  TextEncoderFileError, load_text_encoder)

TOP_LEFT = "fold the top left corner to the centre"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: beside a busy neighbour, two spinning threads make a 15 ms encode take 500 ms."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def no_clip_env(monkeypatch):
    monkeypatch.delenv("LANGFOLD_CLIP_WEIGHTS", raising=False)
    monkeypatch.delenv("LANGFOLD_CLIP_VOCAB", raising=False)
    monkeypatch.setitem(sys.modules, "open_clip", None)  # no bundled vocabulary to fall back on


def test_module_imports_without_torch() -> None:
    code = "import sys, policies.shared.text; assert not {'torch', 'transformers'} & set(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_unknown_name_lists_the_accepted_ones() -> None:
    with pytest.raises(ValueError, match="unknown text encoder 'bert'; accepted: minilm, clip"):
        load_text_encoder("bert")
    assert TEXT_ENCODERS == ("minilm", "clip")


# --- MiniLM ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def minilm():
    return load_text_encoder("minilm")


def _cosine(a, b) -> float:
    a, b = (e.tokens[e.mask].mean(axis=0) for e in (a, b))  # mean pooling, as sentence-transformers does
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_minilm_embeds_each_token(minilm) -> None:
    assert (minilm.name, minilm.width, minilm.max_tokens) == ("all-minilm-l6-v2", 384, 32)
    embedding = minilm.encode(TOP_LEFT)
    assert embedding.tokens.shape == (32, 384) and embedding.tokens.dtype == np.float32
    assert embedding.mask.dtype == bool
    # [CLS], the eight words, [SEP]; then padding.
    assert embedding.mask.tolist() == [True] * 10 + [False] * 22
    assert np.isfinite(embedding.tokens).all()
    long = minilm.encode(" ".join(["fold"] * 50))
    assert long.tokens.shape == (32, 384) and long.mask.all()


def test_minilm_caches_and_is_deterministic(minilm, monkeypatch) -> None:
    first = minilm.encode(TOP_LEFT)
    recomputed, mask = minilm._run(TOP_LEFT)
    assert np.array_equal(recomputed, first.tokens) and np.array_equal(mask, first.mask)  # bit-identical
    monkeypatch.setattr(minilm, "_run", lambda text: pytest.fail(f"the model ran again for {text!r}"))
    assert minilm.encode(TOP_LEFT) is first
    assert not first.tokens.flags.writeable and not first.mask.flags.writeable
    tokens, masks = minilm.encode_batch([TOP_LEFT, TOP_LEFT])
    assert tokens.shape == (2, 32, 384) and masks.shape == (2, 32)
    assert np.array_equal(tokens[1], first.tokens) and np.array_equal(masks[0], first.mask)


def test_minilm_tells_instructions_apart(minilm) -> None:
    top_left = minilm.encode(TOP_LEFT)
    bottom_right = minilm.encode("fold the bottom right corner to the centre")
    synonym = minilm.encode("fold the upper left corner to the middle")
    other_task = minilm.encode("fold the towel in half")
    assert not np.array_equal(top_left.tokens, bottom_right.tokens)
    # Measured: 0.93 for the synonyms, 0.51 for another task. MiniLM puts the opposite corner (0.96) closer
    # than the synonyms, so only the wording of the task, not which corner, is asserted here.
    assert _cosine(top_left, synonym) > _cosine(top_left, other_task) + 0.2
    assert _cosine(top_left, bottom_right) > _cosine(top_left, other_task) + 0.2


def test_minilm_weights_folder_must_exist(tmp_path) -> None:
    with pytest.raises(TextEncoderFileError, match="does not exist; it must hold all-MiniLM-L6-v2's config.json"):
        load_text_encoder("minilm", weights=str(tmp_path / "nowhere"))


# --- CLIP -----------------------------------------------------------------------------------------------

WORDS = ("fold", "the", "top", "left", "corner", "to", "centre")
WIDTH, LAYERS, HEADS = 128, 2, 2


def _merges() -> list[tuple[str, str]]:
    """Merges that spell each of WORDS as one token, left to right, as a BPE trainer would list them."""
    merges: list[tuple[str, str]] = []
    for word in WORDS:
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            pair = (parts[0], parts[1])
            if pair not in merges:
                merges.append(pair)
            parts = ["".join(pair)] + parts[2:]
    return merges


def _write_vocab(path: Path, merges: list[tuple[str, str]]) -> Path:
    with gzip.open(path, "wt", encoding="utf-8") as file:
        file.write("\n".join(["#version: 0.2"] + [f"{a} {b}" for a, b in merges]) + "\n")
    return path


def _state_dict(rows: int, seed: int = 0) -> dict[str, "torch.Tensor"]:
    generator = torch.Generator().manual_seed(seed)

    def normal(*shape: int, scale: float = 0.05) -> torch.Tensor:
        return torch.randn(*shape, generator=generator) * scale

    state = {"token_embedding.weight": normal(rows, WIDTH, scale=0.5), "positional_embedding": normal(77, WIDTH),
             "ln_final.weight": 1 + normal(WIDTH), "ln_final.bias": normal(WIDTH),
             "text_projection": normal(WIDTH, 32), "logit_scale": torch.tensor(4.6),
             "visual.conv1.weight": normal(8, 3, 3, 3)}  # left in the file, as in RN50's
    for i in range(LAYERS):
        block = f"transformer.resblocks.{i}."
        state |= {block + "ln_1.weight": 1 + normal(WIDTH), block + "ln_1.bias": normal(WIDTH),
                  block + "attn.in_proj_weight": normal(3 * WIDTH, WIDTH, scale=0.2),
                  block + "attn.in_proj_bias": normal(3 * WIDTH),
                  block + "attn.out_proj.weight": normal(WIDTH, WIDTH, scale=0.1),
                  block + "attn.out_proj.bias": normal(WIDTH),
                  block + "ln_2.weight": 1 + normal(WIDTH), block + "ln_2.bias": normal(WIDTH),
                  block + "mlp.c_fc.weight": normal(4 * WIDTH, WIDTH, scale=0.1),
                  block + "mlp.c_fc.bias": normal(4 * WIDTH),
                  block + "mlp.c_proj.weight": normal(WIDTH, 4 * WIDTH, scale=0.1),
                  block + "mlp.c_proj.bias": normal(WIDTH)}
    return state


def _save(state: dict, path: Path) -> Path:
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(state, str(path))
    elif path.name.endswith(".jit.pt"):  # a TorchScript archive, the form of OpenAI's RN50.pt
        root = torch.nn.Module()
        for key, value in state.items():
            *parents, leaf = key.split(".")
            module = root
            for name in parents:
                if not hasattr(module, name):
                    module.add_module(name, torch.nn.Module())
                module = getattr(module, name)
            module.register_buffer(leaf, value.half())  # OpenAI's archives hold float16
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; OpenAI's file is one all the same
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.save(torch.jit.script(root), str(path))
    else:
        torch.save(state, str(path))
    return path


@pytest.fixture(scope="module")
def clip_files(tmp_path_factory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("clip")
    merges = _merges()
    _write_vocab(folder / CLIP_VOCAB_FILE, merges)
    state = _state_dict(512 + len(merges) + 2)
    return _save(state, folder / "rn50-small.pt"), state


@pytest.fixture(scope="module")
def clip(clip_files) -> ClipTextEncoder:
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("LANGFOLD_CLIP_VOCAB", raising=False)
        return load_text_encoder("clip", weights=str(clip_files[0]))  # the vocabulary beside the weights


def _reference(state: dict, ids: np.ndarray) -> np.ndarray:
    """CLIP's text transformer as its code builds it, from torch's own layers."""
    with torch.no_grad():
        x = state["token_embedding.weight"][torch.from_numpy(ids)][None] + state["positional_embedding"]
        causal = torch.full((77, 77), float("-inf")).triu(1)
        for i in range(LAYERS):
            def block(name: str) -> torch.Tensor:
                return state[f"transformer.resblocks.{i}.{name}"]

            attention = torch.nn.MultiheadAttention(WIDTH, HEADS, batch_first=True)
            attention.load_state_dict({key.removeprefix("attn."): block(key) for key in (
                "attn.in_proj_weight", "attn.in_proj_bias", "attn.out_proj.weight", "attn.out_proj.bias")})
            h = torch.nn.functional.layer_norm(x, (WIDTH,), block("ln_1.weight"), block("ln_1.bias"))
            x = x + attention(h, h, h, need_weights=False, attn_mask=causal)[0]
            h = torch.nn.functional.layer_norm(x, (WIDTH,), block("ln_2.weight"), block("ln_2.bias"))
            h = torch.nn.functional.linear(h, block("mlp.c_fc.weight"), block("mlp.c_fc.bias"))
            h = torch.nn.functional.linear(h * torch.sigmoid(1.702 * h), block("mlp.c_proj.weight"),
                                           block("mlp.c_proj.bias"))
            x = x + h
        return torch.nn.functional.layer_norm(x, (WIDTH,), state["ln_final.weight"], state["ln_final.bias"])[0].numpy()


def test_clip_tokenizes_with_byte_level_bpe(clip) -> None:
    merges = _merges()
    fold = 512 + merges.index(("fol", "d</w>"))
    centre = 512 + merges.index(("centr", "e</w>"))
    ids, count = clip.token_ids("Fold  the CENTRE xyz")
    # Byte symbols are numbered in code-point order from "!" (byte 33); the second 256 end a word.
    x, y, z_end = ord("x") - 33, ord("y") - 33, 256 + ord("z") - 33
    the = 512 + merges.index(("th", "e</w>"))
    sot, eot = 512 + len(merges), 512 + len(merges) + 1
    assert count == 8 and ids[:8].tolist() == [sot, fold, the, centre, x, y, z_end, eot]
    assert not ids[8:].any()
    ids, count = clip.token_ids("fold " * 100)
    assert count == 77 and ids[0] == sot and ids[-1] == eot and (ids[1:-1] == fold).all()


def test_clip_matches_the_reference_transformer(clip, clip_files) -> None:
    assert (clip.name, clip.width, clip.max_tokens) == ("clip-rn50", WIDTH, 77)
    assert (clip.layers, clip.heads) == (LAYERS, HEADS)  # heads: width / 64, as CLIP sets them
    embedding = clip.encode(TOP_LEFT)
    assert embedding.tokens.shape == (77, WIDTH) and embedding.tokens.dtype == np.float32
    assert embedding.mask.tolist() == [True] * 10 + [False] * 67  # start, the eight words, end
    ids, _ = clip.token_ids(TOP_LEFT)
    np.testing.assert_allclose(embedding.tokens, _reference(clip_files[1], ids), atol=1e-5)


def test_clip_caches_and_is_deterministic(clip, clip_files, no_clip_env, monkeypatch) -> None:
    first = clip.encode(TOP_LEFT)
    again = load_text_encoder("clip", weights=str(clip_files[0])).encode(TOP_LEFT)
    assert np.array_equal(again.tokens, first.tokens) and np.array_equal(again.mask, first.mask)
    assert not np.array_equal(clip.encode("fold the left corner").tokens, first.tokens)
    monkeypatch.setattr(clip, "_run", lambda text: pytest.fail(f"the model ran again for {text!r}"))
    assert clip.encode(TOP_LEFT) is first
    tokens, masks = clip.encode_batch([TOP_LEFT])
    assert tokens.shape == (1, 77, WIDTH) and masks.shape == (1, 77) and np.array_equal(tokens[0], first.tokens)


@pytest.mark.parametrize("suffix", [".safetensors", ".jit.pt"])
def test_clip_reads_each_checkpoint_form(clip, clip_files, tmp_path, monkeypatch, suffix) -> None:
    """safetensors, and OpenAI's TorchScript archive in float16, found through the environment variables."""
    path = _save(clip_files[1], tmp_path / f"weights{suffix}")
    monkeypatch.setenv("LANGFOLD_CLIP_WEIGHTS", str(path))
    monkeypatch.setenv("LANGFOLD_CLIP_VOCAB", str(clip_files[0].parent / CLIP_VOCAB_FILE))
    embedding = load_text_encoder("clip").encode(TOP_LEFT)
    atol = 0 if suffix == ".safetensors" else 0.05  # float16 weights
    np.testing.assert_allclose(embedding.tokens, clip.encode(TOP_LEFT).tokens, atol=atol)


def test_clip_without_weights_says_where_to_put_them(no_clip_env, tmp_path) -> None:
    with pytest.raises(TextEncoderFileError, match="clip_weights=PATH or set LANGFOLD_CLIP_WEIGHTS to an open_clip"):
        load_text_encoder("clip")
    with pytest.raises(FileNotFoundError, match=re.escape(f"clip weights file {tmp_path / 'RN50.pt'} (weights=)")):
        load_text_encoder("clip", weights=str(tmp_path / "RN50.pt"))


def test_clip_without_vocabulary_says_where_to_put_it(no_clip_env, clip_files, tmp_path) -> None:
    weights = _save({"positional_embedding": torch.zeros(77, 8)}, tmp_path / "RN50.pt")
    where = re.escape(f"clip_vocab=PATH, set LANGFOLD_CLIP_VOCAB, or put {CLIP_VOCAB_FILE} next to the weights")
    with pytest.raises(TextEncoderFileError, match=where):
        load_text_encoder("clip", weights=str(weights))
    vocab = _write_vocab(tmp_path / "short.txt.gz", _merges()[:5])
    with pytest.raises(TextEncoderError, match="gives 519 tokens but token_embedding in .* has 535 rows"):
        load_text_encoder("clip", weights=str(clip_files[0]), vocab=str(vocab))
    with pytest.raises(TextEncoderError, match="lack token_embedding.weight"):
        load_text_encoder("clip", weights=str(weights), vocab=str(vocab))
