"""transformers backend: causal LMs and image-text-to-text models by local path,
constrained with outlines (regex / JSON schema), with KV prefix reuse."""

from __future__ import annotations

import copy
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..decoding.constraint import render_json_schema, render_regex
from ..decoding.loop import decode_answer
from ..decoding.matchers import FreeText, OutlinesMatcher
from ..errors import ModelError
from .base import Completion, CompletionRequest
from .layout import completion_text
from .registry import ModelSpec
from .prefill import PREFILL_CHUNK, aligned_batches, aligned_reuse, reusable_prefix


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


@dataclass
class TransformersBackend:
    model_obj: object
    tokenizer: object
    processor: object | None
    model: str
    context_size: int
    grammar_dir: Path | None = None
    action_scores: bool = False
    name: str = "transformers"
    _vocabulary: object = field(default=None, init=False, repr=False)
    _token_texts: dict | None = field(default=None, init=False, repr=False)
    _indexes: dict = field(default_factory=dict, init=False, repr=False)
    _held: list[int] = field(default_factory=list, init=False, repr=False)
    _past: object = field(default=None, init=False, repr=False)
    _uncroppable: bool = field(default=False, init=False, repr=False)
    _checkpoint: tuple | None = field(default=None, init=False, repr=False)
    _last_prompt: list[int] = field(default_factory=list, init=False, repr=False)
    _cache_kwarg: str | None = field(default=None, init=False, repr=False)
    _enders: dict = field(default_factory=dict, init=False, repr=False)
    _image_tokens: dict = field(default_factory=dict, init=False, repr=False)
    _whole_chunks: int = field(default=0, init=False, repr=False)

    @classmethod
    def from_spec(cls, spec: ModelSpec, *, n_ctx=None, grammar_dir=None, action_scores=False) -> "TransformersBackend":
        path = spec.locate()
        model, tokenizer, processor = load_model(path, spec.gguf, spec.images or _is_multimodal(path))
        ctx = n_ctx or spec.context_size or getattr(model.config, "max_position_embeddings", 4096)
        return cls(model, tokenizer, processor, spec.name, ctx, grammar_dir, action_scores)

    # -- text and tokens --------------------------------------------------
    def prompt_text(self, system: str, user: str, images=()) -> str:
        owner = self.processor if self.processor is not None else self.tokenizer
        if not getattr(owner, "chat_template", None):
            return completion_text(system, user)

        def content(text: str):
            if self.processor is None:
                return text
            return [{"type": "image"} for _ in images] + [{"type": "text", "text": text}]

        try:
            return owner.apply_chat_template([{"role": "system", "content": system},
                                              {"role": "user", "content": content(user)}],
                                             add_generation_prompt=True, tokenize=False)
        except Exception:  # some templates reject a system role: fold it into the user turn
            return owner.apply_chat_template([{"role": "user", "content": content(system + "\n\n" + user)}],
                                             add_generation_prompt=True, tokenize=False)

    def count_tokens(self, text: str) -> int:
        return len(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def _require_images(self) -> None:
        if self.processor is None:
            raise ModelError(f"model {self.model} takes no images; use --system two-stage")

    def count_image_tokens(self, images) -> int:
        """The processor's expansion of one image placeholder, measured once per image size."""
        if not images:
            return 0
        self._require_images()
        from PIL import Image

        total = 0
        for _, path in images:
            with Image.open(path) as im:
                size = im.size
                if size not in self._image_tokens:
                    with_image = self.processor(text=self.prompt_text("", "x", [("", path)]), images=[im.convert("RGB")],
                                                return_tensors="pt")["input_ids"].shape[-1]
                    without = self.processor(text=self.prompt_text("", "x"), return_tensors="pt")["input_ids"].shape[-1]
                    self._image_tokens[size] = with_image - without
            total += self._image_tokens[size]
        return total

    def _letter_token_ids(self, labels) -> dict[str, int]:
        """The token that is exactly each letter (what follows ``Action: ``), looked up
        by its text: tokenizing the bare letter gives "▁A" in SentencePiece
        vocabularies that add a space prefix."""
        texts = self._texts()
        missing = [l for l in labels if not texts.get(l)]
        if missing:
            raise ModelError(f"{self.model} has no token for the option letters {missing}: action scores need one")
        return {l: texts[l][0] for l in labels}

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

    def reset_cache(self) -> None:
        """Forget every cached prompt state: the next prompt is evaluated from scratch."""
        self._past, self._checkpoint, self._held, self._last_prompt = None, None, [], []
        self._whole_chunks = 0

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

    # -- generation --------------------------------------------------------
    def _inputs(self, request: CompletionRequest):
        text = self.prompt_text(request.system, request.user, request.images)
        if request.images:
            self._require_images()
            from PIL import Image

            pics = [Image.open(p).convert("RGB") for _, p in request.images]
            return self.processor(text=text, images=pics, return_tensors="pt")
        return self.tokenizer(text, return_tensors="pt", add_special_tokens=not bool(getattr(self.tokenizer, "chat_template", None)))

    def _forward(self, input_ids, **extra):
        """One forward pass on top of the held cache (the kwarg was renamed in transformers 5)."""
        torch, _ = _import_stack()
        if self._cache_kwarg is None:
            import inspect

            params = inspect.signature(self.model_obj.forward).parameters
            self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        with torch.no_grad():
            out = self.model_obj(input_ids=input_ids, use_cache=True, **{self._cache_kwarg: self._past}, **extra)
        self._past = out.get("cache") or out.get("past_key_values")
        return out.logits[0, -1]

    def _prefill(self, inputs):
        """First forward pass; text prompts reuse what a KV cache already holds.

        Prompts are evaluated in batches cut at multiples of ``PREFILL_CHUNK``, and a
        cache is reused in whole chunks only (``sampling.aligned_batches``), so an
        answer does not depend on what was cached before. Caches that can be cut
        back (most) are cropped to the reusable prefix. Those that cannot (Gemma 3's
        sliding-window layers keep only the last window) get a checkpoint instead: a
        copy of the cache at the last chunk boundary before the prompt stops agreeing
        with the previous one (the task description and instruction, within an
        episode), kept for the next prompt that starts the same way.
        """
        ids = inputs["input_ids"][0].tolist()
        common = reusable_prefix(self._held, ids, self.context_size)
        extra = {k: v for k, v in inputs.items() if k not in ("input_ids", "attention_mask")}
        start = 0 if "pixel_values" in inputs else self._resume(ids, aligned_reuse(common, self._whole_chunks))
        if start == 0:
            self._past = None
        cached = start
        if extra:  # images: one pass over the whole prompt, every time
            logits = self._forward(inputs["input_ids"], **extra)
        else:
            split = len(ids)
            if self._uncroppable:
                split = max(start, aligned_reuse(reusable_prefix(self._last_prompt, ids, self.context_size), len(ids)))
            for a, b in aligned_batches(start, len(ids)):
                logits = self._forward(inputs["input_ids"][:, a:b])
                if b == split and split < len(ids):
                    self._checkpoint = (ids[:split], copy.deepcopy(self._past))
        self._held, self._last_prompt = ids, ids
        self._whole_chunks = 0 if extra else (len(ids) // PREFILL_CHUNK) * PREFILL_CHUNK
        return logits, cached, len(ids)

    def _resume(self, ids: list[int], prefix: int) -> int:
        """Leave in ``self._past`` a cache holding the first N tokens of ``ids``; returns N."""
        if self._past is not None and not self._uncroppable:
            surplus = self._past.get_seq_length() - prefix
            try:
                if surplus > 0:
                    self._past.crop(-surplus)  # a negative crop removes tokens, in transformers 4 and 5
                return prefix
            except (ValueError, RuntimeError, NotImplementedError, AttributeError):
                self._uncroppable = True
        if self._checkpoint is not None:
            held, cache = self._checkpoint
            if len(held) < len(ids) and ids[: len(held)] == held:
                self._past = copy.deepcopy(cache)
                return len(held)
        return 0

    def complete(self, request: CompletionRequest) -> Completion:
        started = time.perf_counter()
        logits, cached, n_in = self._prefill(self._inputs(request))
        prefill = time.perf_counter() - started
        eos = set(np.atleast_1d(self.model_obj.generation_config.eos_token_id or self.tokenizer.eos_token_id or []).tolist())
        letters = (lambda: self._letter_token_ids(request.option_labels)) if self.action_scores else None
        answer = decode_answer(_Source(self, logits, eos), self.matcher(request.constraint),
                               budget=request.token_budget(n_in, self.context_size), temperature=request.temperature,
                               rng=np.random.default_rng(request.seed), labels=request.option_labels, letter_tokens=letters)
        return Completion(answer.text, n_in, len(answer.tokens), time.perf_counter() - started, cached,
                          answer.option_scores, answer.stop_reason, prefill)


class _Source:
    """The decoding loop's view of the model: logits after the held tokens."""

    def __init__(self, backend: TransformersBackend, logits, eos: set[int]):
        self._backend, self._logits, self._eos = backend, logits, eos

    def logits(self) -> np.ndarray:
        return self._logits.float().numpy().copy()

    def feed(self, tokens: list[int]) -> None:
        torch, _ = _import_stack()
        self._logits = self._backend._forward(torch.tensor([tokens]))
        self._backend._held.extend(tokens)

    def is_end(self, token: int) -> bool:
        return token in self._eos

    def text(self, tokens: list[int]) -> str:
        return self._backend.tokenizer.decode(tokens, skip_special_tokens=True)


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
