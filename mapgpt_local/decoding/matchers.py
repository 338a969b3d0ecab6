"""Token matchers: what the decoding loop asks of a constraint engine.

``TokenMatcher`` is five questions: which tokens are forced now, does the engine
accept this token, mask the logits to what it accepts, advance past these tokens,
is the answer done. ``LLGuidanceMatcher`` and ``OutlinesMatcher`` adapt the two
engines; ``FreeText`` is unconstrained decoding, which ends at the action line.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from ..errors import ModelError
from .constraint import AnswerConstraint, answer_finished


class TokenMatcher(Protocol):
    def forced_tokens(self) -> list[int]:
        """Tokens that must come next whatever the model says (may be empty)."""
        ...

    def accepts(self, token: int) -> bool: ...

    def mask(self, logits: np.ndarray) -> None:
        """Set the logits of every token it does not accept now to -inf, in place."""
        ...

    def advance(self, tokens: list[int], text: str) -> None:
        """Take ``tokens``; ``text`` is the whole answer after them."""
        ...

    def done(self) -> bool: ...


def apply_bitmask(logits: np.ndarray, bitmask: bytes) -> None:
    """Set to -inf every token whose bit is 0 in a token bitmask (32-bit little-endian
    words, the layout of llguidance and outlines-core alike)."""
    n = logits.shape[0]
    allowed = np.unpackbits(np.frombuffer(bitmask, dtype=np.uint8), bitorder="little")[:n]
    logits[: allowed.shape[0]][allowed == 0] = -np.inf
    logits[allowed.shape[0]:] = -np.inf


class FreeText:
    """No constraint: any token, and the answer ends once ``Action: X`` is written."""

    def __init__(self):
        self._text = ""

    def forced_tokens(self) -> list[int]:
        return []

    def accepts(self, token: int) -> bool:
        return True

    def mask(self, logits: np.ndarray) -> None:
        pass

    def advance(self, tokens: list[int], text: str) -> None:
        self._text = text

    def done(self) -> bool:
        return answer_finished(self._text)


class LLGuidanceMatcher:
    """An ``llguidance.LLMatcher`` (its grammar carries the field bounds itself)."""

    def __init__(self, matcher):
        if matcher.is_error():
            raise ModelError(f"llguidance rejected the answer grammar: {matcher.get_error()}")
        self._m = matcher

    def forced_tokens(self) -> list[int]:
        return list(self._m.compute_ff_tokens())

    def accepts(self, token: int) -> bool:
        return self._m.validate_tokens([token]) == 1

    def mask(self, logits: np.ndarray) -> None:
        apply_bitmask(logits, self._m.compute_bitmask())

    def advance(self, tokens: list[int], text: str) -> None:
        if not self._m.consume_tokens(tokens):
            raise ModelError(f"llguidance refused the tokens {tokens}: {self._m.get_error()}")

    def done(self) -> bool:
        return self._m.is_stopped()


class OutlinesMatcher:
    """An ``outlines_core.Guide`` over the answer regex, plus the free-text fields'
    character bounds, which the regex leaves out (bounded repeats blow up its
    automaton): past a bound only tokens that end the field are allowed.

    ``ending_tokens(char)`` gives the ids of the tokens whose text holds ``char``.
    The end token ends the answer: once the regex is complete it is all the
    guide allows.
    """

    def __init__(self, guide, constraint: AnswerConstraint, ending_tokens: Callable[[str], np.ndarray]):
        self._guide, self._constraint, self._ending_tokens = guide, constraint, ending_tokens
        self._text = ""

    def _enders(self) -> np.ndarray | None:
        end = self._constraint.field_end(self._text)
        return None if end is None else self._ending_tokens(end)

    def forced_tokens(self) -> list[int]:
        return []

    def accepts(self, token: int) -> bool:
        enders = self._enders()
        return self._guide.accepts_tokens([token]) and (enders is None or bool(np.any(enders == token)))

    def mask(self, logits: np.ndarray) -> None:
        bitmask = np.zeros((logits.shape[0] + 31) // 32, dtype=np.int32)
        self._guide.write_mask_into(bitmask.ctypes.data, bitmask.size, 4)
        apply_bitmask(logits, bitmask.tobytes())
        enders = self._enders()
        if enders is not None and np.isfinite(logits[enders]).any():
            keep = logits[enders].copy()
            logits[:] = -np.inf
            logits[enders] = keep

    def advance(self, tokens: list[int], text: str) -> None:
        for token in tokens:
            self._guide.advance(token, return_tokens=False)
        self._text = text

    def done(self) -> bool:
        return False
