"""llama-cpp-python backend: GGUF models, llguidance or GBNF constraints, KV prefix reuse."""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..decoding.constraint import render_checked_gbnf, render_lark
from ..decoding.loop import decode_answer
from ..decoding.matchers import FreeText, LLGuidanceMatcher
from ..errors import ModelError
from . import llama_cpp_internals as internals
from .base import Completion, CompletionRequest
from .layout import completion_text, messages
from .prefill import PREFILL_CHUNK, aligned_batches, aligned_reuse, reusable_prefix
from .registry import ModelSpec

_quiet_stderr = internals.quiet_stderr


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


VISION_HANDLERS = {
    "llava-1-5": "Llava15ChatHandler",
    "llava-1-6": "Llava16ChatHandler",
    "moondream": "MoondreamChatHandler",
    "nanollava": "NanoLlavaChatHandler",
    "llama-3-vision-alpha": "Llama3VisionAlphaChatHandler",
    "minicpm-v-2.6": "MiniCPMv26ChatHandler",
    "qwen2.5-vl": "Qwen25VLChatHandler",
}


def vision_chat_handler(chat_format: str, projector: Path):
    """llama-cpp-python's chat handler for a multimodal GGUF, by the registry's chat_format."""
    from llama_cpp import llama_chat_format

    name = VISION_HANDLERS.get(chat_format)
    if name is None:
        raise ModelError(f"chat_format {chat_format!r} names no vision chat handler; one of: {', '.join(VISION_HANDLERS)}")
    with _quiet_stderr():
        return getattr(llama_chat_format, name)(clip_model_path=str(projector), verbose=False)


def handler_prompt(handler, system: str, user: str, n_images: int) -> str:
    """The vision chat handler's own prompt text for the images (first, in order)
    and the step text, with the projector's media marker where each image goes."""
    from jinja2.sandbox import ImmutableSandboxedEnvironment

    urls = [f"mapgpt-image-{i}" for i in range(n_images)]
    content = [{"type": "image_url", "image_url": {"url": url}} for url in urls] + [{"type": "text", "text": user}]
    template = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True).from_string(handler.CHAT_FORMAT)
    # a dict, because some handlers' templates name the handler as `self`, which render() takes as itself
    text = template.render({"messages": [{"role": "system", "content": system}, {"role": "user", "content": content}],
                            "add_generation_prompt": True, "eos_token": "", "bos_token": "", "self": handler})
    marker = internals.media_marker()
    for url in urls:
        text = text.replace(url, marker)
    return text


@dataclass
class LlamaCppBackend:
    """A GGUF model on one sequence of a llama.cpp context.

    Text prompts: ``llm`` is a vocabulary-only ``Llama`` (tokenizer, chat template)
    and the weights decode in a ``SequenceContext`` of their own, with one sequence
    per episode in flight (``siblings``); a prompt's common prefix with what its
    sequence holds, or failing that with another sequence (the task description),
    is not evaluated again, and counted as ``cached_tokens``. With a projector,
    ``llm`` is the full model with its vision chat handler, which supplies the chat
    template and the mtmd context. Either way the answer comes from the one
    decoding loop (``decoding.loop``) under an llguidance matcher or llama.cpp's
    own GBNF sampler (``grammar_engine``).
    """

    llm: object
    sequence: object
    model: str
    context_size: int
    grammar_engine: str = "llguidance"
    grammar_dir: Path | None = None
    action_scores: bool = False
    chat_format: str = "auto"
    seed: int = 0
    weights: object | None = None
    name: str = "llama-cpp"
    _lltokenizer: object = field(default=None, init=False, repr=False)
    _letter_tokens: dict = field(default_factory=dict, init=False, repr=False)
    _image_tokens: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def multimodal(self) -> bool:
        return self.weights is None

    @classmethod
    def from_spec(cls, spec: ModelSpec, *, n_ctx=None, threads=None, seed=0, grammar_engine="llguidance",
                  grammar_dir=None, action_scores=False, mmproj=None, sequences: int = 1,
                  weight_layout: str = "plain") -> "LlamaCppBackend":
        """The backend on sequence 0; ``siblings()`` gives the other ``sequences``
        (text prompts only: a multimodal model holds one)."""
        try:
            import llama_cpp
        except ImportError:
            raise ModelError("llama-cpp-python is not installed: pip install -e '.[llama]'") from None
        internals.check_version(llama_cpp)
        path = spec.locate()
        check_gguf(path)
        projector = Path(mmproj) if mmproj else spec.mmproj()
        n_ctx = n_ctx or spec.context_size
        threads = threads or os.cpu_count()
        if projector is not None:
            check_gguf(projector)
            handler = vision_chat_handler(spec.chat_format, projector)
            llm = _load_llama(path, n_ctx=n_ctx, n_threads=threads, seed=seed, chat_handler=handler)
            backend = cls(llm, internals.LlamaObjectSequence(llm), spec.name, n_ctx, grammar_engine, grammar_dir,
                          action_scores, spec.chat_format, seed)
            internals.load_projector(handler, llm, projector, path)
            # Free the projector while Python can still run the handler's cleanup;
            # left to interpreter shutdown it fails writing to a closed stdout.
            weakref.finalize(backend, llm.close)
            return backend
        llm = _load_llama(path, vocab_only=True)
        weights = internals.Weights(path, repacked=weight_layout == "repacked")
        context = internals.SequenceContext(weights, sequences, n_ctx, threads)
        backend = cls(llm, context.sequences[0], spec.name, n_ctx, grammar_engine, grammar_dir, action_scores,
                      spec.chat_format, seed, weights)
        backend.prompt_text("system", "user")  # a broken chat template fails here, not in the first episode
        return backend

    def siblings(self) -> list["LlamaCppBackend"]:
        """Backends on the context's other sequences (same model, same settings)."""
        if self.multimodal:
            return []
        others = []
        for sequence in self.sequence.context.sequences:
            if sequence is not self.sequence:
                other = dataclasses.replace(self, sequence=sequence)
                other._lltokenizer, other._letter_tokens = self._lltokenizer, self._letter_tokens
                others.append(other)
        return others

    # -- text and tokens --------------------------------------------------
    def prompt_text(self, system: str, user: str) -> str:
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

    def _require_images(self) -> None:
        if not self.multimodal:
            raise ModelError(f"model {self.model} takes no images: give its projector (--mmproj) or use --system two-stage")

    def count_image_tokens(self, images) -> int:
        if not images:
            return 0
        self._require_images()
        for _, path in images:
            if str(path) not in self._image_tokens:
                self._image_tokens[str(path)] = self._image_positions(Path(path))
        return sum(self._image_tokens[str(path)] for _, path in images)

    def _image_positions(self, path: Path) -> int:
        """Prompt positions the projector gives one image, wrapper tokens of models
        that use them included (tokenized by mtmd, not encoded)."""
        with internals.mtmd_chunks(self.llm.chat_handler, internals.media_marker(), [path], add_special=False) as chunks:
            return sum(internals.chunk_positions(c) for c in chunks)

    def _letter_token_ids(self, labels) -> dict[str, int]:
        """The token that is exactly each letter: what follows ``Action: `` (the
        space is already written). Tokenizing the bare letter is not enough for
        SentencePiece vocabularies that add a space prefix ("A" -> "▁A" or
        "▁", "A"); those are looked up in the vocabulary."""
        out = {}
        for label in labels:
            if label not in self._letter_tokens:
                ids = self.llm.tokenize(label.encode(), add_bos=False, special=False)
                if len(ids) == 1 and self.llm.detokenize(ids) == label.encode():
                    self._letter_tokens[label] = ids[0]
                else:
                    self._letter_tokens.update(self._single_letter_tokens())
                if label not in self._letter_tokens:
                    raise ModelError(f"{self.model} has no token for the option letter {label!r}: action scores need one")
            out[label] = self._letter_tokens[label]
        return out

    def _single_letter_tokens(self) -> dict[str, int]:
        """Every capital letter's own token, in one pass over the vocabulary."""
        found: dict[str, int] = {}
        for token in range(self.llm.n_vocab()):
            piece = self.llm.detokenize([token])
            if len(piece) == 1 and b"A" <= piece <= b"Z":
                found.setdefault(piece.decode(), token)
        return found

    def reset_cache(self) -> None:
        """Forget the evaluated prompt: the next one is evaluated from scratch."""
        self.sequence.keep(0)

    def compile_constraint(self, constraint):
        """The decoding loop's matcher for this answer shape and option set (cheap:
        llguidance computes token masks lazily while decoding)."""
        if constraint is None:
            return FreeText()
        if self.grammar_engine == "gbnf":
            return internals.GBNFMatcher(self._vocab_owner(), render_checked_gbnf(constraint, self.grammar_dir))
        import llguidance
        import llguidance.llamacpp

        if self._lltokenizer is None:
            with warnings.catch_warnings():  # it calls a deprecated alias once per vocabulary entry
                warnings.simplefilter("ignore", DeprecationWarning)
                self._lltokenizer = llguidance.llamacpp.lltokenizer_from_vocab(self._vocab_owner().vocab)
        return LLGuidanceMatcher(llguidance.LLMatcher(self._lltokenizer, render_lark(constraint, self.grammar_dir)))

    def _vocab_owner(self):
        return self.weights if self.weights is not None else internals.Vocabulary.of(self.llm)

    # -- generation --------------------------------------------------------
    def _prefill(self, tokens: list[int]) -> int:
        """Evaluate ``tokens``, reusing whole cached chunks of the common prefix
        (this sequence's, or another's: the task description is evaluated once);
        returns how many positions came from the cache. The answer then depends on
        the prompt alone, not on what the context held before (``aligned_batches``)."""
        seq = self.sequence
        own = aligned_reuse(self._common(seq.held, tokens), seq.whole_chunks)
        prefix = seq.adopt(lambda held, whole: aligned_reuse(self._common(held, tokens), whole), own)
        if prefix is None:
            seq.keep(own)
            prefix = len(seq.held)
        self._evaluate_aligned(tokens, prefix)
        # the last position's logits are needed: never reused, so always evaluated
        seq.whole_chunks = ((len(tokens) - 1) // PREFILL_CHUNK) * PREFILL_CHUNK
        return prefix

    def _common(self, held: list[int], tokens: list[int]) -> int:
        return reusable_prefix(held, tokens, self.context_size, common=self.llm.longest_token_prefix)

    def _evaluate_aligned(self, tokens: list[int], start: int) -> None:
        """Evaluate ``tokens[start:]`` (``start`` positions are held) in the aligned batches."""
        for a, b in aligned_batches(start, len(tokens)):
            self.sequence.evaluate(tokens[a:b])

    def _prefill_with_images(self, request: CompletionRequest) -> tuple[list[int], int]:
        """Evaluate a prompt with images: the vision chat handler's template, the
        projector's tokenization, images through mtmd, text through llama. The text
        before the first image (the task description) reuses the context's common
        prefix as text prompts do; the rest is evaluated every step. Returns the
        prompt as the sequence holds it (IMAGE_POSITION where images went) and the
        number of cached positions."""
        seq, handler = self.sequence, self.llm.chat_handler
        text = handler_prompt(handler, request.system, request.user, len(request.images))
        with internals.mtmd_chunks(handler, text, [path for _, path in request.images]) as chunks:
            positions = sum(internals.chunk_positions(c) for c in chunks)
            if positions + 1 > self.context_size:
                raise ModelError(f"prompt of {positions} positions ({len(request.images)} images included) "
                                 f"does not fit the context of {self.context_size}")
            first = internals.chunk_text_tokens(chunks[0]) or []
            # the first text chunk may be reused whole: an image follows it, so no logits are needed there
            seq.keep(aligned_reuse(self.llm.longest_token_prefix(seq.held, first), seq.whole_chunks))
            prefix = len(seq.held)
            self._evaluate_aligned(first, prefix)
            seq.whole_chunks = (len(first) // PREFILL_CHUNK) * PREFILL_CHUNK
            for chunk in chunks[1 if first else 0:]:
                tokens = internals.chunk_text_tokens(chunk)
                if tokens is not None:
                    seq.evaluate(tokens)
                else:
                    seq.evaluate_image(handler, chunk)
        return seq.held, prefix

    def complete(self, request: CompletionRequest) -> Completion:
        started = time.perf_counter()
        if request.images:
            self._require_images()
            tokens, cached = self._prefill_with_images(request)
        else:
            tokens = self.tokenize(self.prompt_text(request.system, request.user))
            cached = self._prefill(tokens)
        prefill = time.perf_counter() - started
        matcher = self.compile_constraint(request.constraint)
        letters = (lambda: self._letter_token_ids(request.option_labels)) if self.action_scores else None
        with self.sequence.generating():
            answer = decode_answer(_Source(self.sequence, self.llm), matcher,
                                   budget=request.token_budget(len(tokens), self.context_size),
                                   temperature=request.temperature, rng=np.random.default_rng(request.seed),
                                   labels=request.option_labels, letter_tokens=letters)
        return Completion(answer.text, len(tokens), len(answer.tokens), time.perf_counter() - started, cached,
                          answer.option_scores, answer.stop_reason, prefill)


def _load_llama(path: Path, **kwargs):
    from llama_cpp import Llama

    try:
        with _quiet_stderr():
            return Llama(model_path=str(path), verbose=False, **kwargs)
    except ValueError as exc:
        raise ModelError(f"llama.cpp could not load {path}: {exc} (a corrupt or unsupported GGUF?)") from None


class _Source:
    """The decoding loop's view of a sequence: its logits, and the answer's text
    decoded piece by piece (each token once)."""

    def __init__(self, sequence, llm):
        self._sequence, self._llm = sequence, llm
        self._bytes, self._n = b"", 0

    def logits(self) -> np.ndarray:
        return self._sequence.logits()

    def feed(self, tokens: list[int]) -> None:
        if len(tokens) == 1:
            self._sequence.step(tokens[0])
        else:  # forced tokens: one batch, as a prompt chunk
            self._sequence.evaluate(tokens)

    def is_end(self, token: int) -> bool:
        return self._sequence.is_end(token)

    def text(self, tokens: list[int]) -> str:
        self._bytes += self._llm.detokenize(tokens[self._n:])
        self._n = len(tokens)
        return self._bytes.decode(errors="ignore")
