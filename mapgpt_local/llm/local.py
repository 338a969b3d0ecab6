"""The in-process backend: one skeleton over any engine that holds a KV cache.

``LocalBackend.complete`` renders the chat prompt, tokenizes it, reuses the cached
prefix by one policy, runs the one decoding loop and builds the ``Completion``.
An engine (``llm/llama_cpp``, ``llm/hf.py``) only loads a model and adapts its
cache to ``KVSequence``; it also supplies the things that differ by library: the
chat template, the tokenizer, the constraint's token matcher and the evaluation
of a prompt with images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, ContextManager, Protocol

import numpy as np

from ..decoding.constraint import AnswerConstraint
from ..decoding.loop import decode_answer
from ..decoding.matchers import TokenMatcher
from ..errors import ModelError
from .base import Capabilities, Completion, CompletionRequest
from .prefill import PREFILL_CHUNK, aligned_batches, aligned_reuse, common_prefix, reusable_prefix

if TYPE_CHECKING:
    from ..navigator.stop_bias import StopBias


class KVSequence(Protocol):
    """One sequence of a model's KV cache.

    ``held`` are the tokens its cells hold, in order (an engine may write a
    placeholder where an image was evaluated); ``whole_chunks`` how many leading
    positions were evaluated as whole aligned prompt chunks, so may serve as a
    prefix (``prefill.aligned_reuse``)."""

    held: list[int]
    whole_chunks: int

    def keep(self, n: int) -> None:
        """Drop the cells past the first ``n`` (an engine may keep fewer: ``held`` says)."""
        ...

    def adopt(self, reusable: Callable[[list[int], int], int], better_than: int) -> int | None:
        """Take over another sequence's longest reusable prefix when longer than
        ``better_than``; the positions taken, or None."""
        ...

    def evaluate(self, tokens: list[int]) -> None:
        """Evaluate ``tokens`` after the held ones, as one batch of this sequence."""
        ...

    def step(self, token: int) -> None:
        """Evaluate one generated token (an engine may batch it with other sequences')."""
        ...

    def logits(self) -> np.ndarray:
        """The next token's logits after the last evaluation, a fresh array."""
        ...

    def is_end(self, token: int) -> bool: ...

    def generating(self) -> ContextManager:
        """Held around the generation of an answer."""
        ...

    def savepoint(self) -> None:
        """The held prefix will likely be asked for again: an engine whose cache
        cannot be cut back keeps a copy of it here."""
        ...


class Engine(Protocol):
    """A loaded model, seen by ``LocalBackend``."""

    model: str
    context_size: int
    name: str
    parallel: bool  # several episodes may be in flight (on its sequences, or on a model each)

    def sequences(self) -> list[KVSequence]: ...

    def chat_prompt(self, system: str, user: str, n_images: int = 0) -> str:
        """The text the model is prompted with (its chat template, or the completion layout)."""
        ...

    def tokenize(self, text: str) -> list[int]:
        """A whole prompt's tokens (with one BOS where the model wants one)."""
        ...

    def count_tokens(self, text: str) -> int:
        """Tokens of a piece of text, no special tokens added."""
        ...

    def decoder(self) -> Callable[[list[int]], str]:
        """A function from an answer's tokens so far to its text."""
        ...

    def letter_token(self, letter: str) -> int | None:
        """The token that is exactly ``letter`` (what follows ``Action: ``), if any."""
        ...

    def token_pieces(self) -> list[tuple[int, str]]:
        """(id, text) of every token that generated text can hold."""
        ...

    def matcher(self, constraint: AnswerConstraint | None) -> TokenMatcher: ...

    def takes_images(self) -> bool: ...

    def image_positions(self, path: Path) -> int:
        """Prompt positions one image takes."""
        ...

    def prompt_positions(self, system: str, user: str, images) -> int:
        """Positions a prompt with images takes, as ``prefill_images`` would evaluate it."""
        ...

    def prefill_images(self, sequence: KVSequence, request: CompletionRequest) -> tuple[list[int], int]:
        """Evaluate a prompt with images on ``sequence``; the prompt as it holds it,
        and how many leading positions came from the cache."""
        ...


@dataclass
class LocalBackend:
    """A model in this process, on one sequence of its engine's cache."""

    engine: Engine
    sequence: KVSequence
    action_scores: bool = False
    forced_tokens: str = "one-at-a-time"  # how the decoding loop evaluates forced tokens (decode_answer)
    # the observations its registry record says the model was trained on (None: none, or unknown)
    trained_on: dict | str | None = None
    stop_bias: "StopBias | None" = None  # navigator.stop_bias: nats on the stop opening where stop is offered
    _letters: dict = field(default_factory=dict, init=False, repr=False)
    _image_tokens: dict = field(default_factory=dict, init=False, repr=False)
    _last_prompt: list[int] = field(default_factory=list, init=False, repr=False)

    @property
    def name(self) -> str:
        return self.engine.name

    @property
    def model(self) -> str:
        return self.engine.model

    @property
    def context_size(self) -> int:
        return self.engine.context_size

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(in_flight=len(self.engine.sequences()), parallel=self.engine.parallel,
                            images=self.engine.takes_images(), option_scores=True)

    def identity(self) -> dict:
        return {}

    def siblings(self) -> list["LocalBackend"]:
        """Backends on the engine's other sequences (same model, same settings)."""
        return [LocalBackend(self.engine, s, self.action_scores, self.forced_tokens, self.trained_on, self.stop_bias)
                for s in self.engine.sequences() if s is not self.sequence]

    # -- tokens -------------------------------------------------------------
    def count_tokens(self, text: str) -> int:
        return self.engine.count_tokens(text)

    def prompt_tokens(self, system: str, user: str, images=()) -> int:
        if images:
            self._require_images()
            return self.engine.prompt_positions(system, user, images)
        return len(self.engine.tokenize(self.engine.chat_prompt(system, user)))

    def count_image_tokens(self, images) -> int:
        if not images:
            return 0
        self._require_images()
        for _, path in images:
            if str(path) not in self._image_tokens:
                self._image_tokens[str(path)] = self.engine.image_positions(Path(path))
        return sum(self._image_tokens[str(path)] for _, path in images)

    def _require_images(self) -> None:
        if not self.engine.takes_images():
            raise ModelError(f"model {self.model} takes no images: give its projector (--mmproj) for llama.cpp, "
                             "or use --system two-stage")

    def letter_tokens(self, labels) -> dict[str, int]:
        for label in labels:
            if label not in self._letters:
                token = self.engine.letter_token(label)
                if token is None:
                    raise ModelError(f"{self.model} has no token for the option letter {label!r}: action scores need one")
                self._letters[label] = token
        return {label: self._letters[label] for label in labels}

    def reset_cache(self) -> None:
        """Forget the evaluated prompt: the next one is evaluated from scratch."""
        self.sequence.keep(0)
        self._last_prompt = []

    # -- prompt evaluation --------------------------------------------------
    def prefill(self, tokens: list[int]) -> int:
        """Evaluate ``tokens``, reusing whole cached chunks of the common prefix
        (this sequence's, or another's: the task description is evaluated once);
        returns how many positions came from the cache. Batches are cut at fixed
        positions (``prefill.aligned_batches``), so the answer depends on the
        prompt alone, not on what the cache held before."""
        seq, n_ctx = self.sequence, self.context_size
        own = aligned_reuse(reusable_prefix(seq.held, tokens, n_ctx), seq.whole_chunks)
        prefix = seq.adopt(lambda held, whole: aligned_reuse(reusable_prefix(held, tokens, n_ctx), whole), own)
        if prefix is None:
            seq.keep(own)
            prefix = len(seq.held)
        # the part this prompt shares with the last one is likely shared with the next
        shared = aligned_reuse(common_prefix(self._last_prompt, tokens[:-1]), len(tokens))
        for a, b in aligned_batches(prefix, len(tokens)):
            seq.evaluate(tokens[a:b])
            if b == shared:
                seq.savepoint()
        # the last position's logits are needed: never reused, so always evaluated
        seq.whole_chunks = ((len(tokens) - 1) // PREFILL_CHUNK) * PREFILL_CHUNK
        self._last_prompt = tokens
        return prefix

    def complete(self, request: CompletionRequest) -> Completion:
        started = time.perf_counter()
        if request.images:
            self._require_images()
            tokens, cached = self.engine.prefill_images(self.sequence, request)
            self._last_prompt = []
        else:
            tokens = self.engine.tokenize(self.engine.chat_prompt(request.system, request.user))
            cached = self.prefill(tokens)
        prefill_seconds = time.perf_counter() - started
        matcher = self.engine.matcher(request.constraint)
        letters = (lambda: self.letter_tokens(request.option_labels)) if self.action_scores else None
        bias = self.stop_bias.for_request(request, self.engine.token_pieces, self.model) if self.stop_bias else None
        with self.sequence.generating():
            answer = decode_answer(_Source(self.sequence, self.engine.decoder()), matcher,
                                   budget=request.token_budget(len(tokens), self.context_size),
                                   temperature=request.temperature, rng=np.random.default_rng(request.seed),
                                   labels=request.option_labels, letter_tokens=letters,
                                   forced_tokens=self.forced_tokens, bias=bias)
        return Completion(answer.text, len(tokens), len(answer.tokens), time.perf_counter() - started, cached,
                          answer.option_scores, answer.stop_reason, prefill_seconds)


class _Source:
    """The decoding loop's view of a sequence."""

    def __init__(self, sequence: KVSequence, decode: Callable[[list[int]], str]):
        self._sequence, self.text = sequence, decode

    def logits(self) -> np.ndarray:
        return self._sequence.logits()

    def feed(self, tokens: list[int]) -> None:
        if len(tokens) == 1:
            self._sequence.step(tokens[0])
        else:  # forced tokens at once (forced_tokens="batch"), as a prompt chunk
            self._sequence.evaluate(tokens)

    def is_end(self, token: int) -> bool:
        return self._sequence.is_end(token)

