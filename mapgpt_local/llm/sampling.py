"""Backend-independent decoding pieces: sampling, token masks, stop tests, option scores."""

from __future__ import annotations

import re

import numpy as np

from ..errors import ModelError

_ANSWER_DONE = re.compile(r"Action\W{0,6}\s*[A-Za-z](?![A-Za-z])")
_ACTION_SLOT = re.compile(r"(Action:\s?|\"Action\":\s*\")$")


def sample_token(logits: np.ndarray, temperature: float, rng: np.random.Generator) -> int:
    """Greedy at temperature 0, else a draw from softmax(logits / T)."""
    if temperature <= 0:
        return int(np.argmax(logits))
    z = logits.astype(np.float64) / temperature
    z -= np.max(z)
    p = np.exp(z)
    p /= p.sum()
    return int(rng.choice(len(p), p=p))


def apply_bitmask(logits: np.ndarray, bitmask: bytes) -> None:
    """Set to -inf every token whose bit is 0 in an llguidance bitmask (little-endian words)."""
    n = logits.shape[0]
    allowed = np.unpackbits(np.frombuffer(bitmask, dtype=np.uint8), bitorder="little")[:n]
    logits[: allowed.shape[0]][allowed == 0] = -np.inf
    logits[allowed.shape[0]:] = -np.inf


def answer_finished(text: str) -> bool:
    """Unconstrained text: stop once an ``Action: X`` has been written."""
    return _ANSWER_DONE.search(text.rsplit("\n", 1)[-1]) is not None


def at_action_slot(text: str) -> bool:
    """True when the next token is the action letter (``Action: `` just written)."""
    return _ACTION_SLOT.search(text) is not None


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


def common_prefix(a: list[int], b: list[int]) -> int:
    """Length of the longest common prefix of two token lists."""
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


def reusable_prefix(held: list[int], tokens: list[int], context_size: int) -> int:
    """How many leading prompt tokens the KV cache already holds (always leaving one
    to evaluate, for fresh logits); raises when the prompt cannot fit the context."""
    if len(tokens) + 1 > context_size:
        raise ModelError(f"prompt of {len(tokens)} tokens does not fit the context of {context_size}")
    return common_prefix(held, tokens[:-1])


PREFILL_CHUNK = 64
"""Prompts are evaluated in batches that start at multiples of this many positions."""


def aligned_batches(start: int, end: int, chunk: int = PREFILL_CHUNK) -> list[tuple[int, int]]:
    """``[start, end)`` cut at multiples of ``chunk``: the batches a prompt's positions
    are evaluated in, whether the positions before ``start`` came from the cache or
    not. So a cached and a fresh evaluation do the same arithmetic (a batch's size
    changes the matrix kernels' summation order, and with it the last bits of the
    logits, enough to flip a greedy choice)."""
    cuts = list(range((start // chunk + 1) * chunk, end, chunk))
    return list(zip([start] + cuts, cuts + [end])) if start < end else []


def aligned_reuse(common: int, whole_chunks: int, chunk: int = PREFILL_CHUNK) -> int:
    """How much of a cached prefix may be kept: whole chunks only, and only those the
    cache evaluated as whole prompt chunks (``whole_chunks`` positions), never a
    partial last chunk or generated tokens, which a fresh evaluation computes in
    other batches."""
    return (min(common, whole_chunks) // chunk) * chunk
