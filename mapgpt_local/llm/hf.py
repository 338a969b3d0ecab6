"""transformers engine: causal LMs and image-text-to-text models by local path (or a
GGUF through ``gguf_file=``), constrained with outlines-core (regex / JSON schema)."""

from __future__ import annotations

import contextlib
import copy
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..decoding.constraint import render_json_schema, render_regex
from ..decoding.matchers import FreeText, OutlinesMatcher
from ..errors import ModelError
from .base import CompletionRequest
from .layout import completion_text
from .local import LocalBackend
from .registry import ModelSpec

if TYPE_CHECKING:
    import outlines_core
    from transformers import PreTrainedModel, PreTrainedTokenizerBase, ProcessorMixin


def _import_stack():
    try:
        import torch
        import transformers
    except ImportError:
        raise ModelError("the transformers backend needs the [hf] extra: pip install -e '.[hf]'") from None
    return torch, transformers


def load_model(path: Path, gguf: bool, images: bool):
    """(model, tokenizer, processor-or-None) from a folder, or a GGUF file via ``gguf_file=``."""
    torch, transformers = _import_stack()
    kwargs = {}
    folder = path
    if gguf:
        folder, kwargs = path.parent, {"gguf_file": path.name}
    if not folder.exists():
        raise ModelError(f"model path {path} does not exist")
    try:
        if images:
            processor = transformers.AutoProcessor.from_pretrained(folder, **kwargs)
            model = transformers.AutoModelForImageTextToText.from_pretrained(folder, dtype=torch.float32, **kwargs)
            tokenizer = processor.tokenizer
        else:
            processor = None
            tokenizer = transformers.AutoTokenizer.from_pretrained(folder, **kwargs)
            model = transformers.AutoModelForCausalLM.from_pretrained(folder, dtype=torch.float32, **kwargs)
    except (OSError, ValueError) as exc:
        raise ModelError(f"transformers could not load {path}: {exc}") from None
    model.eval()
    return model, tokenizer, processor


class TorchSequence:
    """A transformers model's KV cache as a ``llm.local.KVSequence``.

    Caches that can be cut back (most) are cropped to the reusable prefix. Those
    that cannot (Gemma 3's sliding-window layers keep only the last window) keep a
    copy at each ``savepoint`` instead (the task description and instruction,
    within an episode), resumed when a prompt starts the same way."""

    def __init__(self, model, eos: set[int]):
        self.model, self.eos = model, eos
        self.held: list[int] = []
        self.whole_chunks = 0
        self._past = None
        self._logits = None
        self.uncroppable = False
        self._checkpoint: tuple[list[int], object] | None = None
        self._cache_kwarg: str | None = None

    def keep(self, n: int) -> None:
        if n == 0 or self._past is None:
            self._reset()
            return
        if not self.uncroppable:
            surplus = self._past.get_seq_length() - n
            try:
                if surplus > 0:
                    self._past.crop(-surplus)  # a negative crop removes tokens, in transformers 4 and 5
                del self.held[n:]
                self.whole_chunks = min(self.whole_chunks, n)
                return
            except (ValueError, RuntimeError, NotImplementedError, AttributeError):
                self.uncroppable = True
        if self._checkpoint is not None:
            tokens, cache = self._checkpoint
            if len(tokens) <= n and self.held[: len(tokens)] == tokens:
                self._past, self.held = copy.deepcopy(cache), list(tokens)
                self.whole_chunks = min(self.whole_chunks, len(tokens))
                return
        self._reset()

    def _reset(self) -> None:
        self._past, self.held, self.whole_chunks = None, [], 0

    def adopt(self, reusable, better_than: int) -> None:
        return None  # one sequence

    def savepoint(self) -> None:
        if self.uncroppable:
            self._checkpoint = (list(self.held), copy.deepcopy(self._past))

    def forward(self, input_ids, **extra) -> None:
        """One forward pass on top of the held cache (the kwarg was renamed in transformers 5)."""
        torch, _ = _import_stack()
        if self._cache_kwarg is None:
            import inspect

            params = inspect.signature(self.model.forward).parameters
            self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        with torch.no_grad():
            out = self.model(input_ids=input_ids, use_cache=True, **{self._cache_kwarg: self._past}, **extra)
        self._past = out.get("cache") or out.get("past_key_values")
        self._logits = out.logits[0, -1]

    def evaluate(self, tokens: list[int]) -> None:
        torch, _ = _import_stack()
        self.forward(torch.tensor([tokens]))
        self.held.extend(tokens)

    def step(self, token: int) -> None:
        self.evaluate([token])

    def logits(self) -> np.ndarray:
        return self._logits.float().numpy().copy()

    def is_end(self, token: int) -> bool:
        return token in self.eos

    def generating(self):
        return contextlib.nullcontext()


@dataclass
class TransformersEngine:
    """A transformers causal LM or image-text-to-text model, as an engine of
    ``llm.local.LocalBackend``; answers constrained with outlines-core."""

    model_obj: "PreTrainedModel"
    tokenizer: "PreTrainedTokenizerBase"
    processor: "ProcessorMixin | None"
    model: str
    context_size: int
    grammar_dir: Path | None = None
    name: str = "transformers"
    parallel: bool = False  # one model, one sequence: serve it (vLLM, SGLang) for episodes in flight
    sequence: TorchSequence = field(init=False)
    _vocabulary: "outlines_core.Vocabulary | None" = field(default=None, init=False, repr=False)
    _token_texts: dict | None = field(default=None, init=False, repr=False)
    _indexes: dict = field(default_factory=dict, init=False, repr=False)
    _enders: dict = field(default_factory=dict, init=False, repr=False)
    _image_tokens: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        eos = self.model_obj.generation_config.eos_token_id or self.tokenizer.eos_token_id or []
        self.sequence = TorchSequence(self.model_obj, set(np.atleast_1d(eos).tolist()))

    def sequences(self) -> list[TorchSequence]:
        return [self.sequence]

    def takes_images(self) -> bool:
        return self.processor is not None

    # -- text and tokens --------------------------------------------------
    def chat_prompt(self, system: str, user: str, n_images: int = 0) -> str:
        owner = self.processor if self.processor is not None else self.tokenizer
        if not getattr(owner, "chat_template", None):
            return completion_text(system, user)

        def content(text: str):
            if self.processor is None:
                return text
            return [{"type": "image"} for _ in range(n_images)] + [{"type": "text", "text": text}]

        try:
            return owner.apply_chat_template([{"role": "system", "content": system},
                                              {"role": "user", "content": content(user)}],
                                             add_generation_prompt=True, tokenize=False)
        except Exception:  # some templates reject a system role: fold it into the user turn
            return owner.apply_chat_template([{"role": "user", "content": content(system + "\n\n" + user)}],
                                             add_generation_prompt=True, tokenize=False)

    def tokenize(self, text: str) -> list[int]:
        add_special = not bool(getattr(self.tokenizer, "chat_template", None))
        return self.tokenizer(text, add_special_tokens=add_special)["input_ids"]

    def count_tokens(self, text: str) -> int:
        return len(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def decoder(self):
        return lambda tokens: self.tokenizer.decode(tokens, skip_special_tokens=True)

    def letter_token(self, letter: str) -> int | None:
        """Looked up by its text: tokenizing the bare letter gives "▁A" in
        SentencePiece vocabularies that add a space prefix."""
        ids = self._texts().get(letter)
        return ids[0] if ids else None

    def token_pieces(self) -> list[tuple[int, str]]:
        return [(i, text) for text, ids in self._texts().items() for i in ids]

    def _ending_tokens(self, end: str) -> np.ndarray:
        """The ids of the tokens whose text holds ``end`` (what may close a field)."""
        if end not in self._enders:
            self._enders[end] = np.array(sorted(i for t, ids in self._texts().items() if end in t for i in ids),
                                         dtype=np.int64)
        return self._enders[end]

    def _texts(self) -> dict[str, list[int]]:
        if self._token_texts is None:
            self._token_texts = token_texts(self.tokenizer)
        return self._token_texts

    def compile_constraint(self, c):
        """The outlines-core index for this answer shape and option set, built on first
        use (about 0.4 s over Gemma's 262k-token vocabulary) and kept: options are
        lettered in order, so a run meets only a few dozen distinct sets."""
        from outlines_core import Index

        if self._vocabulary is None:
            from outlines_core import Vocabulary

            self._vocabulary = Vocabulary(self.tokenizer.eos_token_id, self._texts())
        if c.response_format == "json":
            from outlines_core.json_schema import build_regex_from_schema

            schema = render_json_schema(c, self.grammar_dir)
            for prop in schema["properties"].values():  # bounds are enforced while decoding (grammars/README.md)
                prop.pop("maxLength", None)
            # one optional space between JSON tokens: free whitespace lets small models pad forever
            regex = build_regex_from_schema(json.dumps(schema), whitespace_pattern=r"[ ]?")
        else:
            regex = render_regex(c, self.grammar_dir)
        if regex not in self._indexes:
            try:
                self._indexes[regex] = Index(regex, self._vocabulary)
            except ValueError as exc:
                raise ModelError(f"model {self.model} cannot follow the answer grammar: {exc}") from None
        return self._indexes[regex]

    def matcher(self, constraint):
        """The decoding loop's matcher for ``constraint`` (None: unconstrained)."""
        if constraint is None:
            return FreeText()
        from outlines_core import Guide

        return OutlinesMatcher(Guide(self.compile_constraint(constraint)), constraint, self._ending_tokens)

    # -- images -----------------------------------------------------------
    def image_positions(self, path: Path) -> int:
        """The processor's expansion of one image placeholder, measured once per image size."""
        from PIL import Image

        with Image.open(path) as im:
            size = im.size
            if size not in self._image_tokens:
                with_image = self.processor(text=self.chat_prompt("", "x", 1), images=[im.convert("RGB")],
                                            return_tensors="pt")["input_ids"].shape[-1]
                without = self.processor(text=self.chat_prompt("", "x"), return_tensors="pt")["input_ids"].shape[-1]
                self._image_tokens[size] = with_image - without
        return self._image_tokens[size]

    def _image_inputs(self, system: str, user: str, images):
        from PIL import Image

        pics = [Image.open(p).convert("RGB") for _, p in images]
        return self.processor(text=self.chat_prompt(system, user, len(images)), images=pics, return_tensors="pt")

    def prompt_positions(self, system: str, user: str, images) -> int:
        return self._image_inputs(system, user, images)["input_ids"].shape[-1]

    def prefill_images(self, sequence: TorchSequence, request: CompletionRequest) -> tuple[list[int], int]:
        """The processor's inputs, images included, in one forward pass from an empty cache."""
        inputs = self._image_inputs(request.system, request.user, request.images)
        ids = inputs["input_ids"][0].tolist()
        if len(ids) + 1 > self.context_size:
            raise ModelError(f"prompt of {len(ids)} tokens does not fit the context of {self.context_size}")
        extra = {k: v for k, v in inputs.items() if k not in ("input_ids", "attention_mask")}
        sequence.keep(0)
        sequence.forward(inputs["input_ids"], **extra)
        sequence.held = ids
        return ids, 0


def load(spec: ModelSpec, *, n_ctx=None, grammar_dir=None, action_scores=False, lora: Path | None = None,
         forced_tokens: str = "one-at-a-time") -> LocalBackend:
    """``lora``: a LoRA GGUF or a peft adapter folder (default: the registry entry's),
    applied with peft and merged (same answers, no extra cost). ``forced_tokens``:
    see ``decoding.loop.decode_answer``."""
    path = spec.locate()
    model, tokenizer, processor = load_model(path, spec.gguf, spec.images or _is_multimodal(path))
    trained_on = None if lora else spec.trained_on()
    lora = lora or spec.lora_path()
    if lora is not None:
        model = with_adapter(model, Path(lora))
    engine = TransformersEngine(model, tokenizer, processor, spec.name, context_size(spec, model, n_ctx), grammar_dir)
    return LocalBackend(engine, engine.sequence, action_scores, forced_tokens, trained_on)


def context_size(spec: ModelSpec, model, n_ctx: int | None = None) -> int:
    """``--n-ctx``, else the registry entry's, else the model's own limit."""
    return n_ctx or spec.context_size or getattr(model.config, "max_position_embeddings", 4096)


def with_adapter(model, path: Path):
    """``model`` with a LoRA adapter merged into its weights: a peft folder, or the
    llama.cpp LoRA GGUF that ``export-lora`` writes (one file for both backends)."""
    try:
        from peft import PeftModel
    except ImportError:
        raise ModelError("a LoRA adapter in the transformers backend needs peft (the [train] extra)") from None
    if path.is_file():
        from ..navigator.lora_gguf import apply_lora_gguf

        return apply_lora_gguf(model, path)
    folder = path
    if not (folder / "adapter_config.json").is_file():
        raise ModelError(f"{folder} is neither a LoRA GGUF nor a peft adapter folder (no adapter_config.json)")
    try:
        merged = PeftModel.from_pretrained(model, str(folder)).merge_and_unload()
    except (ValueError, KeyError, RuntimeError) as exc:
        raise ModelError(f"peft could not apply the adapter {folder} to this model: {exc}") from None
    merged.eval()
    return merged


def load_for_training(spec: ModelSpec):
    """(the base causal LM in train mode, its engine): the engine renders and
    tokenizes prompts exactly as this backend's run does."""
    path = spec.locate()
    model, tokenizer, _ = load_model(path, spec.gguf, images=False)
    return model, TransformersEngine(model, tokenizer, None, spec.name, context_size(spec, model))


_BYTE_TOKEN = re.compile(r"^<0x([0-9A-Fa-f]{2})>$")


def token_texts(tokenizer) -> dict[str, list[int]]:
    """Each token's text as it appears in generated output -> the token ids spelling it.

    SentencePiece vocabularies (Gemma, Llama 2) mark a leading space with U+2581 and
    spell single bytes as <0xNN>; byte-level BPE vocabularies decode through the
    tokenizer. Special tokens are left out (outlines-core takes EOS separately).
    """
    vocab = tokenizer.get_vocab()
    special = set(tokenizer.all_special_ids)
    sentencepiece = sum(t.startswith("\u2581") for t in vocab) > len(vocab) // 10
    texts: dict[str, list[int]] = {}
    for token, tid in vocab.items():
        if tid in special:
            continue
        if sentencepiece:
            byte = _BYTE_TOKEN.match(token)
            if byte:
                value = int(byte.group(1), 16)
                if value >= 0x80:
                    continue  # a fragment of a multi-byte character: never needed by the grammar
                text = chr(value)
            else:
                text = token.replace("\u2581", " ")
        else:
            text = tokenizer.convert_tokens_to_string([token])
        if text:
            texts.setdefault(text, []).append(tid)
    return texts


def _is_multimodal(path: Path) -> bool:
    config = (path if path.is_dir() else path.parent) / "config.json"
    if not config.is_file():
        return False
    try:
        data = json.loads(config.read_text())
    except json.JSONDecodeError:
        return False
    return "vision_config" in data
