"""A tiny random-weight LLaVA-1.5-style pair of GGUF files, written with the `gguf` package.

The text model is a 2-layer llama with a SentencePiece-style vocabulary (byte
fallback plus printable ASCII), the projector a 2-layer CLIP vision tower with the
LLaVA MLP projector ("mlp"). Both follow the key and tensor names llama.cpp's
loaders (src/llama-model.cpp, tools/mtmd/clip.cpp) read, so llama.cpp's real image
path runs on them: image decoding, the vision tower, projection into the text
model's embedding space, then generation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TEXT_EMBD = 64
TEXT_HEADS = 4
TEXT_FF = 128
VISION_EMBD = 32
VISION_HEADS = 2
VISION_FF = 64
IMAGE_SIZE = 28
PATCH_SIZE = 14
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


@dataclass(frozen=True)
class Vocabulary:
    tokens: list[str]
    scores: list[float]
    types: list[int]
    bos: int = 1
    eos: int = 2
    unk: int = 0
    add_space_prefix: bool = True


def byte_fallback_vocabulary() -> Vocabulary:
    """Special tokens, the 256 byte tokens, "▁" and printable ASCII, a few merges."""
    from gguf import TokenType

    tokens = ["<unk>", "<s>", "</s>"]
    types = [TokenType.UNKNOWN, TokenType.CONTROL, TokenType.CONTROL]
    tokens += [f"<0x{b:02X}>" for b in range(256)]
    types += [TokenType.BYTE] * 256
    pieces = ["\u2581"] + [chr(c) for c in range(33, 127)]
    pieces += ["\u2581Action", "\u2581Thought", "\u2581Distance", "\u2581New", "\u2581Planning", "\u2581the", "\u2581to"]
    tokens += pieces
    types += [TokenType.NORMAL] * len(pieces)
    # SentencePiece merges by score: longer pieces first.
    scores = [0.0] * (3 + 256) + [float(len(p)) - 10.0 for p in pieces]
    return Vocabulary(tokens, scores, [int(t) for t in types])


def vocabulary_of(gguf_path: Path) -> Vocabulary:
    """The SentencePiece vocabulary of an existing GGUF (e.g. Gemma 3's 262k tokens),
    for stand-ins whose constraint cost should be realistic."""
    from gguf import GGUFReader

    fields = GGUFReader(gguf_path).fields
    get = lambda key: fields[key].contents()  # noqa: E731
    if get("tokenizer.ggml.model") != "llama":
        raise ValueError(f"{gguf_path}: only SentencePiece ('llama') vocabularies are supported here")
    return Vocabulary(get("tokenizer.ggml.tokens"), get("tokenizer.ggml.scores"), get("tokenizer.ggml.token_type"),
                      get("tokenizer.ggml.bos_token_id"), get("tokenizer.ggml.eos_token_id"),
                      get("tokenizer.ggml.unknown_token_id"), bool(get("tokenizer.ggml.add_space_prefix")))


def _normal(rng, *shape, scale=0.05) -> np.ndarray:
    return (rng.standard_normal(shape) * scale).astype(np.float32)


def write_text_model(path: Path, seed: int = 0, vocab: Vocabulary | None = None) -> Path:
    import gguf

    rng = np.random.default_rng(seed)
    vocab = vocab or byte_fallback_vocabulary()
    tokens = vocab.tokens
    w = gguf.GGUFWriter(path, arch="llama")
    w.add_name("tiny-llava-text")
    w.add_context_length(2048)
    w.add_embedding_length(TEXT_EMBD)
    w.add_block_count(2)
    w.add_feed_forward_length(TEXT_FF)
    w.add_head_count(TEXT_HEADS)
    w.add_head_count_kv(TEXT_HEADS)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_rope_dimension_count(TEXT_EMBD // TEXT_HEADS)
    w.add_vocab_size(len(tokens))
    w.add_tokenizer_model("llama")
    w.add_token_list(tokens)
    w.add_token_scores(vocab.scores)
    w.add_token_types(vocab.types)
    w.add_unk_token_id(vocab.unk)
    w.add_bos_token_id(vocab.bos)
    w.add_eos_token_id(vocab.eos)
    w.add_add_bos_token(True)
    w.add_add_space_prefix(vocab.add_space_prefix)
    # numpy shapes are (out, in), as in PyTorch; gguf writes them reversed, as ggml wants.
    # float16 keeps a 262k-token stand-in at 67 MB
    w.add_tensor("token_embd.weight", _normal(rng, len(tokens), TEXT_EMBD, scale=0.5).astype(np.float16))
    w.add_tensor("output_norm.weight", np.ones(TEXT_EMBD, np.float32))
    w.add_tensor("output.weight", _normal(rng, len(tokens), TEXT_EMBD, scale=0.5).astype(np.float16))
    for i in range(2):
        for name in ("attn_q", "attn_k", "attn_v", "attn_output"):
            w.add_tensor(f"blk.{i}.{name}.weight", _normal(rng, TEXT_EMBD, TEXT_EMBD))
        w.add_tensor(f"blk.{i}.attn_norm.weight", np.ones(TEXT_EMBD, np.float32))
        w.add_tensor(f"blk.{i}.ffn_norm.weight", np.ones(TEXT_EMBD, np.float32))
        w.add_tensor(f"blk.{i}.ffn_gate.weight", _normal(rng, TEXT_FF, TEXT_EMBD))
        w.add_tensor(f"blk.{i}.ffn_up.weight", _normal(rng, TEXT_FF, TEXT_EMBD))
        w.add_tensor(f"blk.{i}.ffn_down.weight", _normal(rng, TEXT_EMBD, TEXT_FF))
    _finish(w)
    return path


def write_projector(path: Path, seed: int = 1) -> Path:
    import gguf

    rng = np.random.default_rng(seed)
    n_patches = (IMAGE_SIZE // PATCH_SIZE) ** 2
    w = gguf.GGUFWriter(path, arch="clip")
    w.add_name("tiny-llava-projector")
    w.add_bool("clip.has_text_encoder", False)
    w.add_bool("clip.has_vision_encoder", True)
    w.add_bool("clip.has_llava_projector", True)
    w.add_string("clip.projector_type", "mlp")
    w.add_uint32("clip.vision.image_size", IMAGE_SIZE)
    w.add_uint32("clip.vision.patch_size", PATCH_SIZE)
    w.add_uint32("clip.vision.embedding_length", VISION_EMBD)
    w.add_uint32("clip.vision.feed_forward_length", VISION_FF)
    w.add_uint32("clip.vision.projection_dim", TEXT_EMBD)
    w.add_uint32("clip.vision.attention.head_count", VISION_HEADS)
    w.add_float32("clip.vision.attention.layer_norm_epsilon", 1e-5)
    w.add_uint32("clip.vision.block_count", 2)
    w.add_array("clip.vision.image_mean", CLIP_MEAN)
    w.add_array("clip.vision.image_std", CLIP_STD)
    w.add_bool("clip.use_gelu", False)
    w.add_tensor("v.class_embd", _normal(rng, VISION_EMBD))
    w.add_tensor("v.patch_embd.weight", _normal(rng, VISION_EMBD, 3, PATCH_SIZE, PATCH_SIZE))
    w.add_tensor("v.position_embd.weight", _normal(rng, n_patches + 1, VISION_EMBD))
    w.add_tensor("v.pre_ln.weight", np.ones(VISION_EMBD, np.float32))
    w.add_tensor("v.pre_ln.bias", np.zeros(VISION_EMBD, np.float32))
    for i in range(2):
        for name in ("attn_q", "attn_k", "attn_v", "attn_out"):
            w.add_tensor(f"v.blk.{i}.{name}.weight", _normal(rng, VISION_EMBD, VISION_EMBD))
            w.add_tensor(f"v.blk.{i}.{name}.bias", np.zeros(VISION_EMBD, np.float32))
        for name in ("ln1", "ln2"):
            w.add_tensor(f"v.blk.{i}.{name}.weight", np.ones(VISION_EMBD, np.float32))
            w.add_tensor(f"v.blk.{i}.{name}.bias", np.zeros(VISION_EMBD, np.float32))
        w.add_tensor(f"v.blk.{i}.ffn_up.weight", _normal(rng, VISION_FF, VISION_EMBD))
        w.add_tensor(f"v.blk.{i}.ffn_up.bias", np.zeros(VISION_FF, np.float32))
        w.add_tensor(f"v.blk.{i}.ffn_down.weight", _normal(rng, VISION_EMBD, VISION_FF))
        w.add_tensor(f"v.blk.{i}.ffn_down.bias", np.zeros(VISION_EMBD, np.float32))
    # a projector as strong as the token embeddings, so that images visibly move the logits
    w.add_tensor("mm.0.weight", _normal(rng, TEXT_EMBD, VISION_EMBD, scale=0.3))
    w.add_tensor("mm.0.bias", np.zeros(TEXT_EMBD, np.float32))
    w.add_tensor("mm.2.weight", _normal(rng, TEXT_EMBD, TEXT_EMBD, scale=0.3))
    w.add_tensor("mm.2.bias", np.zeros(TEXT_EMBD, np.float32))
    _finish(w)
    return path


def _finish(writer) -> None:
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def build_llava_pair(folder: Path, vocab: Vocabulary | None = None) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    return write_text_model(folder / "tiny-llava.gguf", vocab=vocab), write_projector(folder / "tiny-llava-mmproj.gguf")
