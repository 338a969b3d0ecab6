"""A GGUF model through llama-cpp-python, as an engine of ``llm.local.LocalBackend``.

Text prompts: ``llm`` is a vocabulary-only ``Llama`` (tokenizer, chat template) and
the weights decode in a ``context.SequenceContext`` of their own, one sequence per
episode in flight. With a projector, ``llm`` is the full model with its vision chat
handler, which supplies the chat template and the mtmd context, on the one
sequence of its own context (``llama_object``).
"""

from __future__ import annotations

import os
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from ...decoding.constraint import AnswerConstraint, render_checked_gbnf, render_lark
from ...decoding.matchers import FreeText, LLGuidanceMatcher, TokenMatcher
from ...errors import ModelError
from ..base import CompletionRequest
from ..layout import completion_text, messages
from ..local import KVSequence, LocalBackend
from ..prefill import PREFILL_CHUNK, aligned_batches, aligned_reuse, common_prefix
from ..registry import ModelSpec
from . import mtmd
from .capi import Vocabulary, Weights, check_version, quiet_stderr
from .context import SequenceContext
from .gbnf import GBNFMatcher
from .llama_object import LlamaObjectSequence

if TYPE_CHECKING:
    from llama_cpp import Llama
    from llguidance import LLTokenizer


def check_gguf(path: Path) -> None:
    if path.is_dir():
        raise ModelError(f"{path} is a folder: the llama-cpp backend takes a .gguf file "
                         "(a Hugging Face model folder goes with --backend transformers)")
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"GGUF":
        raise ModelError(f"{path} is not a GGUF file (starts with {magic!r}); is it corrupt or a different format?")


@dataclass
class LlamaCppEngine:
    llm: "Llama"
    vocabulary: Vocabulary
    held_sequences: list[KVSequence]
    model: str
    context_size: int
    grammar_engine: str = "llguidance"
    grammar_dir: Path | None = None
    chat_format: str = "auto"
    weights: Weights | None = None  # the text path's weights and context, kept alive with the engine
    context: SequenceContext | None = None
    name: str = "llama-cpp"
    parallel: bool = True
    _lltokenizer: "LLTokenizer | None" = field(default=None, init=False, repr=False)
    _letters: dict | None = field(default=None, init=False, repr=False)
    _pieces: list[bytes] | None = field(default=None, init=False, repr=False)

    def sequences(self) -> list[KVSequence]:
        return self.held_sequences

    def takes_images(self) -> bool:
        return self.llm.chat_handler is not None

    # -- text and tokens ------------------------------------------------------
    def chat_prompt(self, system: str, user: str, n_images: int = 0) -> str:
        if self.takes_images():
            return mtmd.handler_prompt(self.llm.chat_handler, system, user, n_images)
        template = self.llm.metadata.get("tokenizer.chat_template") if self.chat_format == "auto" else None
        if template:
            from llama_cpp.llama_chat_format import Jinja2ChatFormatter

            eos = self.llm.detokenize([self.llm.token_eos()]).decode(errors="ignore")
            bos = self.llm.detokenize([self.llm.token_bos()]).decode(errors="ignore")
            try:
                formatter = Jinja2ChatFormatter(template=template, eos_token=eos, bos_token=bos)
                return formatter(messages=messages(system, user)).prompt
            except Exception as exc:  # jinja2's TemplateError, or whatever the template raises
                raise ModelError(f"the chat template of {self.model} (tokenizer.chat_template in the GGUF) "
                                 f"failed: {type(exc).__name__}: {exc}; pass --chat-format to use another") from None
        return completion_text(system, user)

    def tokenize(self, text: str) -> list[int]:
        """Prompt tokens, with one BOS (a chat template may already write it)."""
        bos = self.llm.detokenize([self.llm.token_bos()], special=True).decode(errors="ignore")
        return self.llm.tokenize(text.encode(), add_bos=not (bos and text.startswith(bos)), special=True)

    def count_tokens(self, text: str) -> int:
        return len(self.llm.tokenize(text.encode(), add_bos=False, special=True))

    def decoder(self) -> Callable[[list[int]], str]:
        """The answer's text, each token detokenized once."""
        state = {"bytes": b"", "n": 0}

        def text(tokens: list[int]) -> str:
            state["bytes"] += self.llm.detokenize(tokens[state["n"]:])
            state["n"] = len(tokens)
            return state["bytes"].decode(errors="ignore")

        return text

    def letter_token(self, letter: str) -> int | None:
        """Tokenizing the bare letter is not enough for SentencePiece vocabularies
        that add a space prefix ("A" -> "▁A" or "▁", "A"); those are looked up in
        the vocabulary."""
        ids = self.llm.tokenize(letter.encode(), add_bos=False, special=False)
        if len(ids) == 1 and self.llm.detokenize(ids) == letter.encode():
            return ids[0]
        if self._letters is None:
            self._letters = {}
            for token, piece in enumerate(self._piece_bytes()):
                if len(piece) == 1 and b"A" <= piece <= b"Z":
                    self._letters.setdefault(piece.decode(), token)
        return self._letters.get(letter)

    def token_pieces(self) -> list[tuple[int, str]]:
        """Every token's text (special tokens detokenize to nothing; a fragment of a
        multi-byte character is left out)."""
        pieces = []
        for token, piece in enumerate(self._piece_bytes()):
            try:
                pieces.append((token, piece.decode()))
            except UnicodeDecodeError:
                continue
        return pieces

    def _piece_bytes(self) -> list[bytes]:
        """Every token's bytes, by id: detokenized once per load (a pass over the whole
        vocabulary), shared by the letter lookup and the stop bias."""
        if self._pieces is None:
            self._pieces = [self.llm.detokenize([token]) for token in range(self.llm.n_vocab())]
        return self._pieces

    def matcher(self, constraint: AnswerConstraint | None) -> TokenMatcher:
        """The decoding loop's matcher for this answer shape and option set (cheap:
        llguidance computes token masks lazily while decoding)."""
        if constraint is None:
            return FreeText()
        if self.grammar_engine == "gbnf":
            return GBNFMatcher(self.vocabulary, render_checked_gbnf(constraint, self.grammar_dir))
        import llguidance
        import llguidance.llamacpp

        if self._lltokenizer is None:
            with warnings.catch_warnings():  # it calls a deprecated alias once per vocabulary entry
                warnings.simplefilter("ignore", DeprecationWarning)
                self._lltokenizer = llguidance.llamacpp.lltokenizer_from_vocab(self.vocabulary.vocab)
        return LLGuidanceMatcher(llguidance.LLMatcher(self._lltokenizer, render_lark(constraint, self.grammar_dir)))

    # -- images ---------------------------------------------------------------
    def image_positions(self, path: Path) -> int:
        """Prompt positions the projector gives one image, wrapper tokens of models
        that use them included (tokenized by mtmd, not encoded)."""
        with mtmd.mtmd_chunks(self.llm.chat_handler, mtmd.media_marker(), [path], add_special=False) as chunks:
            return sum(mtmd.chunk_positions(c) for c in chunks)

    def prompt_positions(self, system: str, user: str, images) -> int:
        text = self.chat_prompt(system, user, len(images))
        with mtmd.mtmd_chunks(self.llm.chat_handler, text, [path for _, path in images]) as chunks:
            return sum(mtmd.chunk_positions(c) for c in chunks)

    def prefill_images(self, sequence: LlamaObjectSequence, request: CompletionRequest) -> tuple[list[int], int]:
        """The vision chat handler's template, the projector's tokenization, images
        through mtmd, text through llama. The text before the first image (the task
        description) reuses the cache's common prefix in whole aligned chunks; the
        rest is evaluated every step. Returns the prompt as the sequence holds it
        (``mtmd.IMAGE_POSITION`` where images went) and the cached positions."""
        handler = self.llm.chat_handler
        text = self.chat_prompt(request.system, request.user, len(request.images))
        with mtmd.mtmd_chunks(handler, text, [path for _, path in request.images]) as chunks:
            positions = sum(mtmd.chunk_positions(c) for c in chunks)
            if positions + 1 > self.context_size:
                raise ModelError(f"prompt of {positions} positions ({len(request.images)} images included) "
                                 f"does not fit the context of {self.context_size}")
            first = mtmd.chunk_text_tokens(chunks[0]) or []
            # the first text chunk may be reused whole: an image follows it, so no logits are needed there
            sequence.keep(aligned_reuse(common_prefix(sequence.held, first), sequence.whole_chunks))
            prefix = len(sequence.held)
            for a, b in aligned_batches(prefix, len(first)):
                sequence.evaluate(first[a:b])
            sequence.whole_chunks = (len(first) // PREFILL_CHUNK) * PREFILL_CHUNK
            for chunk in chunks[1 if first else 0:]:
                tokens = mtmd.chunk_text_tokens(chunk)
                if tokens is not None:
                    sequence.evaluate(tokens)
                else:
                    sequence.evaluate_image(handler, chunk)
        return sequence.held, prefix


def load(spec: ModelSpec, *, n_ctx=None, threads=None, seed=0, grammar_engine="llguidance", grammar_dir=None,
         action_scores=False, mmproj=None, sequences: int = 1, weight_layout: str = "plain",
         lora: Path | None = None, forced_tokens: str = "one-at-a-time") -> LocalBackend:
    """The backend on the first sequence; ``siblings()`` gives the other ``sequences``
    (text prompts only: a multimodal model holds one). ``lora``: a LoRA adapter GGUF
    applied to every sequence (default: the registry entry's). ``forced_tokens``:
    see ``decoding.loop.decode_answer``."""
    try:
        import llama_cpp
    except ImportError:
        raise ModelError("llama-cpp-python is not installed: pip install -e '.[llama]'") from None
    check_version(llama_cpp)
    path = spec.locate()
    check_gguf(path)
    trained_on = None if lora else spec.trained_on()
    lora = lora or spec.lora_path()
    projector = Path(mmproj) if mmproj else spec.mmproj()
    n_ctx = n_ctx or spec.context_size
    threads = threads or default_threads()
    settings = dict(model=spec.name, context_size=n_ctx, grammar_engine=grammar_engine, grammar_dir=grammar_dir,
                    chat_format=spec.chat_format)
    if projector is not None:
        check_gguf(projector)
        handler = mtmd.vision_chat_handler(spec.chat_format, projector)
        extra = {"lora_path": str(lora)} if lora else {}
        llm = _load_llama(path, n_ctx=n_ctx, n_threads=threads, seed=seed, chat_handler=handler, **extra)
        engine = LlamaCppEngine(llm, Vocabulary.of(llm), [LlamaObjectSequence(llm)], **settings)
        mtmd.load_projector(handler, llm, projector, path)
        # Free the projector while Python can still run the handler's cleanup;
        # left to interpreter shutdown it fails writing to a closed stdout.
        weakref.finalize(engine, llm.close)
        return LocalBackend(engine, engine.held_sequences[0], action_scores, forced_tokens, trained_on)
    llm = _load_llama(path, vocab_only=True)
    weights = Weights(path, repacked=weight_layout == "repacked")
    context = SequenceContext(weights, sequences, n_ctx, threads, lora=weights.lora(lora) if lora else None)
    engine = LlamaCppEngine(llm, weights.vocabulary, list(context.sequences), weights=weights, context=context,
                            **settings)
    engine.chat_prompt("system", "user")  # a broken chat template fails here, not in the first episode
    return LocalBackend(engine, engine.held_sequences[0], action_scores, forced_tokens, trained_on)


def default_threads() -> int:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _load_llama(path: Path, **kwargs):
    from llama_cpp import Llama

    try:
        with quiet_stderr():
            return Llama(model_path=str(path), verbose=False, **kwargs)
    except ValueError as exc:
        raise ModelError(f"llama.cpp could not load {path}: {exc} (a corrupt or unsupported GGUF?)") from None
