"""The one constrained decoding loop, shared by every in-process backend.

A backend supplies a ``TokenSource`` (next-token logits, evaluating tokens, the
answer's text) and a ``TokenMatcher`` from ``decoding.matchers``; the loop does the
rest: forced tokens, sampling, the mask-and-redraw under a constraint, the option
scores at ``Action:``, the end of the answer and the token budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from .constraint import at_action_slot
from .matchers import TokenMatcher


class TokenSource(Protocol):
    """A model positioned after the prompt (and the answer so far)."""

    def logits(self) -> np.ndarray:
        """The next token's logits, as a fresh array the loop may change."""
        ...

    def feed(self, tokens: list[int]) -> None:
        """Evaluate ``tokens`` after what the model holds, as one batch."""
        ...

    def is_end(self, token: int) -> bool:
        """True for the tokens that end generation (EOS, end of turn)."""
        ...

    def text(self, tokens: list[int]) -> str:
        """The answer so far, ``tokens``, as text."""
        ...


@dataclass(frozen=True)
class DecodedAnswer:
    tokens: list[int]
    text: str
    option_scores: dict[str, float] | None
    stop_reason: str  # "stop" or "length"


@dataclass(frozen=True)
class OpeningBias:
    """``nats`` added to the logits of ``tokens`` at each free position of the answer
    whose text so far ``applies`` to: a nudge towards one way of opening a sentence
    (``navigator.stop_bias`` builds the stop's). Added before sampling and masking,
    so a constraint still decides what may come; the option scores read at
    ``Action:`` stay the raw logits'."""

    tokens: np.ndarray
    nats: float
    applies: Callable[[str], bool]

    def apply(self, logits: np.ndarray, text: str) -> bool:
        """Add the bias to ``logits`` in place where the text calls for it; whether it did."""
        if not self.nats or not self.applies(text):
            return False
        logits[self.tokens] += self.nats
        return True


def sample_token(logits: np.ndarray, temperature: float, rng: np.random.Generator) -> int:
    """Greedy at temperature 0, else a draw from softmax(logits / T)."""
    if temperature <= 0:
        return int(np.argmax(logits))
    z = logits.astype(np.float64) / temperature
    z -= np.max(z)
    p = np.exp(z)
    p /= p.sum()
    return int(rng.choice(len(p), p=p))


def option_probabilities(logits: np.ndarray, letter_tokens: dict[str, int]) -> dict[str, float]:
    """Softmax of the raw logits restricted to the option letters' tokens."""
    values = np.array([logits[t] for t in letter_tokens.values()], dtype=np.float64)
    values -= values.max()
    p = np.exp(values)
    p /= p.sum()
    return {letter: float(x) for letter, x in zip(letter_tokens, p)}


def single_option_scores(labels) -> dict[str, float] | None:
    """With one option on offer its probability among the options is 1: known
    before decoding, and needed because a grammar may force that letter straight
    past the ``Action:`` slot where scores are read."""
    return {labels[0]: 1.0} if len(labels) == 1 else None


FORCED_TOKENS = ("one-at-a-time", "batch")


def decode_answer(source: TokenSource, matcher: TokenMatcher, *, budget: int, temperature: float,
                  rng: np.random.Generator, labels=(),
                  letter_tokens: Callable[[], dict[str, int]] | None = None,
                  forced_tokens: str = "one-at-a-time", bias: OpeningBias | None = None) -> DecodedAnswer:
    """Generate one answer of at most ``budget`` tokens.

    Tokens the matcher forces are taken without sampling. Otherwise a token is
    drawn from the raw logits and the full mask is computed only when the matcher
    refuses it. Both are exact: keeping an allowed draw from p is a draw from p
    restricted to the allowed set (rejection sampling), and the masked redraw
    covers the rest. With ``letter_tokens`` (the option letters' token ids, asked
    for once needed) the options' probabilities are read from the raw logits where
    the action letter goes.

    ``forced_tokens="one-at-a-time"`` evaluates forced tokens as drawn ones are, so
    an answer is the unconstrained answer wherever the matcher refuses nothing.
    ``"batch"`` evaluates each run of them at once: a little faster, but a batch
    sums in another order, and the last-bit differences flip near-tied greedy
    choices later in the answer and the episode.

    ``bias`` (an ``OpeningBias``) changes the logits a token is drawn from where its
    text applies.
    """
    if forced_tokens not in FORCED_TOKENS:
        raise ValueError(f"forced_tokens must be one of {FORCED_TOKENS}, not {forced_tokens!r}")
    out: list[int] = []
    text = ""
    scores = single_option_scores(labels) if letter_tokens is not None and labels else None
    while len(out) < budget:
        logits = None
        if letter_tokens is not None and scores is None and labels and at_action_slot(text):
            logits = source.logits()
            scores = option_probabilities(logits, letter_tokens())
        new = matcher.forced_tokens()[: budget - len(out)]
        if not new:
            logits = source.logits() if logits is None else logits
            if bias is not None:
                bias.apply(logits, text)
            token = sample_token(logits, temperature, rng)
            if not matcher.accepts(token):
                matcher.mask(logits)
                token = sample_token(logits, temperature, rng)
            if source.is_end(token):  # under a constraint, drawn only once the answer may end
                return DecodedAnswer(out, text, scores, "stop")
            new = [token]
        out.extend(new)
        text = source.text(out)
        matcher.advance(new, text)
        if matcher.done():
            return DecodedAnswer(out, text, scores, "stop")
        if forced_tokens == "batch":
            source.feed(new)
        else:
            for token in new:
                source.feed([token])
    return DecodedAnswer(out, text, scores, "length")
