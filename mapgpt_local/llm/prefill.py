"""Prompt evaluation arithmetic: which cached positions may be kept, and the batches a prompt is evaluated in."""

from __future__ import annotations

from ..errors import ModelError


def common_prefix(a: list[int], b: list[int]) -> int:
    """Length of the longest common prefix of two token lists."""
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


def reusable_prefix(held: list[int], tokens: list[int], context_size: int, common=common_prefix) -> int:
    """How many leading prompt tokens the KV cache already holds (always leaving one
    to evaluate, for fresh logits); raises when the prompt cannot fit the context.
    ``common`` measures the common prefix (llama-cpp-python has its own)."""
    if len(tokens) + 1 > context_size:
        raise ModelError(f"prompt of {len(tokens)} tokens does not fit the context of {context_size}")
    return common(held, tokens[:-1])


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
